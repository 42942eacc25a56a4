"""Inference API: ``Policy.load(RUN)`` then ``policy.act(image)``.

``act`` runs backbone + head on one 384x384 RGB frame and returns the action chunk in
{C} (um, denormalised with the training split's statistics) with what there is to
visualise: the object attention map, its centroid, the predicted progress and the
modulation weights. HLF keeps its current stage between calls (``reset()`` starts a new
rollout); its selector may only move the stage forward, like a high-level planner that
does not re-enter finished subtasks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from microhook.data.dataset import NormStats
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.modeling_microhook import HLFModel, build_model


@dataclass
class PolicyOutput:
    """One call's chunk and visualisation."""

    chunk: np.ndarray
    """(k, 3) relative moves in {C}, um, for the next k cycles."""
    attention: np.ndarray | None = None
    """(h, w) object attention A^L in [0, 1] (MicroHookACT variants)."""
    centroid: np.ndarray | None = None
    """(x, y) attention centroid in token units."""
    progress: float | None = None
    """Predicted action progress p."""
    w_global: float | None = None
    """Modulation weight of the global coarse tokens."""
    w_local: float | None = None
    """Modulation weight of the local fine tokens."""
    stage: int | None = None
    """HLF: the stage whose policy produced the chunk."""
    global_tokens: np.ndarray | None = None
    """(64, D) F_GC before modulation."""
    local_tokens: np.ndarray | None = None
    """(121, D) F_LF before modulation."""


class Policy:
    """A trained policy with its frozen backbone, ready for closed-loop control."""

    def __init__(
        self,
        config: PolicyConfig,
        backbone: torch.nn.Module,
        model: torch.nn.Module,
        stats: NormStats,
    ) -> None:
        self.config = config
        self.backbone = backbone.eval()
        self.model = model.eval()
        self.stats = stats
        self.stage = 0

    @classmethod
    def load(cls, run: Path, checkpoint: str = "best") -> Policy:
        """Load ``run/<checkpoint>`` (best by validation, or last) with its config."""
        from microhook.train.trainer import backbone_for

        run = Path(run)
        config = PolicyConfig.load(run / "config.json")
        weights = run / checkpoint / "model.safetensors"
        if not weights.is_file():
            raise FileNotFoundError(f"{weights}: no checkpoint (expected a training run directory)")
        stats = NormStats.load(run / "norm_stats.json")
        backbone = backbone_for(config)
        model = build_model(config, backbone.out_channels, backbone.grid_size())
        state = load_file(weights)
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        if missing or unexpected:
            raise ValueError(
                f"{weights}: checkpoint does not match the model of {run / 'config.json'} "
                f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
            )
        for name, tensor in expected.items():
            if state[name].shape != tensor.shape:
                raise ValueError(
                    f"{weights}: field '{name}': shape {tuple(state[name].shape)}, "
                    f"expected {tuple(tensor.shape)} from {run / 'config.json'}"
                )
        model.load_state_dict(state)
        return cls(config, backbone, model, stats)

    def reset(self) -> None:
        """Start a new rollout (HLF's stage goes back to coarse alignment)."""
        self.stage = 0

    @torch.no_grad()
    def act(self, image: np.ndarray) -> PolicyOutput:
        """The chunk for one uint8 (H, W, 3) RGB frame."""
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image: expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None]
        features = self.backbone(x)
        if isinstance(self.model, HLFModel):
            logits = self.model.selector(features)
            self.stage = max(self.stage, int(logits.argmax(dim=1)))
            chunk = self.model.stages[self.stage](features)[0]
            return PolicyOutput(self._denormalise(chunk), stage=self.stage)
        chunk, visual, _, _ = self.model(features)
        out = PolicyOutput(self._denormalise(chunk))
        if visual.attention is not None:
            out.attention = visual.attention[0].numpy()
            out.centroid = visual.centroid[0].numpy()
            out.progress = float(visual.progress[0])
            out.w_global = float(visual.w_global[0])
            out.w_local = float(visual.w_local[0])
            out.global_tokens = visual.global_tokens[0].numpy()
            out.local_tokens = visual.local_tokens[0].numpy()
        return out

    def _denormalise(self, chunk: torch.Tensor) -> np.ndarray:
        return self.stats.denormalize_actions(chunk[0].numpy().astype(np.float64))
