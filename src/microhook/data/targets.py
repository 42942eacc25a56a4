"""Training targets computed from an episode's stage positions and threading flag.

Everything here is derived from ``position_R`` (P_t in {R}, um) and ``threading`` (b_t)
alone, as in the paper: no annotation beyond what teleoperation records.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

RHO_UM = 300.0
"""Progress scale rho of eq. 6: the stepped tip's length (um)."""
FINE_DISTANCE_RHO = 1.5
"""Distance to P_thr, in units of rho, below which fine alignment begins (= -delta_p)."""


class Stage(IntEnum):
    """Stage labels of the HLF baseline (its three sub-policies)."""

    COARSE = 0
    """Coarse in-plane alignment and the approach along C's Z, tip defocused."""
    FINE = 1
    """Fine alignment in focus, until the tip touches the loop's inner rim."""
    THREADING = 2
    """Threading: from the first threading command on."""


def _positions(position_R: np.ndarray) -> np.ndarray:
    p = np.asarray(position_R, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"position_R: expected shape (T, 3) with T >= 1, got {p.shape}")
    return p


def _threading_start(threading: np.ndarray, n: int) -> int:
    b = np.asarray(threading)
    if b.shape != (n,):
        raise ValueError(f"threading: expected shape ({n},), got {b.shape}")
    hits = np.flatnonzero(b == 1)
    if hits.size == 0:
        raise ValueError(
            "threading: the flag is 0 on all frames, so t_thr and P_thr (eq. 6) are "
            "undefined; this episode never reached threading and has no progress labels"
        )
    return int(hits[0])


def action_chunks(
    position_R: np.ndarray, R_CR: np.ndarray, k: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth action chunks of eq. 8: a_{t,i} = R_CR (P_{t+i} - P_t), i = 1..k.

    Returns ``chunks`` (T, k, 3) float32 in {C} (um), relative to the current position,
    and ``mask`` (T, k) bool, False where t + i runs past the last frame T - 1. Those
    padded entries hold R_CR (P_{T-1} - P_t), i.e. the needle holds still at its final
    position; losses should still ignore them through the mask.
    """
    p = _positions(position_R)
    r = np.asarray(R_CR, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"R_CR: expected shape (3, 3), got {r.shape}")
    if k < 1:
        raise ValueError(f"k: expected >= 1, got {k}")
    n = p.shape[0]
    future = np.arange(n)[:, None] + np.arange(1, k + 1)[None, :]  # (T, k)
    mask = future <= n - 1
    delta = p[np.minimum(future, n - 1)] - p[:, None, :]  # (T, k, 3) in {R}
    return (delta @ r.T).astype(np.float32), mask


def progress_labels(
    position_R: np.ndarray, threading: np.ndarray, rho: float = RHO_UM
) -> np.ndarray:
    """Progress labels of eq. 6: p_t = sgn(t - t_thr) ||P_t - P_thr|| / rho, (T,) float32.

    t_thr is the first frame with b_t = 1 and P_thr its position (the loop's position).
    Labels are negative while approaching, 0 at t_thr and positive while threading.
    Raises ValueError if the episode never threads.
    """
    p = _positions(position_R)
    if not rho > 0:
        raise ValueError(f"rho: expected > 0, got {rho}")
    t_thr = _threading_start(threading, p.shape[0])
    dist = np.linalg.norm(p - p[t_thr], axis=1)
    sign = np.sign(np.arange(p.shape[0]) - t_thr)
    return (sign * dist / rho).astype(np.float32)


def frames_from_switch(threading: np.ndarray) -> np.ndarray:
    """Each frame's index relative to t_thr, the first frame with b_t = 1: (T,) int64,
    negative while approaching, 0 at t_thr. Raises ValueError if the episode never
    threads."""
    b = np.asarray(threading)
    return np.arange(b.size) - _threading_start(b, b.size)


def stage_labels(
    position_R: np.ndarray,
    threading: np.ndarray,
    rho: float = RHO_UM,
    fine_distance_rho: float = FINE_DISTANCE_RHO,
) -> np.ndarray:
    """Per-frame :class:`Stage` labels (T,) int64 for the HLF baseline.

    Rule: THREADING from t_thr (b_t = 1) on; before it, FINE from the first frame with
    ||P_t - P_thr|| < ``fine_distance_rho`` * rho (default 1.5 rho = 450 um, the distance
    at which the tip comes into focus, eq. 7's delta_p) up to t_thr; COARSE before that.
    Positions, not command step sizes, define the switch, so scripted and human
    demonstrations are labelled alike; labels never go back (0...0 1...1 2...2), as the
    hooking strategy is unidirectional. Raises ValueError if the episode never threads.
    """
    p = _positions(position_R)
    if not rho > 0 or not fine_distance_rho > 0:
        raise ValueError(f"rho and fine_distance_rho: expected > 0, got {rho}, {fine_distance_rho}")
    t_thr = _threading_start(threading, p.shape[0])
    near = np.linalg.norm(p[: t_thr + 1] - p[t_thr], axis=1) < fine_distance_rho * rho
    t_fine = int(np.argmax(near))  # near[t_thr] is True: distance 0
    labels = np.full(p.shape[0], Stage.THREADING, dtype=np.int64)
    labels[:t_thr] = Stage.FINE
    labels[:t_fine] = Stage.COARSE
    return labels
