"""Evaluation protocols, run in parallel worker processes, and the per-method table.

The protocols (``microhook.sim.protocols``: fixed seeds, the same for every method, so
comparisons are paired) run here.

A policy's rollouts run batched: each worker process steps ``batch_size`` envs in
lockstep and sends their frames through the backbone and heads as one batch
(``rollout.rollout_batch``); ``batch_size=1`` runs one rollout at a time (the unbatched
path, ``rollout.rollout``). The scripted expert has nothing to batch and always runs one
at a time. With a Ray address the same rollouts run as tasks on that cluster
(``cluster.evaluate_sweep``) instead of local processes.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from microhook.control import Controller
from microhook.evaluate.metrics import wilson_interval
from microhook.evaluate.rollout import RolloutConfig, RolloutResult, rollout, rollout_batch
from microhook.evaluate.video import jpeg_base64, write_video
from microhook.sim.protocols import protocol_jobs
from microhook.workers import context as workers_context
from microhook.workers import pool as worker_pool

if TYPE_CHECKING:
    from microhook.demo.expert import ExpertConfig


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
    executed_steps: int | None = None
    """A policy's chunk steps per call (None: its config's; the expert's is always 1)."""
    device: str = "cpu"
    """Where a policy runs (``auto``, ``cpu``, ``cuda``, ``mps``: microhook.devices)."""
    precision: str = "fp32"
    """A policy's precision (``auto``, ``fp32``, ``bf16``)."""

    def build(self, run: str | None = None) -> Controller:
        """The controller this names: the run's ``Policy`` (loaded from ``run`` when given,
        e.g. a worker's local copy) or the ``ExpertController``."""
        if self.kind == "expert":
            from microhook.demo.expert import ExpertController

            return ExpertController(self.expert)
        from microhook.policy.inference import Policy

        return Policy.load(
            Path(str(run or self.run)),
            self.checkpoint,
            self.executed_steps,
            device=self.device,
            precision=self.precision,
        )


BATCH_SIZES: dict[str, int] = {"cpu": 8, "cuda": 32}
"""Default rollouts per batch by the policy's device type. A GPU is only kept busy by
many frames at once (32 is not measured: no GPU was lent to this work). On a CPU the
cpu preset's ViT at 257 tokens already fills a core at batch 1, so 8 gains little there
(measured in docs/evaluation.md) but costs nothing in outcomes and keeps memory small
(8 envs and their frames per worker)."""


def default_batch_size(device: str) -> int:
    """Rollouts per batch for a policy on ``device`` (a torch device string)."""
    kind = device.split(":")[0]
    if kind not in BATCH_SIZES:
        raise ValueError(
            f"device {device!r}: no default batch size; expected one of "
            f"{sorted(BATCH_SIZES)} or an explicit batch_size"
        )
    return BATCH_SIZES[kind]


def make_controller(spec: ControllerSpec, batch_size: int | None) -> tuple[Controller, int]:
    """The controller of ``spec`` with the batch size it runs under: the expert runs one
    rollout at a time; a policy's default batch follows its device."""
    controller = spec.build()
    if spec.kind == "expert":
        return controller, 1  # nothing to batch: the expert answers each alone
    return controller, batch_size or default_batch_size(str(controller.device))


THUMBNAIL_PX = 96
"""Side of the last frame's thumbnail kept in each row."""


def rollout_row(result: RolloutResult, video_dir: str | None) -> dict[str, Any]:
    """A rollout as saved in ``rollouts.json``, its video written to ``video_dir`` when
    given (the row names the file). Stills travel in the row as base64 JPEG, so that a
    worker process or a Ray task returns them with the rest."""
    row = {
        **result.summary(),
        "positions_C": result.positions_C.tolist(),
        "progress": result.progress,
        "w_local": result.w_local,
        # 1e-3 um: far below the stage's 1 um steps, in a third of the digits.
        "loop_C": np.round(result.loop_C, 3).tolist(),
        "rim_contact_cycle": result.rim_contact_cycle,
        "threading_cycle": result.threading_cycle,
        "thumbnail_jpeg": jpeg_base64(result.last_frame, THUMBNAIL_PX),
    }
    if result.attention:
        row["attention"] = [
            {
                "cycle": shot.cycle,
                "frame_jpeg": jpeg_base64(shot.frame),
                "map": np.round(shot.attention, 2).tolist(),
            }
            for shot in result.attention
        ]
    if video_dir:
        setup, seed = result.setup, result.seed
        name = f"{setup}_{seed}.mp4"
        period = result.time_s / max(result.cycles, 1)
        labels = [f"{setup} {seed} t={i * period:.2f}s" for i in range(len(result.frames))]
        labels[-1] += f" {result.outcome}"
        write_video(Path(video_dir) / name, result.frames, 1.0 / period, labels)
        row["video"] = name
    return row


def run_rollouts(
    controller: Controller,
    jobs: Iterable[tuple[str, int]],
    config: RolloutConfig,
    batch_size: int,
    video_dir: str | None,
    on_row: Callable[[dict[str, Any]], None] = lambda row: None,
) -> list[dict[str, Any]]:
    """The rows of ``jobs`` in order: one rollout at a time when ``batch_size`` is 1,
    else in lockstep batches; ``on_row`` sees each row as soon as its rollout ends (so
    its frames are written and freed)."""
    record = bool(video_dir)

    def finished(result: RolloutResult) -> dict[str, Any]:
        row = rollout_row(result, video_dir)
        on_row(row)
        return row

    if batch_size == 1:
        return [
            finished(rollout(controller, setup, seed, config, record_frames=record))
            for setup, seed in jobs
        ]
    return rollout_batch(
        controller,
        jobs,
        batch_size,
        config,
        record_frames=record,
        on_finish=lambda _, result: finished(result),
    )


def usable_cores() -> int:
    """The cores this process may run on (its affinity, e.g. under ``taskset``)."""
    return len(os.sched_getaffinity(0))


_WORKER: dict[str, Any] = {}


def _init_worker(
    spec: ControllerSpec,
    config: RolloutConfig,
    video_dir: str | None,
    batch_size: int | None,
    share: int,
    threads: int,
    jobs: list[tuple[str, int]],
    claimed: Any,
    done: Any,
) -> None:
    import torch

    torch.set_num_threads(threads)
    controller, batch_size = make_controller(spec, batch_size)
    _WORKER.update(
        controller=controller,
        config=config,
        video_dir=video_dir,
        # No more than a worker's share of the jobs: a worker that took a whole batch of
        # a short job list at once would run it alone while the others idle.
        batch_size=min(batch_size, share),
        jobs=jobs,
        claimed=claimed,
        done=done,
    )


def _claim() -> Iterator[tuple[int, tuple[str, int]]]:
    """The jobs no worker has taken yet, one at a time (so a worker whose rollouts end
    early takes more, and none idles while another has a queue)."""
    jobs, claimed = _WORKER["jobs"], _WORKER["claimed"]
    while True:
        with claimed.get_lock():
            index = claimed.value
            claimed.value += 1
        if index >= len(jobs):
            return
        yield index, jobs[index]


def _count(_: dict[str, Any]) -> None:
    """Count a finished rollout for the progress bar."""
    with _WORKER["done"].get_lock():
        _WORKER["done"].value += 1


def _run_worker(_: int) -> list[tuple[int, dict[str, Any]]]:
    """This worker's rollouts, (job index, row) each, refilled from the shared jobs."""
    indices: list[int] = []

    def jobs() -> Iterator[tuple[str, int]]:
        for index, job in _claim():
            indices.append(index)
            yield job

    rows = run_rollouts(
        _WORKER["controller"],
        jobs(),
        _WORKER["config"],
        _WORKER["batch_size"],
        _WORKER["video_dir"],
        on_row=_count,
    )
    return list(zip(indices, rows, strict=True))


def evaluate(
    spec: ControllerSpec,
    protocol: str = "paper",
    config: RolloutConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
    jobs: list[tuple[str, int]] | None = None,
    video_dir: Path | None = None,
    batch_size: int | None = None,
    ray_address: str | None = None,
) -> list[dict[str, Any]]:
    """Run every rollout of ``protocol`` (or ``jobs``), in parallel over the cores (or,
    with ``ray_address``, as tasks on that Ray cluster: ``cluster.evaluate_sweep``);
    with ``video_dir``, each rollout's microscope view is also written there as MP4.

    Each worker takes the next job not yet taken whenever it has room, and runs a
    policy's rollouts in lockstep batches of ``batch_size`` (default:
    ``default_batch_size`` of the policy's device; 1: one at a time), at most its share
    of the jobs. Each worker runs torch on its share of the cores. Results come back in
    job order; which worker or batch ran a rollout does not change it.
    """
    config = config or RolloutConfig()
    if batch_size is not None and batch_size < 1:
        raise ValueError(
            f"batch_size: expected at least 1 (or None for the default), got {batch_size}"
        )
    jobs = jobs if jobs is not None else protocol_jobs(protocol)
    if ray_address is not None:
        from microhook.evaluate.cluster import evaluate_sweep

        videos = None if video_dir is None else {None: Path(video_dir)}
        return evaluate_sweep(
            {None: (spec, jobs)}, ray_address, config, batch_size, videos, progress
        )[None]
    if video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    cores = usable_cores()
    workers = max(1, min(workers or cores, len(jobs)))
    shared = workers_context()
    claimed, done = shared.Value("q", 0), shared.Value("q", 0)
    video = None if video_dir is None else str(video_dir)
    share, threads = -(-len(jobs) // workers), max(1, cores // workers)
    initargs = (spec, config, video, batch_size, share, threads, jobs, claimed, done)
    results: list[dict[str, Any]] = [{} for _ in jobs]
    with (
        worker_pool(workers, _init_worker, initargs) as pool,
        tqdm(
            total=len(jobs),
            desc=f"rollouts {spec.run or spec.kind}",
            unit="rollout",
            disable=not progress,
        ) as bar,
    ):
        shares = pool.map_async(_run_worker, range(workers), chunksize=1)
        while not shares.ready():
            shares.wait(1.0)
            bar.update(done.value - bar.n)
        for share_rows in shares.get():  # re-raises a worker's error here
            for i, row in share_rows:
                results[i] = row
        bar.update(done.value - bar.n)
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
