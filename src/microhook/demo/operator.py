"""A person at the microscope, as a benchmark of the contact model.

The paper's operator recorded 65 demonstrations in about 30 minutes, so a person with a
person's perception must hook nearly every take. This module plays the scripted expert
with a person's contact cue (the loop seen to move ``cue_px`` pixels in the image) and
reaction delay, on many takes, and tabulates the success rate against cue and delay
(``microhook bench contact``). It measures the simulator, not a learned method.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from microhook.demo.collect import run_expert
from microhook.demo.expert import ExpertConfig
from microhook.sim.config import SetupConfig, load_setup
from microhook.sim.env import HookingEnv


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
    env = HookingEnv(_setup(cell), needle=cell.needle)
    expert = dataclasses.replace(
        ExpertConfig(),
        contact_cue="image",
        contact_cue_px=cell.cue_px,
        reaction_delay_cycles=cell.delay_cycles,
        **cell.expert,
    )
    outcomes: Counter[str] = Counter()
    for seed in range(cell.first_seed, cell.first_seed + cell.takes):
        outcomes[run_expert(env, seed, expert).outcome] += 1
    return {
        "cue_px": cell.cue_px,
        "delay_cycles": cell.delay_cycles,
        "takes": cell.takes,
        "successes": outcomes.get("success", 0),
        "outcomes": dict(sorted(outcomes.items())),
    }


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
    total = sum(c.takes for c in cells)
    bar = tqdm(total=total, desc="bench contact", unit="take", disable=not progress)
    results = []
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        for result in pool.map(play_cell, cells):
            results.append(result)
            bar.update(result["takes"])
    bar.close()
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
    contact: str = "thresholds",
    setup: str = "standard",
    needle: str = "demo",
    workers: str = "2",
    fme: str = "{}",
) -> dict[str, Any]:
    """``microhook bench contact``: the grid for the setup's contact (``contact`` names
    the ``contact_model``; ``fme`` is a JSON object of further FMEConfig fields).
    ``repeats`` is the bench command's generic option and is not used here."""
    import json
    import time

    overrides = {"contact_model": contact, **json.loads(fme)}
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
    grid["wall_time_s"] = round(time.perf_counter() - start, 1)
    grid["table"] = grid_table(grid)
    return grid
