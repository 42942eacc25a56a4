"""Evaluation protocols, run in parallel worker processes, and the per-method table.

Protocols (fixed seeds, the same for every method, so comparisons are paired):

* ``paper``: Standard 10, each other setup 5 (30 rollouts), as Table I;
* ``extended``: 50 per setup (250 rollouts), reported with Wilson 95 % intervals.

Evaluation seeds start at ``EVAL_SEED_BASE`` and never meet the demonstrations' seeds
(collection counts up from 0). Hard Position's blocks follow the seed, so consecutive
seeds test the blocks in sequence, as the paper does.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from microhook.evaluate.metrics import wilson_interval
from microhook.evaluate.rollout import RolloutConfig, rollout
from microhook.sim.config import BUILTIN_SETUPS

if TYPE_CHECKING:
    from microhook.demo.expert import ExpertConfig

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


EXPERT_EXECUTED_STEPS = 1
"""The scripted expert reacts every cycle, whatever the policies' call period."""


@dataclass(frozen=True)
class ControllerSpec:
    """What to evaluate: a trained run directory, or the scripted expert (reference)."""

    kind: str
    """"policy" or "expert"."""
    run: str | None = None
    """Run directory of a policy."""
    checkpoint: str = "best"
    """Checkpoint of the run."""
    expert: ExpertConfig | None = None
    """The expert's operator model (default: ``ExpertConfig()``)."""


class PolicyController:
    """A trained Policy as a rollout controller (it sees the image only)."""

    def __init__(self, run: str, checkpoint: str) -> None:
        from microhook.policy.inference import Policy

        self.policy = Policy.load(Path(run), checkpoint)

    def reset(self) -> None:
        self.policy.reset()

    def act(self, image: np.ndarray, info: dict[str, Any]) -> Any:
        return self.policy.act(image)


@dataclass
class _ExpertOutput:
    chunk: np.ndarray


class ExpertController:
    """The scripted demonstration expert, one command per cycle, as a reference."""

    def __init__(self, config: ExpertConfig | None = None) -> None:
        from microhook.demo.expert import ExpertConfig
        from microhook.sim.config import load_setup

        self.config = config or ExpertConfig()
        self.optics = load_setup("standard").optics
        self.expert: Any = None
        self.episode = 0

    def reset(self) -> None:
        from microhook.demo.expert import ScriptedExpert
        from microhook.sim.geometry import rotation_camera_from_robot

        R_CR = rotation_camera_from_robot(np.deg2rad(self.optics.tilt_deg))
        self.R_CR = R_CR
        self.expert = ScriptedExpert(self.config, R_CR, self.optics, seed=self.episode)
        self.episode += 1

    def act(self, image: np.ndarray, info: dict[str, Any]) -> Any:
        command = self.expert.act(info)
        delta = command.delta if command.frame == "C" else self.R_CR @ command.delta
        return _ExpertOutput(np.asarray(delta)[None])


_WORKER: dict[str, Any] = {}


def _init_worker(spec: ControllerSpec, config: RolloutConfig, video_dir: str | None) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["controller"] = (
        PolicyController(spec.run, spec.checkpoint)
        if spec.kind == "policy"
        else ExpertController(spec.expert)
    )
    _WORKER["config"] = config
    _WORKER["video_dir"] = video_dir


def _run_job(job: tuple[str, int]) -> dict[str, Any]:
    setup, seed = job
    config: RolloutConfig = _WORKER["config"]
    if _WORKER["controller"].__class__ is ExpertController:
        config = replace(config, executed_steps=EXPERT_EXECUTED_STEPS)
    video_dir = _WORKER["video_dir"]
    result = rollout(_WORKER["controller"], setup, seed, config, record_frames=bool(video_dir))
    row = {
        **result.summary(),
        "positions_C": result.positions_C.tolist(),
        "progress": result.progress,
        "w_local": result.w_local,
    }
    if video_dir:
        from microhook.evaluate.video import write_video

        name = f"{setup}_{seed}.mp4"
        period = result.time_s / max(result.cycles, 1)
        labels = [f"{setup} {seed} t={i * period:.2f}s" for i in range(len(result.frames))]
        labels[-1] += f" {result.outcome}"
        write_video(Path(video_dir) / name, result.frames, 1.0 / period, labels)
        row["video"] = name
    return row


def evaluate(
    spec: ControllerSpec,
    protocol: str = "paper",
    config: RolloutConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
    jobs: list[tuple[str, int]] | None = None,
    video_dir: Path | None = None,
) -> list[dict[str, Any]]:
    """Run every rollout of ``protocol`` (or ``jobs``), in parallel over the cores;
    with ``video_dir``, each rollout's microscope view is also written there as MP4."""
    config = config or RolloutConfig()
    if video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    jobs = jobs if jobs is not None else protocol_jobs(protocol)
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    context = mp.get_context("spawn")
    video = None if video_dir is None else str(video_dir)
    with context.Pool(workers, initializer=_init_worker, initargs=(spec, config, video)) as pool:
        results = list(
            tqdm(
                pool.imap(_run_job, jobs),
                total=len(jobs),
                desc=f"rollouts {spec.run or spec.kind}",
                unit="rollout",
                disable=not progress,
            )
        )
    return results


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per setup and overall: successes, rollouts, rate with Wilson 95 % interval, mean
    execution time over successes, failure causes."""
    table: dict[str, Any] = {}
    setups = list(dict.fromkeys(r["setup"] for r in results))
    for name in [*setups, "overall"]:
        rows = results if name == "overall" else [r for r in results if r["setup"] == name]
        wins = [r for r in rows if r["success"]]
        low, high = wilson_interval(len(wins), len(rows))
        causes: dict[str, int] = {}
        for r in rows:
            if not r["success"]:
                causes[r["outcome"]] = causes.get(r["outcome"], 0) + 1
        table[name] = {
            "successes": len(wins),
            "rollouts": len(rows),
            "rate": len(wins) / len(rows),
            "wilson95": [low, high],
            "mean_time_s": float(np.mean([r["time_s"] for r in wins])) if wins else None,
            "failures": causes,
        }
    return table
