"""Metrics: success rates with Wilson intervals, Fisher's exact test between two methods'
success rates, attention recall and focality (paper Table II)."""

from __future__ import annotations

import math

import numpy as np

TABLE_TWO_FRAMES = 50
"""Clear-tip frames of closed-loop rollouts that each Table II row averages."""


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


def fisher_exact_p(successes_a: int, trials_a: int, successes_b: int, trials_b: int) -> float:
    """Two-sided p of Fisher's exact test that two methods succeed equally often.

    With the margins fixed, the successes of ``a`` are hypergeometric; p sums the
    probabilities of every split of the successes no more probable than the observed
    one. Integer arithmetic, so ties are exact."""
    for name, k, n in (("a", successes_a, trials_a), ("b", successes_b, trials_b)):
        if n <= 0:
            raise ValueError(f"trials_{name}: expected > 0, got {n}")
        if not 0 <= k <= n:
            raise ValueError(f"successes_{name}: expected 0..{n}, got {k}")
    total = successes_a + successes_b
    weights = [
        math.comb(trials_a, x) * math.comb(trials_b, total - x)
        for x in range(max(0, total - trials_b), min(total, trials_a) + 1)
    ]
    observed = math.comb(trials_a, successes_a) * math.comb(trials_b, successes_b)
    extreme = sum(w for w in weights if w <= observed)
    return min(1.0, extreme / math.comb(trials_a + trials_b, total))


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
