"""The evaluation protocols: which scenes a method is evaluated on.

* ``paper``: Standard 10, each other setup 5 (30 rollouts), as Table I;
* ``extended``: 50 per setup (250 rollouts), reported with Wilson 95 % intervals.

The seeds are fixed and the same for every method, so comparisons are paired. They start
at ``EVAL_SEED_BASE`` and never meet the demonstrations' seeds (collection counts up
from 0). Each setup draws its own scene from a seed (``scene.scene_entropy``), so the
rollouts of different setups are independent trials. Hard Position's blocks follow the
seed, so consecutive seeds test the blocks in sequence, as the paper does.
"""

from __future__ import annotations

from typing import Any

from microhook.sim.config import BUILTIN_SETUPS

EVAL_SEED_BASE = 100_000
PROTOCOLS: dict[str, dict[str, int]] = {
    "paper": {
        "standard": 10,
        "hard_position": 5,
        "new_background": 5,
        "new_angle": 5,
        "new_fme": 5,
    },
    "extended": dict.fromkeys(BUILTIN_SETUPS, 50),
}


def protocol_jobs(protocol: str, per_setup: int | None = None) -> list[tuple[str, int]]:
    """(setup, seed) of every rollout of a protocol (at most ``per_setup`` per setup)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {sorted(PROTOCOLS)}")
    return [
        (setup, EVAL_SEED_BASE + i)
        for setup, count in PROTOCOLS[protocol].items()
        for i in range(count if per_setup is None else min(count, per_setup))
    ]


def protocol_rows(
    rows: list[dict[str, Any]], protocol: str, per_setup: int | None = None
) -> list[dict[str, Any]]:
    """The rollouts of ``protocol`` (at most ``per_setup`` per setup) among an evaluation's
    ``rows`` (each with its ``setup`` and ``seed``), in the protocol's job order.

    A protocol's seeds are the first ones of each setup, so the extended protocol's
    rollouts hold the paper protocol's: a rollout's outcome depends only on its scene and
    the controller, so they are the paper protocol's results, not a sample of them."""
    by_job = {(row["setup"], row["seed"]): row for row in rows}
    jobs = protocol_jobs(protocol, per_setup)
    missing = [job for job in jobs if job not in by_job]
    if missing:
        setup, seed = missing[0]
        raise ValueError(
            f"the rollouts hold {len(jobs) - len(missing)} of the {len(jobs)} of protocol "
            f"{protocol!r}: missing setup {setup!r} seed {seed} and {len(missing) - 1} more"
        )
    return [by_job[job] for job in jobs]
