"""Image augmentations of the paper (colour jitter, illumination change, Gaussian blur,
small scale and translation), applied before the frozen backbone so that each augmented
copy's features can be cached like any other frames.

An augmented copy is deterministic: frame i of copy c of a source always gets the same
transform (seeded by ``(seed, copy, source hash, i)``), so the cache key (spec + copy
index + frames) is honest.
Translation and scale leave the action targets unchanged: the chunk is the needle's
motion relative to itself, and the tip-loop offset survives a shift of the whole image.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentSpec:
    """Ranges of the random image changes (uniform in +/- each value unless stated)."""

    brightness: float = 0.2
    """Relative brightness change."""
    contrast: float = 0.2
    """Relative contrast change about the image mean."""
    saturation: float = 0.25
    """Relative saturation change."""
    hue_deg: float = 8.0
    """Hue rotation (degrees)."""
    colour_filter: float = 0.0
    """A random coloured filter in the light path (a tinted sheet behind the electrode,
    a filter, the lamp's colour): each channel is scaled by its own transmission, drawn
    uniformly in [1 - colour_filter, 1]. 0: off. Hue rotation cannot stand in for it: a
    bright field is nearly grey, and rotating a grey's hue leaves it grey."""
    illumination: float = 0.15
    """Amplitude of a random linear illumination gradient across the image."""
    blur_probability: float = 0.5
    """Chance of a Gaussian blur."""
    blur_sigma_px: float = 1.5
    """Largest blur sigma."""
    scale: float = 0.05
    """Relative zoom change."""
    translate_px: float = 12.0
    """Largest shift along each image axis."""

    def as_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        if not self.colour_filter:  # absent when off: the cache keys stay as they were
            del values["colour_filter"]
        return values


def augment(image: np.ndarray, spec: AugmentSpec, rng: np.random.Generator) -> np.ndarray:
    """One random augmentation of a uint8 (H, W, 3) RGB image."""
    h, w = image.shape[:2]
    x = image.astype(np.float32) / 255.0
    # Geometry: zoom about the centre and shift, replicating the border.
    zoom = 1.0 + rng.uniform(-spec.scale, spec.scale)
    shift = rng.uniform(-spec.translate_px, spec.translate_px, size=2)
    matrix = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), 0.0, zoom)
    matrix[:, 2] += shift
    x = cv2.warpAffine(x, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if rng.random() < spec.blur_probability:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, spec.blur_sigma_px))
    # Colour: hue and saturation in HSV, then brightness and contrast.
    hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-spec.hue_deg, spec.hue_deg)) % 360.0
    hsv[..., 1] = np.clip(
        hsv[..., 1] * (1.0 + rng.uniform(-spec.saturation, spec.saturation)), 0, 1
    )
    x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if spec.colour_filter:  # drawn only when on: the other draws stay as they were
        x *= rng.uniform(1.0 - spec.colour_filter, 1.0, size=3).astype(np.float32)
    mean = x.mean()
    x = (x - mean) * (1.0 + rng.uniform(-spec.contrast, spec.contrast)) + mean
    x *= 1.0 + rng.uniform(-spec.brightness, spec.brightness)
    # Illumination: a random linear gradient of the lamp across the field.
    angle = rng.uniform(0, 2 * np.pi)
    ramp = (
        np.cos(angle) * (np.arange(w) - w / 2)[None, :]
        + np.sin(angle) * (np.arange(h) - h / 2)[:, None]
    )
    x *= (1.0 + spec.illumination * rng.uniform(0, 1) * ramp / (0.5 * max(h, w)))[..., None]
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


class AugmentedFrames:
    """Copy ``copy`` (>= 1) of a frames source, each frame augmented deterministically.

    With ``previous_gap`` g > 0 it is the copy's previous frames instead: frame i is the
    source's frame max(i - g, 0) under frame i's transform, so that it differs from frame
    i of the copy only by what changed in the scene (a model that reads the change since
    an earlier frame trains on it, ``train.trainer.feature_sources``)."""

    def __init__(
        self, base: Any, spec: AugmentSpec, copy: int, seed: int = 0, previous_gap: int = 0
    ) -> None:
        if previous_gap < 0:
            raise ValueError(f"previous_gap: expected >= 0, got {previous_gap}")
        self.base, self.spec, self.copy, self.seed = base, spec, copy, seed
        self.previous_gap = previous_gap

    def __len__(self) -> int:
        return len(self.base)

    def content_hash(self) -> str:
        return self.base.content_hash()

    def key_extra(self) -> dict[str, Any]:
        extra = {"augment": self.spec.as_dict(), "copy": self.copy, "seed": self.seed}
        if self.previous_gap:  # absent otherwise: the copies' cache keys stay as they were
            extra["previous_gap"] = self.previous_gap
        return extra

    def __getitem__(self, index: int) -> np.ndarray:
        # The source's hash in the seed: frame t of two episodes gets different draws.
        stream = int(self.base.content_hash()[:15], 16)
        rng = np.random.default_rng([self.seed, self.copy, stream, index])
        return augment(self.base[max(index - self.previous_gap, 0)], self.spec, rng)
