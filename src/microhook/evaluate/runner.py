"""Evaluation protocols, run in parallel worker processes, and the per-method table.

Protocols (fixed seeds, the same for every method, so comparisons are paired):

* ``paper``: Standard 10, each other setup 5 (30 rollouts), as Table I;
* ``extended``: 50 per setup (250 rollouts), reported with Wilson 95 % intervals.

Evaluation seeds start at ``EVAL_SEED_BASE`` and never meet the demonstrations' seeds
(collection counts up from 0). Hard Position's blocks follow the seed, so consecutive
seeds test the blocks in sequence, as the paper does.

A policy's rollouts run batched: each worker process steps ``batch_size`` envs in
lockstep and sends their frames through the backbone and heads as one batch
(``rollout.rollout_batch``); ``batch_size=1`` runs one rollout at a time (the unbatched
path, ``rollout.rollout``). The scripted expert has nothing to batch and always runs one
at a time.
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
from microhook.evaluate.rollout import RolloutConfig, RolloutResult, rollout, rollout_batch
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


BATCH_SIZES: dict[str, int] = {"cpu": 8, "cuda": 32}
"""Default rollouts per batch by the policy's device type. A GPU is only kept busy by
many frames at once. On a CPU the cpu preset's ViT at 257 tokens already fills a core at
batch 1, so 8 gains little there (measured in docs/evaluation.md) but costs nothing in
outcomes and keeps memory small (8 envs and their frames per worker)."""


def default_batch_size(device: str) -> int:
    """Rollouts per batch for a policy on ``device`` (a torch device string)."""
    kind = device.split(":")[0]
    if kind not in BATCH_SIZES:
        raise ValueError(
            f"device {device!r}: no default batch size; expected one of "
            f"{sorted(BATCH_SIZES)} or an explicit batch_size"
        )
    return BATCH_SIZES[kind]


class PolicyController:
    """A trained Policy as a rollout controller (it sees the image only), for one
    rollout at a time (``reset``/``act``) or a batch of them (``start``/``act_batch``)."""

    def __init__(self, run: str, checkpoint: str) -> None:
        from microhook.policy.inference import Policy

        self.policy = Policy.load(Path(run), checkpoint)
        self.stages: dict[int, int] = {}
        """HLF's stage per batched rollout."""

    @property
    def device(self) -> str:
        return str(self.policy.backbone.mean_px.device)

    def reset(self) -> None:
        self.policy.reset()

    def act(self, image: np.ndarray, info: dict[str, Any]) -> Any:
        return self.policy.act(image)

    def start(self, rollout: int) -> None:
        self.stages[rollout] = 0

    def act_batch(
        self, rollouts: list[int], images: np.ndarray, infos: list[dict[str, Any]]
    ) -> list[Any]:
        outputs = self.policy.act_batch(images, [self.stages[i] for i in rollouts])
        for i, output in zip(rollouts, outputs, strict=True):
            if output.stage is not None:
                self.stages[i] = output.stage
        return outputs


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


def _init_worker(
    spec: ControllerSpec, config: RolloutConfig, video_dir: str | None, batch_size: int | None
) -> None:
    import torch

    torch.set_num_threads(1)
    controller = (
        PolicyController(spec.run, spec.checkpoint)
        if spec.kind == "policy"
        else ExpertController(spec.expert)
    )
    _WORKER["controller"] = controller
    if isinstance(controller, ExpertController):
        config = replace(config, executed_steps=EXPERT_EXECUTED_STEPS)
        batch_size = 1
    elif batch_size is None:
        batch_size = default_batch_size(controller.device)
    _WORKER["config"] = config
    _WORKER["video_dir"] = video_dir
    _WORKER["batch_size"] = batch_size


def _row(result: RolloutResult, video_dir: str | None) -> dict[str, Any]:
    """A rollout as saved in ``rollouts.json``, its video written when asked."""
    row = {
        **result.summary(),
        "positions_C": result.positions_C.tolist(),
        "progress": result.progress,
        "w_local": result.w_local,
    }
    if video_dir:
        from microhook.evaluate.video import write_video

        setup, seed = result.setup, result.seed
        name = f"{setup}_{seed}.mp4"
        period = result.time_s / max(result.cycles, 1)
        labels = [f"{setup} {seed} t={i * period:.2f}s" for i in range(len(result.frames))]
        labels[-1] += f" {result.outcome}"
        write_video(Path(video_dir) / name, result.frames, 1.0 / period, labels)
        row["video"] = name
    return row


def _run_jobs(jobs: list[tuple[str, int]]) -> list[dict[str, Any]]:
    """One worker's share of the rollouts, batched unless its batch size is 1."""
    config: RolloutConfig = _WORKER["config"]
    video_dir = _WORKER["video_dir"]
    controller = _WORKER["controller"]
    if _WORKER["batch_size"] == 1:
        return [
            _row(rollout(controller, setup, seed, config, record_frames=bool(video_dir)), video_dir)
            for setup, seed in jobs
        ]
    return rollout_batch(
        controller,
        jobs,
        _WORKER["batch_size"],
        config,
        record_frames=bool(video_dir),
        on_finish=lambda _, result: _row(result, video_dir),
    )


def evaluate(
    spec: ControllerSpec,
    protocol: str = "paper",
    config: RolloutConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
    jobs: list[tuple[str, int]] | None = None,
    video_dir: Path | None = None,
    batch_size: int | None = None,
) -> list[dict[str, Any]]:
    """Run every rollout of ``protocol`` (or ``jobs``), in parallel over the cores;
    with ``video_dir``, each rollout's microscope view is also written there as MP4.

    Each worker takes every ``workers``-th job and runs a policy's share in batches of
    ``batch_size`` rollouts (default: ``default_batch_size`` of the policy's device; 1:
    one at a time). Results come back in job order and do not depend on the split.
    """
    config = config or RolloutConfig()
    if batch_size is not None and batch_size < 1:
        raise ValueError(
            f"batch_size: expected at least 1 (or None for the default), got {batch_size}"
        )
    if video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    jobs = jobs if jobs is not None else protocol_jobs(protocol)
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    # One share per worker when batched (its batch refills itself); one job per task
    # otherwise, so that the progress bar moves with each rollout.
    shares = (
        [list(range(w, len(jobs), workers)) for w in range(workers)]
        if batch_size != 1 and spec.kind == "policy"
        else [[i] for i in range(len(jobs))]
    )
    context = mp.get_context("spawn")
    video = None if video_dir is None else str(video_dir)
    initargs = (spec, config, video, batch_size)
    results: list[dict[str, Any]] = [{} for _ in jobs]
    with (
        context.Pool(workers, initializer=_init_worker, initargs=initargs) as pool,
        tqdm(
            total=len(jobs),
            desc=f"rollouts {spec.run or spec.kind}",
            unit="rollout",
            disable=not progress,
        ) as bar,
    ):
        tasks = [[jobs[i] for i in share] for share in shares]
        for share, rows in zip(shares, pool.imap(_run_jobs, tasks), strict=True):
            for i, row in zip(share, rows, strict=True):
                results[i] = row
            bar.update(len(rows))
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
