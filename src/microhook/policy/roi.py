"""MicroHookACT's local tokens from the full-resolution ROI (``local_source: "roi"``).

The global pass resizes the 384 px ROI for the backbone (224 px in the cpu preset, 55 um
tokens). With ``local_source: "roi"`` the local tokens come instead from a crop of the
full-resolution frame, ``roi_crop_px`` square, run through the same backbone at stride
patch / 2 (112 px at stride 7: 15x15 tokens of about 16 um). The crop is centred on the
attention peak of a *locator*: the projection and object attention of a trained
MicroHookACT run (``roi_locator``) on the global map. A fixed locator, not the policy's
own attention, so that the crops, like the global features, can be computed once per
frame and cached before training.

This module owns the locator (reading it from a trained run, and the copy every run
that uses it keeps in ``RUN/locator/``, so that the run stands alone), the crop boxes at
its peak, the crop frames source the feature cache computes, the crop backbone, and
``RoiCropper``, which chains them for inference and for training without the cache.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from microhook.files import atomic_directory
from microhook.policy.attention import ObjectAttention, attention_peak
from microhook.policy.backbones import VIT_PRESETS, Backbone, backbone_for
from microhook.policy.backbones.base import file_sha256
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.modeling_microhook import MICROHOOK_METHODS

LOCATOR_DIR = "locator"
"""A ROI run's copy of its locator, beside its config.json."""
LOCATOR_FILES = ("config.json", "backbone.json", "visual.safetensors", "source.json")
"""What ``LOCATOR_DIR`` holds: the locator run's config and backbone description, its
projection and object attention weights, and where they were copied from."""
BACKBONE_FIELDS = ("name", "weights_id", "block", "stride", "input_size", "version")
"""The backbone description fields the locator's and the run's global pass must share
(those that define the features, as the feature cache's key)."""


class Locator(nn.Module):
    """A trained run's 1x1 projection and object attention: global features -> the
    attention map A^L, and its peak cell. Frozen."""

    def __init__(self, config: PolicyConfig, in_channels: int, identity: str) -> None:
        super().__init__()
        self.config = config
        self.identity = identity
        """``sha256:`` of its weights and of the fields they are used with."""
        self.proj = nn.Conv2d(in_channels, config.dim, kernel_size=1)
        self.attention = ObjectAttention(config.dim, config.slot_iterations)
        self.requires_grad_(False)

    def peak(self, features: torch.Tensor) -> torch.Tensor:
        """(B, 2) peak cell (x, y) of the attention on (B, C, h, w) features, in token
        units (cell centres at 0.5, 1.5, ...)."""
        _, _, h, w = features.shape
        attn, _ = self.attention(self.proj(features).flatten(2).transpose(1, 2))
        return attention_peak(attn, h, w)

    @classmethod
    def from_state(
        cls, config: PolicyConfig, state: dict[str, torch.Tensor], in_channels: int, source: str
    ) -> Locator:
        """The locator of ``config`` with the weights ``state`` (read from ``source``)."""
        locator = cls(config, in_channels, _identity(config, state))
        expected = locator.state_dict()
        if set(state) != set(expected) or any(
            state[k].shape != v.shape for k, v in expected.items()
        ):
            raise ValueError(
                f"{source}: the locator's weights do not fit its config for a backbone of "
                f"{in_channels} channels (expected {sorted(expected)[:3]}...)"
            )
        locator.load_state_dict(state)
        return locator


def _identity(config: PolicyConfig, state: dict[str, torch.Tensor]) -> str:
    digest = hashlib.sha256(f"dim={config.dim};iterations={config.slot_iterations}".encode())
    for name in sorted(state):
        tensor = state[name].detach().to(torch.float32).contiguous().cpu()
        digest.update(f"{name}:{tuple(tensor.shape)}".encode())
        digest.update(tensor.numpy().tobytes())
    return "sha256:" + digest.hexdigest()


def _check_backbone(described: dict[str, Any], backbone: Backbone, source: Path) -> None:
    mine = backbone.describe()
    for field in BACKBONE_FIELDS:
        if described.get(field) != mine[field]:
            raise ValueError(
                f"{source}: field '{field}': the locator was trained on {described.get(field)!r}, "
                f"the run's global backbone has {mine[field]!r}; a locator must see the "
                "run's own global features (config field 'roi_locator')"
            )


def read_locator_run(path: Path, backbone: Backbone) -> tuple[Locator, dict[str, Any]]:
    """The locator of the trained run at ``path`` (config field ``roi_locator``) and its
    backbone description, checked against the run's global ``backbone``."""
    path = Path(path).expanduser()
    what = "a trained MicroHookACT run (config.json, backbone.json, best/model.safetensors)"
    if not path.is_dir():
        raise FileNotFoundError(
            f"config field 'roi_locator': no run directory at {path}; expected {what}"
        )
    for name in ("config.json", "backbone.json", "best/model.safetensors"):
        if not (path / name).is_file():
            raise FileNotFoundError(
                f"config field 'roi_locator': {path / name} is missing; expected {what}"
            )
    config = PolicyConfig.load(path / "config.json")
    if config.method not in MICROHOOK_METHODS:
        raise ValueError(
            f"{path / 'config.json'}: field 'method': a locator (config field 'roi_locator') "
            f"must be one of {list(MICROHOOK_METHODS)}, got {config.method!r}"
        )
    described = json.loads((path / "backbone.json").read_text())
    _check_backbone(described, backbone, path / "backbone.json")
    weights = path / "best" / "model.safetensors"
    prefixes = ("visual.proj.", "visual.attention.")
    state = {
        name.removeprefix("visual."): tensor
        for name, tensor in load_file(weights).items()
        if name.startswith(prefixes)
    }
    locator = Locator.from_state(config, state, backbone.out_channels, str(weights))
    return locator, {
        "run": str(path.resolve()),
        "weights": "sha256:" + file_sha256(weights),
        "backbone": described,
    }


def save_locator(locator: Locator, record: dict[str, Any], run: Path) -> None:
    """Copy what ``locator`` needs into ``run/locator/`` (replacing an older copy), so
    that the run loads without the locator's own directory."""
    with atomic_directory(Path(run) / LOCATOR_DIR, replace=True) as tmp:
        (tmp / "config.json").write_text(locator.config.to_json())
        (tmp / "backbone.json").write_text(json.dumps(record["backbone"], indent=2))
        state = {k: v.contiguous() for k, v in locator.state_dict().items()}
        save_file(state, tmp / "visual.safetensors")
        source = {"run": record["run"], "weights": record["weights"], "identity": locator.identity}
        (tmp / "source.json").write_text(json.dumps(source, indent=2))


def read_locator_copy(run: Path, backbone: Backbone) -> Locator:
    """The locator a ROI run copied into ``run/locator/``."""
    directory = Path(run) / LOCATOR_DIR
    for name in LOCATOR_FILES:
        if not (directory / name).is_file():
            raise FileNotFoundError(
                f"{directory / name}: missing; a run with local_source 'roi' keeps its "
                f"locator's {', '.join(LOCATOR_FILES)} in {directory}"
            )
    config = PolicyConfig.load(directory / "config.json")
    _check_backbone(
        json.loads((directory / "backbone.json").read_text()),
        backbone,
        directory / "backbone.json",
    )
    weights = directory / "visual.safetensors"
    return Locator.from_state(config, load_file(weights), backbone.out_channels, str(weights))


# --------------------------------------------------------------------------- the crop


def roi_stride(config: PolicyConfig) -> int:
    """The crop backbone's stride: half the ViT's patch."""
    return VIT_PRESETS[config.backbone].patch // 2


def roi_grid_side(config: PolicyConfig) -> int:
    """Side of the crop's token map."""
    patch = VIT_PRESETS[config.backbone].patch
    return (config.roi_crop_px - patch) // roi_stride(config) + 1


def check_roi_config(config: PolicyConfig) -> None:
    """Refuse a ``local_source: "roi"`` config that cannot work, naming the field."""
    if config.method not in MICROHOOK_METHODS:
        raise ValueError(
            f"config field 'local_source': 'roi' replaces MicroHookACT's local tokens, so "
            f"the method must be one of {list(MICROHOOK_METHODS)}, got {config.method!r}"
        )
    if config.backbone not in VIT_PRESETS:
        raise ValueError(
            f"config field 'backbone': local_source 'roi' runs a ViT at stride patch / 2; "
            f"expected one of {sorted(VIT_PRESETS)}, got {config.backbone!r}"
        )
    if config.previous_frame_gap:
        # The change H_t - H_prev widens the global map's projection, but the crop moves
        # with the locator's peak, so no change of the crop's own map is defined.
        raise ValueError(
            "config fields 'local_source' and 'previous_frame_gap': local_source 'roi' "
            f"expects previous_frame_gap 0 (a run reads one or the other), got "
            f"{config.previous_frame_gap}"
        )
    if config.learnable_backbone:
        raise ValueError(
            "config field 'learnable_backbone': expected false with local_source 'roi' "
            "(the crop pass uses the frozen backbone's weights)"
        )
    if not config.roi_locator:
        raise ValueError(
            "config field 'roi_locator': local_source 'roi' needs a trained MicroHookACT "
            "run directory whose attention peak places the crop"
        )
    patch, stride = VIT_PRESETS[config.backbone].patch, roi_stride(config)
    if config.roi_crop_px < patch or (config.roi_crop_px - patch) % stride:
        raise ValueError(
            f"config field 'roi_crop_px': expected {patch} + a multiple of {stride} "
            f"(patch {patch}, stride {stride}), got {config.roi_crop_px}"
        )
    if config.local_size > roi_grid_side(config):
        raise ValueError(
            f"config field 'local_size': expected at most the crop's {roi_grid_side(config)} "
            f"tokens a side (roi_crop_px {config.roi_crop_px}), got {config.local_size}"
        )


def roi_backbone_for(config: PolicyConfig) -> Backbone:
    """The crop pass: the run's frozen ViT at stride patch / 2 on ``roi_crop_px``."""
    return backbone_for(
        config.replace(backbone_stride=roi_stride(config), input_size=config.roi_crop_px)
    )


@dataclass(frozen=True)
class TokenGeometry:
    """Where a ViT's tokens lie in its input: token i's patch covers input pixels
    [i stride, i stride + patch) of an ``input_size`` square."""

    patch: int
    stride: int
    input_size: int

    @classmethod
    def of(cls, backbone: Backbone) -> TokenGeometry:
        return cls(VIT_PRESETS[backbone.name].patch, backbone.stride, backbone.input_size)


def crop_boxes(
    peaks: torch.Tensor, geometry: TokenGeometry, frame_size: Sequence[int], crop_px: int
) -> torch.Tensor:
    """(B, 2) int64 top-left corners (x0, y0), in frame pixels, of the ``crop_px`` squares
    centred on ``peaks`` (B, 2) (token units of a map with this ``geometry``: cell
    centres at 0.5, 1.5, ...), moved inside a frame of ``frame_size`` (H, W).

    Cell centre i + 0.5 is input pixel i stride + patch / 2, scaled by the frame's size
    over the backbone's input size."""
    height, width = int(frame_size[0]), int(frame_size[1])
    if crop_px > min(height, width):
        raise ValueError(
            f"config field 'roi_crop_px': {crop_px} px is larger than the {height}x{width} frame"
        )
    scale = peaks.new_tensor([width, height]) / geometry.input_size
    centres = ((peaks - 0.5) * geometry.stride + geometry.patch / 2.0) * scale
    corners = torch.floor(centres - crop_px / 2.0 + 0.5).to(torch.int64)
    limits = torch.tensor([width - crop_px, height - crop_px], device=corners.device)
    return torch.minimum(corners.clamp(min=0), limits)


class RoiCrops:
    """A feature-cache frames source: frame i of ``base`` cut to the ``crop_px`` square
    at ``boxes[i]`` (x0, y0). The boxes are part of the cache key (``key_extra``)."""

    def __init__(self, base: Any, boxes: np.ndarray, crop_px: int) -> None:
        if len(boxes) != len(base):
            raise ValueError(f"expected a box per frame ({len(base)}), got {len(boxes)}")
        self.base, self.boxes, self.crop_px = base, np.asarray(boxes, np.int64), crop_px

    def __len__(self) -> int:
        return len(self.base)

    def content_hash(self) -> str:
        return self.base.content_hash()

    def key_extra(self, extra: dict[str, Any], locator: str) -> dict[str, Any]:
        """The base source's key extra, plus the locator and every crop's place."""
        roi = {"locator": locator, "crop_px": self.crop_px, "boxes": self.boxes.tolist()}
        return {**extra, "roi": roi}

    def __getitem__(self, index: int) -> np.ndarray:
        x0, y0 = (int(v) for v in self.boxes[index])
        return np.ascontiguousarray(
            self.base[index][y0 : y0 + self.crop_px, x0 : x0 + self.crop_px]
        )


class RoiCropper(nn.Module):
    """Global features -> locator peak -> full-resolution crop -> the crop backbone's map."""

    def __init__(
        self, config: PolicyConfig, locator: Locator, global_backbone: Backbone, crop: Backbone
    ) -> None:
        super().__init__()
        check_roi_config(config)
        self.crop_px = config.roi_crop_px
        self.locator = locator
        self.geometry = TokenGeometry.of(global_backbone)
        self.backbone = crop

    def boxes(self, features: torch.Tensor, frame_size: Sequence[int]) -> torch.Tensor:
        """(B, 2) crop corners for (B, C, h, w) global features of frames of ``frame_size``."""
        peaks = self.locator.peak(features.float())
        return crop_boxes(peaks, self.geometry, frame_size, self.crop_px)

    def forward(self, images: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, H, W) and their global features -> crop features (B, C, g, g)."""
        s = self.crop_px
        boxes = self.boxes(features, images.shape[-2:]).tolist()
        crops = torch.stack([images[i, :, y : y + s, x : x + s] for i, (x, y) in enumerate(boxes)])
        return self.backbone(crops)

    def crop_sources(
        self, sources: list[list[tuple[Any, dict[str, Any]]]], features: list[Any], progress: bool
    ) -> list[list[tuple[RoiCrops, dict[str, Any]]]]:
        """For each feature array's sources (the trainer's) and their cached global
        features (one array of ``parts`` per list), the crop sources at the locator's
        peaks, with their cache key extras."""
        total = sum(len(frames) for group in sources for frames, _ in group)
        out = []
        device = self.backbone.mean_px.device
        with (
            torch.inference_mode(),
            tqdm(total=total, unit="frame", desc="locating crops", disable=not progress) as bar,
        ):
            for group, stacked in zip(sources, features, strict=True):
                crops = []
                for (frames, extra), part in zip(group, stacked.parts, strict=True):
                    frame_size = frames[0].shape[:2]
                    boxes = []
                    for start in range(0, len(part), 64):
                        batch = torch.from_numpy(
                            np.array(part[start : start + 64], dtype=np.float32)
                        )
                        boxes.append(self.boxes(batch.to(device), frame_size).cpu().numpy())
                        bar.update(len(batch))
                    source = RoiCrops(frames, np.concatenate(boxes), self.crop_px)
                    crops.append((source, source.key_extra(extra, self.locator.identity)))
                out.append(crops)
        return out


def cropper_of_run(run: Path, config: PolicyConfig, backbone: Backbone) -> RoiCropper:
    """A saved ROI run's crop pass, with the locator it copied (``run/locator/``)."""
    return RoiCropper(config, read_locator_copy(run, backbone), backbone, roi_backbone_for(config))


def training_cropper(
    config: PolicyConfig,
    backbone: Backbone,
    run: Path | None = None,
    resume: bool = False,
    write: bool = True,
) -> RoiCropper:
    """The crop pass of a training on the global ``backbone``: a resumed ``run`` keeps the
    locator it copied; otherwise the run named by ``roi_locator`` is read and (with
    ``write``) copied into ``run``."""
    check_roi_config(config)
    if run is not None and resume and (Path(run) / LOCATOR_DIR).is_dir():
        locator = read_locator_copy(run, backbone)
    else:
        locator, record = read_locator_run(Path(str(config.roi_locator)), backbone)
        if run is not None and write:
            save_locator(locator, record, run)
    return RoiCropper(config, locator, backbone, roi_backbone_for(config))
