"""The in-plane miss at the loop: how far the needle's point is from the loop's centre, in
R's X-Y, when it first comes down to the loop's plane.

This is the precision the hook needs and the `fme_pushed` failure lacks: with the axis
more than the hole's radius less the needle's off the centre, the needle presses the
electrode instead of entering the hole. As a continuous closed-loop measure it separates
recipes on fewer rollouts than a success count. The loop is taken where it rests at the
take's first cycle: a rim pushed or dragged moves the loop with the needle, and against
the moved loop a needle pressing the electrode would never reach its plane. The crossing
is the first cycle at which the point is at or below that centre's height (R's Z, +
down), interpolated linearly between that cycle and the one before; a take that never
comes down that far has none. A take that never does is told by its heights above the
loop's plane: where it started and the closest it came (a policy that hovers far above
the loop until the time limit, against one that came down beside it).

Sources: a ``rollouts.json`` of ``microhook evaluate`` (positions and loop in {C}, turned
back to {R} with the rotation of each row's setup), or a directory of HDF5 episodes
(their ground truth ``gt/tip_R`` and ``gt/loop_R``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from microhook.data.episode import read_episode
from microhook.sim.config import load_setup
from microhook.sim.geometry import rotation_camera_from_robot


@dataclass(frozen=True)
class Crossing:
    """One take's miss at the loop's plane."""

    setup: str
    outcome: str
    offset_um: float | None
    """In-plane distance of the point from the loop centre at the crossing; None: the
    point never came down to the loop's plane."""
    start_height_um: float
    """Height of the point above the loop's plane at the first cycle (R's -Z)."""
    closest_height_um: float
    """Its least height above that plane (negative: it went below)."""


def crossing_offset(tip_R: np.ndarray, loop_R: np.ndarray) -> float | None:
    """In-plane distance (um) of (T, 3) ``tip_R`` from the loop's first-cycle centre in
    (T, 3) ``loop_R`` where the tip first reaches its height, or None if it never does."""
    tip_R, loop_R = np.asarray(tip_R, float), np.asarray(loop_R, float)
    if tip_R.shape != loop_R.shape or tip_R.ndim != 2 or tip_R.shape[1] != 3:
        raise ValueError(
            f"tip_R and loop_R: expected two (T, 3) arrays, got {tip_R.shape} and {loop_R.shape}"
        )
    offset = tip_R - loop_R[0]
    below = np.flatnonzero(offset[:, 2] >= 0.0)
    if len(below) == 0:
        return None
    t = int(below[0])
    if t == 0:
        return float(np.hypot(*offset[0, :2]))
    above, at = offset[t - 1], offset[t]
    share = -above[2] / (at[2] - above[2])
    return float(np.hypot(*(above[:2] + share * (at[:2] - above[:2]))))


def _crossing(setup: str, outcome: str, tip_R: np.ndarray, loop_R: np.ndarray) -> Crossing:
    offset = crossing_offset(tip_R, loop_R)
    height = loop_R[0, 2] - np.asarray(tip_R, float)[:, 2]  # Z is down
    return Crossing(setup, outcome, offset, float(height[0]), float(height.min()))


def _rotation(setup: str, cache: dict[str, np.ndarray]) -> np.ndarray:
    if setup not in cache:
        cache[setup] = rotation_camera_from_robot(np.deg2rad(load_setup(setup).optics.tilt_deg))
    return cache[setup]


def rollout_crossings(path: Path) -> list[Crossing]:
    """The crossings of a ``rollouts.json``'s rows."""
    rows = json.loads(Path(path).read_text())
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a list of rollout rows, got {type(rows).__name__}")
    rotations: dict[str, np.ndarray] = {}
    crossings = []
    for i, row in enumerate(rows):
        for name in ("setup", "outcome", "positions_C", "loop_C"):
            if name not in row:
                raise ValueError(
                    f"{path}: row {i}: field {name!r} missing (rollouts.json of `microhook "
                    "evaluate` at 2026-12-21 or later records 'loop_C')"
                )
        R_CR = _rotation(row["setup"], rotations)
        # Rows are vectors in {C}: v_R = R_CR^T v_C, so as rows v_C @ R_CR.
        tip_R = np.asarray(row["positions_C"], float) @ R_CR
        loop_R = np.asarray(row["loop_C"], float) @ R_CR
        if len(tip_R) != len(loop_R):
            raise ValueError(
                f"{path}: row {i}: 'positions_C' has {len(tip_R)} cycles, 'loop_C' {len(loop_R)}"
            )
        crossings.append(_crossing(row["setup"], row["outcome"], tip_R, loop_R))
    return crossings


def episode_crossings(directory: Path) -> list[Crossing]:
    """The crossings of a directory's HDF5 episodes (those with ground truth)."""
    files = sorted(Path(directory).glob("*.h5"))
    if not files:
        raise ValueError(f"{directory}: expected HDF5 episodes (*.h5), found none")
    crossings = []
    for file in files:
        episode = read_episode(file, images=False)
        if episode.gt is None:
            continue
        crossings.append(
            _crossing(episode.setup, episode.outcome, episode.gt.tip_R, episode.gt.loop_R)
        )
    if not crossings:
        raise ValueError(f"{directory}: no episode has simulator ground truth (gt/)")
    return crossings


def crossings_of(source: Path) -> list[Crossing]:
    """A ``rollouts.json`` (or an evaluation directory holding one), or a directory of
    episodes."""
    source = Path(source)
    if source.is_dir() and (source / "rollouts.json").is_file():
        source = source / "rollouts.json"
    if source.is_file():
        return rollout_crossings(source)
    if source.is_dir():
        return episode_crossings(source)
    raise ValueError(f"{source}: expected a rollouts.json or a directory of episodes")


def _statistics(offsets: Iterable[float]) -> dict[str, Any]:
    values = np.asarray(list(offsets), float)
    if len(values) == 0:
        return {"takes": 0, "median_um": None, "quartiles_um": None}
    q1, median, q3 = np.percentile(values, [25, 50, 75])
    quartiles = [float(q1), float(q3)]
    return {"takes": len(values), "median_um": float(median), "quartiles_um": quartiles}


def summarize(crossings: list[Crossing]) -> dict[str, Any]:
    """Median and quartiles of the miss overall, by outcome and by setup, with the takes
    that never reached the loop's plane counted apart (their start and closest heights
    above it, by outcome)."""
    reached = [c for c in crossings if c.offset_um is not None]
    above = [c for c in crossings if c.offset_um is None]
    return {
        "takes": len(crossings),
        "no_crossing": len(above),
        "no_crossing_heights": {
            outcome: {
                "start": _statistics(c.start_height_um for c in above if c.outcome == outcome),
                "closest": _statistics(c.closest_height_um for c in above if c.outcome == outcome),
            }
            for outcome in sorted({c.outcome for c in above})
        },
        "start_height_by_outcome": {
            outcome: _statistics(c.start_height_um for c in crossings if c.outcome == outcome)
            for outcome in sorted({c.outcome for c in crossings})
        },
        "overall": _statistics(c.offset_um for c in reached),
        "by_outcome": {
            outcome: _statistics(c.offset_um for c in reached if c.outcome == outcome)
            for outcome in sorted({c.outcome for c in reached})
        },
        "by_setup": {
            setup: _statistics(c.offset_um for c in reached if c.setup == setup)
            for setup in sorted({c.setup for c in reached})
        },
    }


def format_table(name: str, summary: dict[str, Any]) -> str:
    """A few lines: the overall miss and the miss by outcome."""

    def line(label: str, stats: dict[str, Any]) -> str:
        if not stats["takes"]:
            return f"  {label:<16} -"
        q1, q3 = stats["quartiles_um"]
        return f"  {label:<16} {stats['median_um']:5.1f} um ({q1:.1f}-{q3:.1f})  n={stats['takes']}"

    takes, missing = summary["takes"], summary["no_crossing"]
    lines = [f"{name}: {takes} takes, {missing} never at the loop's plane"]
    lines.append(line("all", summary["overall"]))
    lines += [line(outcome, stats) for outcome, stats in summary["by_outcome"].items()]
    for outcome, heights in summary["no_crossing_heights"].items():
        start, closest = heights["start"], heights["closest"]
        lines.append(
            f"  never down, {outcome}: n={start['takes']}, started {start['median_um']:.0f} um "
            f"above the loop, came within {closest['median_um']:.0f} um (medians)"
        )
    return "\n".join(lines)
