"""A person at the microscope, as a benchmark and the calibration of the contact model.

The paper's operator recorded 65 demonstrations in about 30 minutes, so a person with a
person's perception must hook nearly every take. This module plays the scripted expert
with a person's contact cue (the loop seen to move ``cue_px`` pixels in the image) and
reaction delay, on many takes, and tabulates the success rate against cue and delay
(``microhook bench contact``). It measures the simulator, not a learned method: the
takes read only the ground truth, so they run without rendering a frame.

``calibrate_contact`` (``microhook bench contact-calibration``) sweeps the calibrated
contact's one parameter, ``fme.contact_tolerance``, and picks the strictest member of the
family that meets the paper's evidence about its operator (``TARGETS``;
docs/simulator.md, "Calibration").
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from microhook.demo.collect import command_to_camera
from microhook.demo.expert import ExpertConfig, ScriptedExpert
from microhook.sim.config import SetupConfig, contact_fields, load_setup
from microhook.sim.contact import FME_PUSHED, SUCCESS
from microhook.sim.env import HookingEnv
from microhook.sim.protocols import EVAL_SEED_BASE, PROTOCOLS


def play_take(env: HookingEnv, seed: int, config: ExpertConfig) -> str:
    """The outcome of one expert take on the scene of ``seed``."""
    _, info = env.reset(seed=seed)
    expert = ScriptedExpert(config, env.R_CR, env.setup.optics, env.scene.entropy)
    while True:
        command = expert.act(info)
        _, _, terminated, truncated, info = env.step(command_to_camera(env, command))
        if terminated or truncated:
            return str(info["outcome"])


@dataclass(frozen=True)
class OperatorCell:
    """One cell of the grid: a cue, a delay and the takes to play."""

    cue_px: float
    delay_cycles: int
    takes: int
    setup: str = "standard"
    needle: str = "demo"
    first_seed: int = 0
    fme: dict[str, Any] = field(default_factory=dict)
    """FMEConfig fields to override (e.g. ``{"contact_model": "thresholds"}``)."""
    expert: dict[str, Any] = field(default_factory=dict)
    """Further ExpertConfig fields to override."""

    def __post_init__(self) -> None:
        if self.cue_px < 0 or self.delay_cycles < 0 or self.takes < 1:
            raise ValueError(
                f"operator cell: expected cue_px >= 0, delay_cycles >= 0 and takes >= 1, "
                f"got {self.cue_px}, {self.delay_cycles}, {self.takes}"
            )


def _setup(cell: OperatorCell) -> SetupConfig:
    setup = load_setup(cell.setup)
    if cell.fme:
        setup = setup.replace(fme=dataclasses.replace(setup.fme, **cell.fme))
    return setup


def play_cell(cell: OperatorCell) -> dict[str, Any]:
    """Play the cell's takes; returns its outcomes and success count."""
    env = HookingEnv(_setup(cell), needle=cell.needle, images=False)
    expert = dataclasses.replace(
        ExpertConfig(),
        contact_cue="image",
        contact_cue_px=cell.cue_px,
        reaction_delay_cycles=cell.delay_cycles,
        **cell.expert,
    )
    outcomes: Counter[str] = Counter()
    for seed in range(cell.first_seed, cell.first_seed + cell.takes):
        outcomes[play_take(env, seed, expert)] += 1
    return {
        "cue_px": cell.cue_px,
        "delay_cycles": cell.delay_cycles,
        "setup": cell.setup,
        "needle": cell.needle,
        "first_seed": cell.first_seed,
        "fme": dict(cell.fme),
        "expert": dict(cell.expert),
        "takes": cell.takes,
        "successes": outcomes.get("success", 0),
        "outcomes": dict(sorted(outcomes.items())),
    }


def play_cells(
    cells: list[OperatorCell], workers: int, desc: str, progress: bool = True
) -> list[dict[str, Any]]:
    """``play_cell`` of every cell, in ``workers`` processes, in order."""
    bar = tqdm(total=sum(c.takes for c in cells), desc=desc, unit="take", disable=not progress)
    results = []
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        for result in pool.map(play_cell, cells):
            results.append(result)
            bar.update(result["takes"])
    bar.close()
    return results


def contact_grid(
    cues_px: tuple[float, ...] = (1.0, 2.0, 3.0),
    delays: tuple[int, ...] = (0, 1, 2, 3, 4),
    takes: int = 24,
    headline: tuple[float, int] = (2.0, 2),
    headline_takes: int = 100,
    setup: str = "standard",
    needle: str = "demo",
    fme: dict[str, Any] | None = None,
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """Success of the person-like operator against cue and delay (seeds 0..takes-1 in
    each cell; the headline cell plays ``headline_takes``)."""
    cells = [
        OperatorCell(
            cue,
            delay,
            headline_takes if (cue, delay) == headline else takes,
            setup,
            needle,
            fme=dict(fme or {}),
        )
        for cue in cues_px
        for delay in delays
    ]
    results = play_cells(cells, workers, "bench contact", progress)
    return {
        "setup": setup,
        "needle": needle,
        "fme": dict(fme or {}),
        "headline": {"cue_px": headline[0], "delay_cycles": headline[1]},
        "cells": results,
    }


def grid_table(grid: dict[str, Any]) -> str:
    """Markdown table: rows are cues, columns delays, cells successes/takes."""
    cells = grid["cells"]
    delays = sorted({c["delay_cycles"] for c in cells})
    cues = sorted({c["cue_px"] for c in cells})
    lines = [
        "| cue (px) | " + " | ".join(f"{d} cycles" for d in delays) + " |",
        "| --- | " + " | ".join("---" for _ in delays) + " |",
    ]
    for cue in cues:
        row = {c["delay_cycles"]: c for c in cells if c["cue_px"] == cue}
        lines.append(
            f"| {cue:g} | "
            + " | ".join(f"{row[d]['successes']}/{row[d]['takes']}" for d in delays)
            + " |"
        )
    return "\n".join(lines)


def bench_contact(
    repeats: int = 0,
    takes: str = "24",
    headline_takes: str = "100",
    cues: str = "1,2,3",
    delays: str = "0,1,2,3,4",
    contact: str = "calibrated",
    setup: str = "standard",
    needle: str = "demo",
    workers: str = "2",
    fme: str = "{}",
) -> dict[str, Any]:
    """``microhook bench contact``: the grid for a named contact (``CONTACTS``; ``fme`` is
    a JSON object of further FMEConfig fields). ``repeats`` is the bench command's generic
    option and is not used here."""
    import json
    import time

    overrides = {**contact_fields(contact, "--option contact"), **json.loads(fme)}
    start = time.perf_counter()
    grid = contact_grid(
        cues_px=tuple(float(c) for c in cues.split(",")),
        delays=tuple(int(d) for d in delays.split(",")),
        takes=int(takes),
        headline_takes=int(headline_takes),
        setup=setup,
        needle=needle,
        fme=overrides,
        workers=int(workers),
    )
    grid["contact"] = contact
    grid["wall_time_s"] = round(time.perf_counter() - start, 1)
    grid["table"] = grid_table(grid)
    return grid


PERSON = (2.0, 2)
"""A person's contact cue (px) and reaction (cycles)."""


@dataclass(frozen=True)
class Targets:
    """What the paper's evidence asks of a contact (docs/simulator.md, "Calibration")."""

    person_rate: float = 0.95
    """The person-like operator hooks at least this often (the paper's operator recorded
    65 demonstrations in about 30 minutes)."""
    window_max_cycles: int = 8
    """An operator switching this many cycles after the person, or fewer, already hooks
    under half the time: a late threading still fails."""
    outside_um: tuple[float, ...] = (5.0, 10.0)
    """Straight down with the axis this far outside the hole presses the electrode."""
    extended_rate: float = 0.97
    """The same operator hooks at least this often on the extended protocol's 250 scenes
    (the evaluation needle, every setup): the reference the policies are measured
    against is a person who rarely fails anywhere."""


TARGETS = Targets()


def straight_down(
    setup: SetupConfig, needle: str, offset_um: float, angle_deg: float, seed: int = 1
) -> str:
    """Outcome of a needle coming straight down R's Z with its axis ``offset_um`` outside
    the hole's edge (0: through the centre), in the FME-plane direction ``angle_deg`` from
    the thread's axis."""
    env = HookingEnv(setup, needle=needle, action_frame="R", noise=False, images=False)
    env.reset(seed=seed)
    scene = env.scene
    direction = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    distance = float(scene.fme.hole_radius(direction)) + offset_um if offset_um else 0.0
    offset_R = scene.frame_axes.T @ (distance * direction)
    tip = scene.loop_center_R + np.array([offset_R[0], offset_R[1], -100.0])
    env.reset(seed=seed, options={"tip_R": tip})
    for _ in range(400):
        _, _, terminated, truncated, info = env.step(np.array([0.0, 0.0, 4.0]))
        if terminated or truncated:
            return str(info["outcome"])
    raise RuntimeError("a straight-down path did not end in 400 cycles")


def alignment_checks(setup: str, needle: str, tolerance: float) -> dict[str, Any]:
    """Straight down through the centre, and with the axis ``Targets.outside_um`` outside
    the hole in four directions: outcomes and whether they are as the target asks."""
    config = _setup(OperatorCell(*PERSON, 1, setup, needle, fme={"contact_tolerance": tolerance}))
    centre = straight_down(config, needle, 0.0, 0.0)
    outside = {
        f"{offset:g} um at {angle} deg": straight_down(config, needle, offset, angle)
        for offset in TARGETS.outside_um
        for angle in (0, 90, 180, 270)
    }
    return {
        "centre": centre,
        "outside": outside,
        "met": centre == SUCCESS and all(o == FME_PUSHED for o in outside.values()),
    }


def switch_window(lag_cells: list[dict[str, Any]], person: dict[str, Any]) -> int | None:
    """The first switch lag (cycles after the person's) at which the operator hooks under
    half its takes; None if none of the lags measured does."""
    for cell in sorted([person, *lag_cells], key=lambda c: c["expert"].get("switch_lag_cycles", 0)):
        if cell["successes"] < 0.5 * cell["takes"]:
            return int(cell["expert"].get("switch_lag_cycles", 0))
    return None


def pick_tolerance(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The default the calibration's rule picks from the sweep's rows (one per tolerance,
    each with its needles' results): the strictest tolerance that meets every target on
    every needle; failing that, the strictest that meets the person target; failing that,
    the strictest beyond which a looser contact no longer raises the person's success."""
    rows = sorted(rows, key=lambda r: r["tolerance"])
    for rule, holds in (
        ("every target", lambda r: r["met"]),
        ("the person target", lambda r: all(n["person_met"] for n in r["needles"].values())),
    ):
        chosen = next((r for r in rows if holds(r)), None)
        if chosen is not None:
            return {"tolerance": chosen["tolerance"], "rule": rule}
    best = [sum(n["person"]["successes"] for n in r["needles"].values()) for r in rows]
    plateau = next(r for r, b in zip(rows, best, strict=True) if b >= max(best))
    return {"tolerance": plateau["tolerance"], "rule": "the person's plateau"}


TOLERANCES = (1.0, 1.25, 1.5, 1.6, 1.7, 1.75, 1.8, 1.9, 2.0, 2.5, 3.0, 4.0)
"""The swept members: coarse from the strict contact to four times it, finer where the
targets are first met."""


def calibrate_contact(
    tolerances: tuple[float, ...] = TOLERANCES,
    needles: tuple[str, ...] = ("demo", "eval"),
    person_takes: int = 100,
    window_takes: int = 24,
    lags: tuple[int, ...] = (2, 4, 6, 8),
    setup: str = "standard",
    workers: int = 2,
    progress: bool = True,
) -> dict[str, Any]:
    """Sweep ``fme.contact_tolerance``: per tolerance and needle, the person-like
    operator's takes (``PERSON``, seeds 0..person_takes-1), the same operator switching
    ``lags`` cycles late (``window_takes`` each) and the straight-down alignment checks;
    then the default by ``pick_tolerance``'s rule."""
    cells = []
    for tolerance in tolerances:
        fme = {"contact_tolerance": tolerance}
        cells += [
            OperatorCell(*PERSON, n, name, "eval", first_seed=EVAL_SEED_BASE, fme=fme)
            for name, n in PROTOCOLS["extended"].items()
        ]
        for needle in needles:
            cells += _needle_cells(tolerance, needle, person_takes, window_takes, lags, setup)
    results = iter(play_cells(cells, workers, "contact calibration", progress))
    rows = []
    for tolerance in tolerances:
        extended = [next(results) for _ in PROTOCOLS["extended"]]
        hooked = sum(c["successes"] for c in extended)
        takes = sum(c["takes"] for c in extended)
        row: dict[str, Any] = {
            "tolerance": tolerance,
            "extended": {
                "successes": hooked,
                "takes": takes,
                "per_setup": {c["setup"]: c["successes"] for c in extended},
                "outcomes": dict(sum((Counter(c["outcomes"]) for c in extended), Counter())),
            },
            "extended_met": hooked >= TARGETS.extended_rate * takes,
            "needles": {},
        }
        for needle in needles:
            person = next(results)
            lag_cells = [next(results) for _ in lags]
            window = switch_window(lag_cells, person)
            alignment = alignment_checks(setup, needle, tolerance)
            person_met = person["successes"] >= TARGETS.person_rate * person["takes"]
            row["needles"][needle] = {
                "person": person,
                "person_met": person_met,
                "late_switch": lag_cells,
                "switch_window_cycles": window,
                "window_met": window is not None and window <= TARGETS.window_max_cycles,
                "alignment": alignment,
            }
        row["met"] = row["extended_met"] and all(
            n["person_met"] and n["window_met"] and n["alignment"]["met"]
            for n in row["needles"].values()
        )
        rows.append(row)
    return {
        "setup": setup,
        "family": "thresholds, slip/stick/lateral/drag limits times contact_tolerance",
        "targets": dataclasses.asdict(TARGETS),
        "person": {"cue_px": PERSON[0], "delay_cycles": PERSON[1]},
        "rows": rows,
        "default": pick_tolerance(rows),
    }


def _needle_cells(
    tolerance: float,
    needle: str,
    person_takes: int,
    window_takes: int,
    lags: tuple[int, ...],
    setup: str,
) -> list[OperatorCell]:
    """The person's takes on ``setup`` with ``needle``, then the late switchers'."""
    fme = {"contact_tolerance": tolerance}
    cells = [OperatorCell(*PERSON, person_takes, setup, needle, fme=fme)]
    return cells + [
        OperatorCell(
            *PERSON, window_takes, setup, needle, fme=fme, expert={"switch_lag_cycles": lag}
        )
        for lag in lags
    ]


def calibration_table(calibration: dict[str, Any]) -> str:
    """Markdown: one line per tolerance and needle with each target's measurement."""
    first = next(iter(calibration["rows"][0]["needles"].values()))
    lags = ", +".join(str(c["expert"]["switch_lag_cycles"]) for c in first["late_switch"])
    lines = [
        f"| tolerance | needle | person (2 px, 2 cycles) | failures | late switch: +{lags} "
        "cycles | window (cycles) | alignment | extended, eval needle | all met |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in calibration["rows"]:
        extended = f"{row['extended']['successes']}/{row['extended']['takes']}"
        for needle, n in row["needles"].items():
            person = n["person"]
            failures = ", ".join(f"{k} {v}" for k, v in person["outcomes"].items() if k != SUCCESS)
            late = ", ".join(f"{c['successes']}/{c['takes']}" for c in n["late_switch"])
            window = n["switch_window_cycles"]
            lines.append(
                f"| {row['tolerance']:g} | {needle} | {person['successes']}/{person['takes']} "
                f"| {failures or '-'} | {late} | {'> max' if window is None else window} "
                f"| {'yes' if n['alignment']['met'] else 'no'} | {extended} "
                f"| {'yes' if row['met'] else 'no'} |"
            )
    return "\n".join(lines)


def bench_contact_calibration(
    repeats: int = 0,
    tolerances: str = ",".join(f"{t:g}" for t in TOLERANCES),
    needles: str = "demo,eval",
    person_takes: str = "100",
    window_takes: str = "24",
    lags: str = "2,4,6,8",
    setup: str = "standard",
    workers: str = "2",
) -> dict[str, Any]:
    """``microhook bench contact-calibration``: the sweep of ``calibrate_contact`` with its
    table. ``repeats`` is the bench command's generic option and is not used here."""
    import time

    start = time.perf_counter()
    calibration = calibrate_contact(
        tolerances=tuple(float(t) for t in tolerances.split(",")),
        needles=tuple(needles.split(",")),
        person_takes=int(person_takes),
        window_takes=int(window_takes),
        lags=tuple(int(k) for k in lags.split(",")),
        setup=setup,
        workers=int(workers),
    )
    calibration["wall_time_s"] = round(time.perf_counter() - start, 1)
    calibration["table"] = calibration_table(calibration)
    return calibration
