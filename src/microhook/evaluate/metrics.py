"""Metrics: success rates with Wilson intervals, execution time, attention recall and
focality (paper Table II)."""

from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default)."""
    if trials <= 0:
        raise ValueError(f"trials: expected > 0, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes: expected 0..{trials}, got {successes}")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def box_mask(shape: tuple[int, int], boxes: list[np.ndarray]) -> np.ndarray:
    """Union of pixel boxes (u0, v0, u1, v1) as a boolean mask of ``shape`` (H, W),
    counting pixels whose centre lies inside a box."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w] + 0.5
    mask = np.zeros(shape, dtype=bool)
    for u0, v0, u1, v1 in boxes:
        mask |= (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
    return mask


def attention_recall_focality(
    attention: np.ndarray, truth: np.ndarray, threshold: float = 0.5
) -> tuple[float, float]:
    """Recall = |A & G| / |G|, focality = |A & G| / |A|, with A = attention > threshold
    (the attention map resized to the truth mask beforehand). Focality is 0 when nothing
    is attended."""
    region = attention > threshold
    overlap = float(np.logical_and(region, truth).sum())
    recall = overlap / max(float(truth.sum()), 1.0)
    focality = overlap / float(region.sum()) if region.any() else 0.0
    return recall, focality
