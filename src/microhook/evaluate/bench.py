"""``microhook bench evaluate``: closed-loop rollouts per second, one rollout at a time
against batched, measured in the same run on the same rollouts.

Each round runs the whole ``evaluate`` of the same jobs twice, unbatched
(``batch_size=1``) then batched, so worker start-up (forking, loading the policy) is
inside both timings, as it is for a user. The medians over rounds are
reported with the outcomes of both paths, which must agree.

Each path is also run once in this process on one torch thread with its policy calls
timed (``split``): seconds per frame in the policy (backbone and heads) against the rest
(the simulator's two rendered cycles per call and the rollout's rules), the profile
that says where a round's time goes.

Without a run directory a throwaway policy is built (``throwaway_run``): the cpu
preset's MicroHookACT on its real backbone with a freshly initialised head. Its moves are
meaningless, so its rollouts are capped (``max_cycles``, default 60) and mostly end at
the time limit; speed does not depend on the weights.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from microhook.control import ChunkOutput, Controller, Observation
from microhook.evaluate.rollout import RolloutConfig
from microhook.evaluate.runner import (
    BATCH_SIZES,
    ControllerSpec,
    evaluate,
    make_controller,
    protocol_jobs,
    run_rollouts,
    usable_cores,
)
from microhook.policy.untrained import throwaway_run

THROWAWAY_MAX_CYCLES = 60
"""Rollout cap for the throwaway policy (9 s of simulated time), whose rollouts would
otherwise all run to the 400-cycle limit."""


def bench_evaluate(
    repeats: int = 50,
    run: str | None = None,
    batch_size: str | None = None,
    rollouts: str = "10",
    workers: str | None = None,
    max_cycles: str | None = None,
    rounds: str = "3",
    protocol: str = "paper",
    device: str = "cpu",
) -> dict[str, Any]:
    """Median rollouts/s of the unbatched and the batched path and their ratio
    (``repeats`` unused: one round is two whole evaluations; ``rounds`` sets how many).

    ``run``: a training run directory (default: a throwaway policy, see the module).
    ``rollouts``: the first N jobs of ``protocol``, taken setup by setup in turn.
    ``batch_size``: default the cpu default (``BATCH_SIZES``); ``workers``: default
    every core the process may run on. ``device``: where the policy runs (``cuda``: each
    worker's policy on the GPU; the default batch size is then the CUDA one).
    """
    from microhook.devices import resolve_device
    from microhook.policy.configuration_microhook import PolicyConfig

    n_workers = int(workers) if workers else usable_cores()
    batch = int(batch_size) if batch_size else BATCH_SIZES[resolve_device(device).type]
    n_rounds = int(rounds)
    if n_rounds < 1:
        raise ValueError(f"option 'rounds': expected at least 1, got {n_rounds}")
    with tempfile.TemporaryDirectory() as tmp:
        if run is None:
            run_dir = throwaway_run(Path(tmp) / "throwaway")
            cap = int(max_cycles) if max_cycles else THROWAWAY_MAX_CYCLES
            source = "throwaway: cpu preset, untrained head (microhook.evaluate.bench)"
        else:
            run_dir = Path(run)
            if not (run_dir / "config.json").is_file():
                raise FileNotFoundError(f"option 'run': {run_dir} has no config.json")
            cap = int(max_cycles) if max_cycles else None
            source = str(run_dir)
        config = PolicyConfig.load(run_dir / "config.json")
        jobs = _interleaved(protocol_jobs(protocol))[: int(rollouts)]
        spec = ControllerSpec("policy", str(run_dir), device=device)
        rollout_config = RolloutConfig(max_cycles=cap)
        load_before = os.getloadavg()[0]
        seconds: dict[str, list[float]] = {"unbatched": [], "batched": []}
        outcomes: dict[str, list[tuple[str, int]]] = {}
        for _ in range(n_rounds):
            for path, size in (("unbatched", 1), ("batched", batch)):
                start = time.perf_counter()
                rows = evaluate(
                    spec,
                    protocol,
                    rollout_config,
                    workers=n_workers,
                    progress=False,
                    jobs=jobs,
                    batch_size=size,
                )
                seconds[path].append(time.perf_counter() - start)
                outcomes[path] = [(r["outcome"], r["cycles"]) for r in rows]
        split = {
            path: _split(spec, jobs, rollout_config, size)
            for path, size in (("unbatched", 1), ("batched", batch))
        }
    rates = {path: len(jobs) / statistics.median(times) for path, times in seconds.items()}
    return {
        "benchmark": "evaluate",
        "run": source,
        "method": config.method,
        "backbone": config.backbone,
        "input_size": config.input_size,
        "device": device,
        "batch_size": batch,
        # runner.evaluate caps a worker's batch at its share of the jobs
        "batch_per_worker": min(batch, -(-len(jobs) // n_workers)),
        "rollouts": len(jobs),
        "workers": n_workers,
        "torch_threads_per_worker": max(1, usable_cores() // n_workers),
        "max_cycles": cap,
        "rounds": n_rounds,
        "cycles_total": sum(c for _, c in outcomes["batched"]),
        "unbatched_rollouts_per_s": round(rates["unbatched"], 4),
        "batched_rollouts_per_s": round(rates["batched"], 4),
        "ratio": round(rates["batched"] / rates["unbatched"], 3),
        "seconds": {path: [round(t, 2) for t in times] for path, times in seconds.items()},
        "same_outcomes": outcomes["unbatched"] == outcomes["batched"],
        "split_one_process": split,
        # other processes on the machine skew CPU timings; record how busy it was
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }


def _interleaved(jobs: list[tuple[str, int]]) -> list[tuple[str, int]]:
    """The jobs taken one setup at a time in turn, so that a prefix covers every setup."""
    by_setup: dict[str, list[tuple[str, int]]] = {}
    for job in jobs:
        by_setup.setdefault(job[0], []).append(job)
    queues = list(by_setup.values())
    out = []
    while any(queues):
        for queue in queues:
            if queue:
                out.append(queue.pop(0))
    return out


class _TimedPolicy(Controller):
    """A controller whose policy calls are timed: seconds and frames, summed."""

    def __init__(self, controller: Controller) -> None:
        super().__init__(controller.executed_steps)
        self.controller = controller
        self.seconds = 0.0
        self.frames = 0

    def start(self, rollout: int) -> None:
        self.controller.reset(rollout)

    def forget(self, rollout: int) -> None:
        self.controller.release(rollout)

    def predict_action_chunks(
        self, observations: Sequence[Observation], rollouts: Sequence[int]
    ) -> list[ChunkOutput]:
        start = time.perf_counter()
        outputs = self.controller.predict_action_chunks(observations, rollouts)
        self.seconds += time.perf_counter() - start
        self.frames += len(rollouts)
        return outputs


def _split(
    spec: ControllerSpec, jobs: list[tuple[str, int]], config: RolloutConfig, batch: int
) -> dict[str, Any]:
    """One path's rollouts of ``jobs`` in this process on one torch thread, the policy's
    calls timed: milliseconds per policy frame in the policy and in the rest (the
    simulator's cycles, rendering included, and the rollout's rules)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        controller, _ = make_controller(spec, batch)
        timed = _TimedPolicy(controller)
        start = time.perf_counter()
        rows = run_rollouts(timed, jobs, config, batch, None)
        total = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    cycles = sum(r["cycles"] for r in rows)
    return {
        "seconds": round(total, 2),
        "policy_frames": timed.frames,
        "cycles": cycles,
        "policy_ms_per_frame": round(1000 * timed.seconds / timed.frames, 1),
        "rest_ms_per_frame": round(1000 * (total - timed.seconds) / timed.frames, 1),
        "policy_share": round(timed.seconds / total, 3),
    }
