"""MicroHookACT and the ACT-family baselines, on top of a backbone's feature map.

Every method is "visual module -> ACT" with the same ACT configuration (paper III-C):

* ``microhookact``: 1x1 projection to D -> object attention -> F = H * A -> ACGL tokens
  (64 global + 121 local) -> modulated by the predicted progress (eq. 7-8); with
  ``local_source: "roi"`` the local tokens come from a full-resolution crop's own map
  (``policy.roi``), projected by its own 1x1 convolution and weighed by the final
  slot's attention over it;
* ``microhookact_noadapt``: the same tokens concatenated without modulation;
* ``dinov3act`` / ``microact3d``: the raw feature map (the frozen ViT, or the preset's
  CNN: ResNet-18 in the paper preset, EfficientNet-Lite0 in the cpu preset), projected
  to D, average-pooled to at most ``max_raw_tokens`` and given a 2D position embedding;
* ``hlf``: three such raw-feature ACT policies (coarse alignment, fine alignment,
  threading) trained on the stage-split data, and a stage selector.

With ``previous_frame_gap`` > 0 (the ``microhookact_t`` method: ours, not the paper's)
an ACT model reads the change of the frozen map since the frame that many cycles
earlier too: its visual module gets ``[H_t, H_t - H_prev]`` stacked channel-wise, so only
the first 1x1 projection widens and attention, ACGL crops and progress modulation run
unchanged on the projected map (``ACTPolicyModel.visual_input``). A ROI run
(``local_source: "roi"``) reads no previous frame (``policy.roi.check_roi_config``).

Inputs are feature maps (B, C, H, W) from the (frozen, cached) backbone; actions are
normalised chunks (B, k, 3). Each model is a ``policy.base.PolicyModel``; its loss
(``forward``) is eq. 9: L1 + beta KL + gamma L2 progress (``action_loss: "l2"``: the
chunk's squared error instead of L1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from microhook.policy.acgl import ACGL, ProgressHead, modulation_weights
from microhook.policy.act import ACT, kl_divergence
from microhook.policy.attention import ObjectAttention, attention_centroid, attention_peak
from microhook.policy.base import Batch, ModelOutput, PolicyModel
from microhook.policy.configuration_microhook import PolicyConfig

N_STAGES = 3
MICROHOOK_METHODS = ("microhookact", "microhookact_noadapt")
"""The ``PolicyConfig.method`` values of the MicroHookACT visual module."""
RAW_METHODS = ("dinov3act", "microact3d")
"""The ``PolicyConfig.method`` values of ACT on the raw feature map."""
MODELS = ["microhookact", "microhookact_noadapt", *RAW_METHODS, "hlf"]
"""Every ``PolicyConfig.method`` this module builds (``policy.methods`` names them)."""
ACTION_LOSSES = ("l1", "l2")
"""``PolicyConfig.action_loss``: the losses of the action chunk."""


@dataclass
class VisualOutput:
    """Tokens for ACT and what there is to visualise about them."""

    tokens: torch.Tensor
    """(B, N, D) visual tokens with position embeddings."""
    progress: torch.Tensor | None = None
    """(B,) predicted progress p (eq. 6 units)."""
    attention: torch.Tensor | None = None
    """(B, H, W) object attention A^L."""
    centroid: torch.Tensor | None = None
    """(B, 2) centre (x, y) of the ACGL crops in token units: the attention centroid
    (or its peak, ``crop_centre``)."""
    w_global: torch.Tensor | None = None
    """(B,) modulation weight of the global coarse tokens."""
    w_local: torch.Tensor | None = None
    """(B,) modulation weight of the local fine tokens."""
    global_tokens: torch.Tensor | None = None
    """(B, 64, D) F_GC before modulation (for the PCA figure)."""
    local_tokens: torch.Tensor | None = None
    """(B, 121, D) F_LF before modulation."""


CROP_CENTRES = {"centroid": attention_centroid, "peak": attention_peak}
LOCAL_SOURCES = ("grid", "roi")
"""``PolicyConfig.local_source``: the global map's window, or the ROI crop's map."""


class MicroHookVisual(nn.Module):
    """Projection, object attention, ACGL and progress modulation (paper II-B to II-D)."""

    def __init__(
        self, config: PolicyConfig, in_channels: int, grid: tuple[int, int], adaptive: bool = True
    ) -> None:
        super().__init__()
        if config.crop_centre not in CROP_CENTRES:
            raise ValueError(
                f"config field 'crop_centre': expected one of {sorted(CROP_CENTRES)}, "
                f"got {config.crop_centre!r}"
            )
        if config.local_source not in LOCAL_SOURCES:
            raise ValueError(
                f"config field 'local_source': expected one of {list(LOCAL_SOURCES)}, "
                f"got {config.local_source!r}"
            )
        self.config = config
        self.grid = grid
        self.adaptive = adaptive
        self.crop_centre = CROP_CENTRES[config.crop_centre]
        self.proj = nn.Conv2d(in_channels, config.dim, kernel_size=1)
        self.attention = ObjectAttention(config.dim, config.slot_iterations)
        self.acgl = ACGL(config.dim, grid, config.global_pool, config.local_size)
        self.progress = ProgressHead(config.dim)
        # Last, so that the modules above draw the same initial weights in either mode.
        # Its own projection: the crop's tokens see the frame at another scale and stride.
        self.roi_proj = (
            nn.Conv2d(in_channels, config.dim, kernel_size=1)
            if config.local_source == "roi"
            else None
        )

    def forward(
        self, features: torch.Tensor, local_features: torch.Tensor | None = None
    ) -> VisualOutput:
        """Tokens of (B, C, h, w) ``features``; ``local_features`` (B, C, g, g) is the ROI
        crop's map (required with ``local_source: "roi"``, unused otherwise)."""
        h, w = self.grid
        projected = self.proj(features)  # H: (B, D, h, w)
        attn, slot = self.attention(projected.flatten(2).transpose(1, 2))
        attentive = projected * attn.view(-1, 1, h, w)  # F = H * A^L
        centroid = self.crop_centre(attn, h, w)
        local_map = None
        if self.roi_proj is not None:
            if local_features is None:
                raise ValueError(
                    "local_source 'roi': the model needs the ROI crop's features "
                    "(local_features), none were given"
                )
            crop = self.roi_proj(local_features)  # H of the crop: (B, D, g, g)
            crop_attn = self.attention.attend(slot, crop.flatten(2).transpose(1, 2))
            local_map = crop * crop_attn.view(-1, 1, *crop.shape[-2:])
        coarse, fine = self.acgl(attentive, centroid, local_map)
        progress = self.progress(slot)
        if self.adaptive:
            # The weights follow the predicted progress; p learns from its own loss only.
            w_global, w_local = modulation_weights(
                progress.detach(), self.config.delta, self.config.tau
            )
        else:
            w_global = w_local = torch.ones_like(progress)
        tokens = torch.cat([w_global[:, None, None] * coarse, w_local[:, None, None] * fine], 1)
        return VisualOutput(
            tokens=tokens,
            progress=progress,
            attention=attn.view(-1, h, w),
            centroid=centroid,
            w_global=w_global,
            w_local=w_local,
            global_tokens=coarse,
            local_tokens=fine,
        )


class RawVisual(nn.Module):
    """The raw feature map as ACT's tokens (DINOv3ACT, MicroACT-3D, HLF)."""

    def __init__(self, config: PolicyConfig, in_channels: int, grid: tuple[int, int]) -> None:
        super().__init__()
        side = int(config.max_raw_tokens**0.5)
        self.pooled = (min(grid[0], side), min(grid[1], side))
        self.proj = nn.Conv2d(in_channels, config.dim, kernel_size=1)
        self.pos = nn.Parameter(torch.randn(self.pooled[0] * self.pooled[1], config.dim) * 0.02)

    def forward(self, features: torch.Tensor) -> VisualOutput:
        x = F.adaptive_avg_pool2d(self.proj(features), self.pooled)
        return VisualOutput(tokens=x.flatten(2).transpose(1, 2) + self.pos)


def _act(config: PolicyConfig) -> ACT:
    return ACT(
        config.dim,
        config.chunk,
        config.encoder_layers,
        config.decoder_layers,
        config.heads,
        config.feedforward,
        config.dropout,
        config.latent_dim,
        config.cvae_layers,
        attention_dropout=config.attention_dropout,
    )


def _visual_fields(visual: VisualOutput) -> dict[str, torch.Tensor | None]:
    return {
        "progress": visual.progress,
        "attention": visual.attention,
        "centroid": visual.centroid,
        "w_global": visual.w_global,
        "w_local": visual.w_local,
        "global_tokens": visual.global_tokens,
        "local_tokens": visual.local_tokens,
    }


class ACTPolicyModel(PolicyModel):
    """One visual module + ACT; ``forward`` is eq. 9."""

    def __init__(self, config: PolicyConfig, in_channels: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.config = config
        if config.previous_frame_gap < 0:
            raise ValueError(
                f"config field 'previous_frame_gap': expected >= 0, got {config.previous_frame_gap}"
            )
        if config.previous_frame_gap:
            in_channels *= 2  # visual_input stacks H_t and H_t - H_prev
        if config.method in MICROHOOK_METHODS:
            adaptive = config.method == "microhookact"
            self.visual: nn.Module = MicroHookVisual(config, in_channels, grid, adaptive)
            self.visual_tokens = config.global_pool**2 + config.local_size**2
        elif config.method in RAW_METHODS:
            self.visual = RawVisual(config, in_channels, grid)
            self.visual_tokens = self.visual.pooled[0] * self.visual.pooled[1]
        else:
            raise ValueError(
                f"config field 'method': expected one of {MODELS}, got {config.method!r}"
            )
        self.act = _act(config)

    def visual_input(self, features: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
        """The visual module's input: the map H_t, or with a ``previous_frame_gap``
        ``[H_t, H_t - H_prev]`` channel-wise. The change rather than H_prev itself: the
        motion cue the gap is for, and zero when nothing moved, so that on a still scene
        the model is MicroHookACT on H_t with the first half of the projection."""
        if not self.config.previous_frame_gap:
            return features
        if previous is None:
            raise ValueError(
                "previous: expected the feature map of the frame "
                f"{self.config.previous_frame_gap} cycles earlier (config field "
                "'previous_frame_gap'), got None"
            )
        return torch.cat([features, features - previous], dim=1)

    def _visual(
        self,
        features: torch.Tensor,
        previous: torch.Tensor | None,
        local_features: torch.Tensor | None,
    ) -> VisualOutput:
        """The visual module's output; only MicroHookACT's reads a ROI crop's map."""
        visual_input = self.visual_input(features, previous)
        if local_features is None:
            return self.visual(visual_input)
        return self.visual(visual_input, local_features)

    def predict_action_chunk(
        self,
        features: torch.Tensor,
        stage: torch.Tensor | None = None,
        *,
        previous: torch.Tensor | None = None,
        local_features: torch.Tensor | None = None,
    ) -> ModelOutput:
        visual = self._visual(features, previous, local_features)
        chunk, _, _ = self.act(visual.tokens)
        return ModelOutput(chunk, **_visual_fields(visual))

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """Eq. 9 on a batch of normalised chunks; returns (loss, its parts)."""
        actions, mask = batch["actions"], batch["mask"]
        visual = self._visual(
            batch["features"], batch.get("previous_features"), batch.get("local_features")
        )
        chunk, mu, logvar = self.act(visual.tokens, actions, mask)
        valid = mask[..., None].to(chunk.dtype)
        error = chunk - actions
        error = error.abs() if self.config.action_loss == "l1" else error.square()
        action = (error * valid).sum() / (valid.sum() * actions.shape[-1]).clamp(min=1)
        kl = kl_divergence(mu, logvar)
        total = action + self.config.beta_kl * kl
        parts = {self.config.action_loss: action.item(), "kl": kl.item()}
        if visual.progress is not None:
            l2 = F.mse_loss(visual.progress, batch["progress"])
            total = total + self.config.gamma_progress * l2
            parts["progress"] = l2.item()
        parts["loss"] = total.item()
        return total, parts


class HLFModel(PolicyModel):
    """Hierarchical baseline: a stage selector and one raw-feature ACT per stage.

    At inference the selector may only move a row's stage forward, like a high-level
    planner that does not re-enter finished subtasks."""

    def __init__(self, config: PolicyConfig, in_channels: int, grid: tuple[int, int]) -> None:
        super().__init__()
        if config.previous_frame_gap:
            raise ValueError(
                "config field 'previous_frame_gap': expected 0 for HLF (its selector reads "
                f"one frame), got {config.previous_frame_gap}"
            )
        self.config = config
        self.stages = nn.ModuleList(
            ACTPolicyModel(config.replace(method="dinov3act"), in_channels, grid)
            for _ in range(N_STAGES)
        )
        self.visual_tokens = self.stages[0].visual_tokens
        self.selector = nn.Sequential(
            nn.Conv2d(in_channels, config.dim, kernel_size=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(4),
            nn.Flatten(),
            nn.Linear(config.dim * 16, config.dim),
            nn.ReLU(),
            nn.Linear(config.dim, N_STAGES),
        )

    def predict_action_chunk(
        self,
        features: torch.Tensor,
        stage: torch.Tensor | None = None,
        *,
        previous: torch.Tensor | None = None,
        local_features: torch.Tensor | None = None,
    ) -> ModelOutput:
        """Each row's chunk from the policy of its stage: the later of the one it had
        (``stage``, default 0) and the selector's choice."""
        chosen = self.selector(features).argmax(dim=1)
        moved = chosen if stage is None else torch.maximum(stage.to(chosen.device), chosen)
        chunk = features.new_zeros(features.shape[0], self.config.chunk, 3)
        for s, policy in enumerate(self.stages):
            rows = moved == s
            if rows.any():
                chunk[rows] = policy.predict_action_chunk(features[rows]).chunk
        return ModelOutput(chunk, stage=moved)

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """Each stage policy's eq. 9 loss on its own samples, plus the selector's CE."""
        stage = batch.get("stage")
        if stage is None:
            raise ValueError("batch field 'stage': HLF needs the stage labels of the batch")
        ce = F.cross_entropy(self.selector(batch["features"]), stage)
        total = ce
        parts = {"selector_ce": ce.item()}
        for s, policy in enumerate(self.stages):
            rows = stage == s
            if rows.any():
                loss, _ = policy({name: value[rows] for name, value in batch.items()})
                total = total + loss * rows.float().mean()
        parts["loss"] = total.item()
        return total, parts


def build_model(config: PolicyConfig, in_channels: int, grid: tuple[int, int]) -> PolicyModel:
    """The model of ``config.method`` for a backbone with this channel count and grid."""
    if config.local_source == "roi" and config.method not in MICROHOOK_METHODS:
        raise ValueError(
            f"config field 'local_source': 'roi' replaces MicroHookACT's local tokens; "
            f"method {config.method!r} has none"
        )
    if config.action_loss not in ACTION_LOSSES:
        raise ValueError(
            f"config field 'action_loss': expected one of {ACTION_LOSSES}, got "
            f"{config.action_loss!r}"
        )
    if config.method == "hlf":
        return HLFModel(config, in_channels, grid)
    return ACTPolicyModel(config, in_channels, grid)
