"""Expert corrections of a trained policy: HG-DAgger-style data aggregation.

A policy trained on demonstrations alone meets states no demonstration shows (a tip
that arrives 15 um off the loop's axis, a rim contact it did not react to), and nothing
in its data says what to do there. Here the policy drives the simulator as in
evaluation (``select_action`` every cycle: called every ``executed_steps`` cycles, its
first steps executed) while the scripted expert watches every cycle with its usual
perception model and reaction delay, and takes control when it judges the policy to be
going wrong:

* ``switch``: the expert sees the rim deflect (it would start threading now) and the
  step the policy is about to make is not a threading move along R's Z;
* ``misaligned``: the tip is near focus (the expert's fine-alignment stage), the judged
  in-plane error has stayed above ``misaligned_um`` and the policy has not reduced it by
  ``min_correction_um`` over the last ``patience_cycles`` cycles (the expert itself
  enters fine alignment up to 35 um off at times, and corrects 2 um per cycle);
* ``stalled``: before any contact, the needle moved less than ``stall_um`` over the
  last ``stall_cycles`` cycles (the expert moves at least 2 um every cycle).

From the take-over on, the expert drives to the end, and only that part is recorded,
as an ordinary episode with ``source`` "sim-correction": the frames the policy drove
have no expert label, as in HG-DAgger. Failed takes are discarded and counted. The
episodes go beside the demonstrations (``correction_*.h5`` sorts before
``episode_*.h5``, so the validation split, the last episodes by name, stays on
demonstrations) and training on the directory aggregates both.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from microhook.control import Controller
from microhook.data.episode import Episode, write_episode
from microhook.demo.collect import Recorder, command_to_camera
from microhook.demo.expert import FINE, THREADING, ExpertConfig, ScriptedExpert
from microhook.files import write_json_atomic
from microhook.sim.contact import SUCCESS
from microhook.sim.env import HookingEnv
from microhook.workers import pool as worker_pool

CORRECTION_SEED_BASE = 50_000
"""First scene seed of correction rollouts: above the demonstrations' (0 up) and below
the evaluation's (100 000 up), so no evaluation scene is ever trained on."""


@dataclass(frozen=True)
class InterventionConfig:
    """When the watching expert takes control (see the module docstring)."""

    misaligned_um: float = 8.0
    """Judged in-plane error, in fine alignment, that the policy must be reducing."""
    patience_cycles: int = 6
    """Window of the misalignment rule (6 cycles = 3 policy calls)."""
    min_correction_um: float = 4.0
    """Least reduction of the judged error over that window (the expert's: 12 um)."""
    stall_cycles: int = 20
    """Window of the stall rule (20 cycles = 3 s)."""
    stall_um: float = 12.0
    """Less displacement than this over the window, before contact, is a stall."""
    threading_cosine: float = 0.97
    """A policy step counts as threading when its cosine with R's Z is above this (the
    camera's 30 degree tilt puts C's Z at cosine 0.87 from R's Z)."""
    max_cycles: int | None = None
    """Time limit (None: the setup's)."""


@dataclass
class Correction:
    """One corrected rollout: the trigger, and the expert's episode from the take-over."""

    seed: int
    trigger: str | None
    """None when the policy ended the rollout without the expert taking over."""
    takeover_cycle: int | None
    outcome: str
    episode: Episode | None = None


def correct_rollout(
    policy: Controller,
    env: HookingEnv,
    seed: int,
    config: InterventionConfig = InterventionConfig(),
    expert_config: ExpertConfig = ExpertConfig(),
) -> Correction:
    """Run ``policy`` on scene ``seed`` under the expert's watch (module docstring).

    ``policy`` is a ``microhook.control.Controller`` (a trained
    ``microhook.policy.inference.Policy``); it sees the image and the simulator's info.
    """
    image, info = env.reset(seed=seed)
    policy.reset()
    expert = ScriptedExpert(expert_config, env.R_CR, env.setup.optics, env.scene.entropy)
    thread_axis_C = env.R_CR @ np.array([0.0, 0.0, 1.0])
    positions = [np.asarray(info["position_R"], dtype=float)]
    touched = False
    fine_errors: list[float] = []
    recorder: Recorder | None = None
    trigger: str | None = None
    takeover: int | None = None
    while True:
        # The expert perceives every cycle, driving or not, so its stage and its
        # delayed view are current when it takes over.
        command = expert.act(info)
        touched = touched or bool(info["contact"])
        if command.stage == FINE:
            fine_errors.append(float(np.linalg.norm(expert.last_seen["error_xy"])))
        if recorder is None:
            step = policy.select_action({"image": image, "info": info})
            # Judged on the step the policy is about to make, so that a policy that
            # switches when the expert would is left alone.
            trigger = _trigger(
                command, step, thread_axis_C, positions, fine_errors, touched, config
            )
            if trigger is not None:
                recorder = Recorder(env, "sim-correction")
                takeover = int(info["cycle"])
        if recorder is not None:
            recorder.record(image, info, command)
            step = command_to_camera(env, command)
        image, _, terminated, truncated, info = env.step(step)
        positions.append(np.asarray(info["position_R"], dtype=float))
        if terminated or truncated:
            outcome = info["outcome"]
            episode = None
            if recorder is not None:
                recorder.record(image, info, None)
                episode = recorder.episode(outcome)
            return Correction(seed, trigger, takeover, outcome, episode)


def _trigger(
    command: Any,
    policy_step: np.ndarray,
    thread_axis_C: np.ndarray,
    positions: list[np.ndarray],
    fine_errors: list[float],
    touched: bool,
    config: InterventionConfig,
) -> str | None:
    if command.stage == THREADING:
        norm = float(np.linalg.norm(policy_step))
        cosine = float(policy_step @ thread_axis_C) / norm if norm > 0 else 0.0
        return None if cosine > config.threading_cosine else "switch"
    window = config.patience_cycles
    if command.stage == FINE and len(fine_errors) > window:
        now, before = fine_errors[-1], fine_errors[-1 - window]
        stayed = min(fine_errors[-1 - window :]) > config.misaligned_um
        if stayed and before - now < config.min_correction_um:
            return "misaligned"
    if not touched and len(positions) > config.stall_cycles:
        moved = np.linalg.norm(positions[-1] - positions[-1 - config.stall_cycles])
        if moved < config.stall_um:
            return "stalled"
    return None


@dataclass
class CorrectionReport:
    """What a correction run did (``corrections_seed<first>.json`` beside the episodes)."""

    run: str
    setup: str
    needle: str
    rollouts: int
    intervention: dict[str, Any]
    saved: list[str] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    wall_time_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        triggers: dict[str, int] = {}
        for row in self.rows:
            key = row["trigger"] or "none"
            triggers[key] = triggers.get(key, 0) + 1
        return {
            "run": self.run,
            "setup": self.setup,
            "needle": self.needle,
            "rollouts": self.rollouts,
            "intervention": self.intervention,
            "saved": len(self.saved),
            "triggers": triggers,
            "policy_successes_unaided": sum(
                1 for r in self.rows if r["trigger"] is None and r["outcome"] == SUCCESS
            ),
            "expert_failures_after_takeover": sum(
                1 for r in self.rows if r["trigger"] is not None and r["outcome"] != SUCCESS
            ),
            "files": self.saved,
            "rollout_rows": self.rows,
            "wall_time_s": self.wall_time_s,
        }


PolicyLoader = Callable[[Path, str], Controller]
"""Loads the controller of a run's checkpoint, ``microhook.policy.inference.Policy.load``
(passed in by the caller: demonstrations sit below the policy room). It is sent to each
worker process, so it must pickle (a module-level function or a class's method does)."""


_WORKER: dict[str, Any] = {}


def _init_worker(
    load_policy: PolicyLoader, run: str, checkpoint: str, setup: str, needle: str, config: dict
) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["policy"] = load_policy(Path(run), checkpoint)
    cfg = InterventionConfig(**config)
    _WORKER["env"] = HookingEnv(setup, needle=needle, max_cycles=cfg.max_cycles)
    _WORKER["config"] = cfg


def _run_seed(seed: int) -> Correction:
    return correct_rollout(_WORKER["policy"], _WORKER["env"], seed, _WORKER["config"])


def collect_corrections(
    load_policy: PolicyLoader,
    run: Path,
    out: Path,
    rollouts: int,
    setup: str = "standard",
    needle: str = "demo",
    first_seed: int = CORRECTION_SEED_BASE,
    config: InterventionConfig = InterventionConfig(),
    checkpoint: str = "best",
    workers: int | None = None,
    progress: bool = True,
) -> CorrectionReport:
    """Run ``rollouts`` corrected rollouts of the policy in ``run`` (loaded by
    ``load_policy(run, checkpoint)`` in each worker); save the expert's
    successful takes into ``out`` as ``correction_NNNN.h5`` (numbering goes on from the
    files already there) and write ``corrections_seed<first_seed>.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not (Path(run) / checkpoint / "model.safetensors").is_file():
        raise FileNotFoundError(f"{run}/{checkpoint}/model.safetensors: no trained policy")
    report = CorrectionReport(str(run), setup, needle, rollouts, asdict(config))
    start = time.perf_counter()
    index = len(list(out.glob("correction_*.h5")))
    seeds = list(range(first_seed, first_seed + rollouts))
    workers = max(1, min(workers or os.cpu_count() or 1, len(seeds)))
    args = (load_policy, str(run), checkpoint, setup, needle, asdict(config))
    with worker_pool(workers, _init_worker, args) as pool:
        bar = tqdm(
            pool.imap(_run_seed, seeds),
            total=len(seeds),
            desc="corrections",
            unit="rollout",
            disable=not progress,
        )
        for result in bar:
            row = {
                "seed": result.seed,
                "trigger": result.trigger,
                "takeover_cycle": result.takeover_cycle,
                "outcome": result.outcome,
                "file": None,
            }
            if result.episode is not None and result.outcome == SUCCESS:
                path = out / f"correction_{index:04d}.h5"
                write_episode(path, result.episode)
                index += 1
                report.saved.append(path.name)
                row["file"] = path.name
            report.rows.append(row)
            bar.set_postfix(saved=len(report.saved))
    report.wall_time_s = time.perf_counter() - start
    write_json_atomic(out / f"corrections_seed{first_seed}.json", report.as_dict())
    return report
