"""Closed-loop rollouts in the simulator, as the paper evaluates.

Every 150 ms cycle the env renders a frame. Every ``executed_steps`` cycles (the
controller's: 2 for the paper's policies, 1 for the expert) the controller
(``microhook.control.Controller``) is called on the current frame and the first
``executed_steps`` steps of its chunk are executed (the chunk is cumulative displacement
from the current position, eq. 8, so step i moves by ``a_i - a_{i-1}``); no temporal
ensembling (the paper found none helped). Rollouts use the evaluation needle, not the
demonstration one.

Outcome: the simulator's success or failure cause (FME bent or pushed, tip out of view,
passed beside the loop, time limit), plus premature stopping: the needle has moved less
than ``stop_motion_um`` over the last ``stop_cycles`` cycles before succeeding.

``rollout`` runs one rollout; ``rollout_batch`` runs several in lockstep, one
``predict_action_chunks`` call per round for every env still running, with the same
rules per env.

Besides the outcome each rollout keeps what the report shows of it: the loop centre in
{C} per cycle, the first cycle of rim contact, the cycle of the switch to threading
(``threading_flag``), the last frame, and for a policy with object attention its map
over the frame at a few calls spread over the rollout.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from microhook.control import ChunkOutput, Controller, chunk_steps
from microhook.demo.expert import ExpertController
from microhook.sim.contact import SUCCESS
from microhook.sim.env import HookingEnv

PREMATURE_STOP = "premature_stop"
ATTENTION_SNAPSHOTS = 4
"""Policy calls whose attention a rollout keeps, evenly spread from the first call."""
SNAPSHOT_PX = 128
"""Side of the frame kept with each attention snapshot."""


def threading_flag(controller: Controller, rollout: int, output: ChunkOutput) -> bool | None:
    """Whether ``controller`` is threading after ``output``, its call for rollout
    ``rollout``: the scripted expert's own flag (its chunks carry none, so it is read from
    the expert), HLF's threading stage (2), or for a policy predicting progress p >= 0
    (eq. 6: p is 0 at the switch and positive while threading). None for a policy that
    says neither (the plain ACT baselines)."""
    if isinstance(controller, ExpertController):
        return controller.experts[rollout].threading
    stage = getattr(output, "stage", None)
    if stage is not None:
        return int(stage) == 2
    progress = getattr(output, "progress", None)
    return None if progress is None else float(progress) >= 0.0


@dataclass
class AttentionSnapshot:
    """The object attention of one policy call over the frame it saw."""

    cycle: int
    frame: np.ndarray
    """(SNAPSHOT_PX, SNAPSHOT_PX, 3) uint8, the frame downscaled."""
    attention: np.ndarray
    """(h, w) attention in [0, 1], the policy's token grid."""


@dataclass(frozen=True)
class RolloutConfig:
    """How a policy is run closed-loop."""

    stop_cycles: int = 10
    """Window of the premature-stop rule (10 cycles = 1.5 s)."""
    stop_motion_um: float = 2.0
    """Less total motion than this over the window, before success, is a stop."""
    needle: str = "eval"
    """Needle for evaluation (the paper evaluates with a different needle)."""
    max_cycles: int | None = None
    """Time limit (None: the setup's, 400 cycles = 60 s)."""
    noise: bool | None = None
    """Sensor noise (None: the setup's)."""
    contact: str | None = None
    """A named contact (``microhook.sim.config.CONTACTS``) instead of the setup's own."""
    paired: bool = False
    """Every setup draws the scene of the seed alone (the same geometry under each look)
    instead of its own."""


@dataclass
class RolloutResult:
    """One rollout."""

    setup: str
    seed: int
    outcome: str
    success: bool
    cycles: int
    time_s: float
    positions_R: np.ndarray
    """(T+1, 3) stage readings, um."""
    positions_C: np.ndarray
    """(T+1, 3) the same in {C}."""
    progress: list[float] = field(default_factory=list)
    w_local: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    """Frames, when recorded for a video."""
    calls: list[Any] = field(default_factory=list)
    """Policy outputs, when recorded (attention maps for figures)."""
    infos: list[dict[str, Any]] = field(default_factory=list)
    """Ground truth of the frame each policy call saw, when calls are recorded."""
    R_CR: np.ndarray = field(default_factory=lambda: np.eye(3))
    """The scene's rotation from {R} to {C}."""
    loop_C: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(T+1, 3) loop centre in {C}, um (it moves when the needle drags the FME)."""
    contact: list[bool] = field(default_factory=list)
    """(T+1) the needle touches the FME, per cycle."""
    commands_C: list[np.ndarray] = field(default_factory=list)
    """(T) the move issued at each cycle, {C} um, before the stage's clip."""
    rim_contact_cycle: int | None = None
    """First cycle whose frame shows the tip on the loop's rim (None: never)."""
    threading_cycle: int | None = None
    """Cycle of the frame on which the controller switched to threading (None: never,
    or a controller that does not say, see ``threading_flag``)."""
    last_frame: np.ndarray | None = None
    """The frame at the end."""
    attention: list[AttentionSnapshot] = field(default_factory=list)
    """A few calls' attention, evenly spread (policies with object attention)."""

    def summary(self) -> dict[str, Any]:
        return {
            "setup": self.setup,
            "seed": self.seed,
            "outcome": self.outcome,
            "success": self.success,
            "cycles": self.cycles,
            "time_s": self.time_s,
        }


class _Episode:
    """One rollout's env and record, advanced one policy call at a time, so that a single
    loop (``rollout``) and a lockstep batch of them (``rollout_batch``) share every rule
    of execution and outcome."""

    def __init__(
        self,
        setup: str,
        seed: int,
        executed_steps: int,
        config: RolloutConfig,
        record_frames: bool,
        record_calls: bool,
        env_factory: Callable[..., HookingEnv],
    ) -> None:
        self.executed_steps = executed_steps
        self.config = config
        self.record_frames = record_frames
        self.record_calls = record_calls
        self.env = env_factory(
            setup,
            needle=config.needle,
            noise=config.noise,
            max_cycles=config.max_cycles,
            contact=config.contact,
            paired=config.paired,
        )
        self.image, self.info = self.env.reset(seed=seed)
        self.positions = [self.info["position_R"]]
        self.loops = [self.info["loop_R"]]
        self.result = RolloutResult(
            self.env.setup.name, seed, "", False, 0, 0.0, np.zeros(0), np.zeros(0)
        )
        self.result.contact.append(bool(self.info["contact"]))
        self.outcome: str | None = None
        self.calls = 0
        self.stride = 1
        """Calls between kept attention snapshots; doubles as the rollout goes on."""

    @property
    def observation(self) -> dict[str, Any]:
        return {"image": self.image, "info": self.info}

    def _snapshot(self, attention: np.ndarray) -> None:
        """Keep every ``stride``-th call's attention; when more than twice
        ``ATTENTION_SNAPSHOTS`` are kept, double the stride and drop every other one, so a
        rollout of any length keeps a few evenly spread calls in bounded memory."""
        kept = self.result.attention
        if (self.calls - 1) % self.stride:
            return
        frame = cv2.resize(self.image, (SNAPSHOT_PX, SNAPSHOT_PX), interpolation=cv2.INTER_AREA)
        kept.append(AttentionSnapshot(self.info["cycle"], frame, np.asarray(attention, float)))
        if len(kept) > 2 * ATTENTION_SNAPSHOTS:
            kept[:] = kept[::2]
            self.stride *= 2

    def execute(self, output: ChunkOutput, threading: bool | None = None) -> bool:
        """Execute the first ``executed_steps`` steps of one call's chunk, ``threading``
        the controller's flag after it (``threading_flag``); True once the rollout has
        ended."""
        config, result = self.config, self.result
        self.calls += 1
        if self.record_calls:
            result.calls.append(output)
            result.infos.append(self.info)
        if getattr(output, "progress", None) is not None:
            result.progress.append(float(output.progress))
            result.w_local.append(float(output.w_local))
        if getattr(output, "attention", None) is not None:
            self._snapshot(output.attention)
        if threading and result.threading_cycle is None:
            result.threading_cycle = int(self.info["cycle"])
        for step in chunk_steps(output.chunk, self.executed_steps):
            if self.record_frames:
                result.frames.append(self.image)
            result.commands_C.append(step)
            self.image, _, terminated, truncated, self.info = self.env.step(step)
            self.positions.append(self.info["position_R"])
            self.loops.append(self.info["loop_R"])
            result.contact.append(bool(self.info["contact"]))
            if self.info["rim_contact"] and result.rim_contact_cycle is None:
                result.rim_contact_cycle = int(self.info["cycle"])
            if terminated or truncated:
                self.outcome = self.info["outcome"]
                break
            recent = np.asarray(self.positions[-config.stop_cycles - 1 :])
            if len(recent) > config.stop_cycles:
                travelled = np.abs(np.diff(recent, axis=0)).sum()
                if travelled < config.stop_motion_um:
                    self.outcome = PREMATURE_STOP
                    break
        return self.outcome is not None

    def finish(self) -> RolloutResult:
        result = self.result
        if self.record_frames:
            result.frames.append(self.image)
        positions_R = np.asarray(self.positions)
        result.outcome = self.outcome
        result.success = self.outcome == SUCCESS
        result.cycles = self.info["cycle"]
        result.time_s = self.info["time_s"]
        result.positions_R = positions_R
        result.positions_C = positions_R @ self.env.R_CR.T
        result.R_CR = self.env.R_CR.copy()
        result.loop_C = np.asarray(self.loops) @ self.env.R_CR.T
        result.last_frame = self.image
        kept = result.attention
        if len(kept) > ATTENTION_SNAPSHOTS:
            picks = np.linspace(0, len(kept) - 1, ATTENTION_SNAPSHOTS).round().astype(int)
            result.attention = [kept[i] for i in picks]
        return result


def rollout(
    controller: Controller,
    setup: str,
    seed: int,
    config: RolloutConfig = RolloutConfig(),
    record_frames: bool = False,
    record_calls: bool = False,
    env_factory: Callable[..., HookingEnv] = HookingEnv,
) -> RolloutResult:
    """Run ``controller`` on the scene ``(setup, seed)`` until the episode ends."""
    episode = _Episode(
        setup, seed, controller.executed_steps, config, record_frames, record_calls, env_factory
    )
    controller.reset()
    while True:
        output = controller.predict_action_chunk(episode.observation)
        if episode.execute(output, threading_flag(controller, 0, output)):
            return episode.finish()


def rollout_batch(
    controller: Controller,
    jobs: Iterable[tuple[str, int]],
    batch_size: int,
    config: RolloutConfig = RolloutConfig(),
    record_frames: bool = False,
    on_finish: Callable[[int, RolloutResult], Any] | None = None,
    env_factory: Callable[..., HookingEnv] = HookingEnv,
) -> list[Any]:
    """Run the rollouts ``jobs`` ((setup, seed) each) with up to ``batch_size`` envs in
    lockstep: each round, one ``predict_action_chunks`` call on every running env's
    observation (each env its own rollout id, reset when it starts, so per-rollout state
    such as HLF's stage stays apart), then each env executes its own chunk. An env whose
    episode ended hands its slot to the next job, so the batch stays full until the jobs
    run out; ``jobs`` is read lazily, one job per freed slot, so it may be fed by other
    workers' progress.

    Each env has its own seed and RNG and each row of a batch is computed independently,
    so a rollout's result does not depend on its batch or its neighbours (up to the order
    of floating-point sums in the policy). Returns, in job order, ``on_finish(i, result)``
    of each rollout i (default: the result itself), called as soon as it ends so that its
    frames can be written and freed.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size: expected at least 1, got {batch_size}")
    finish = on_finish or (lambda _, result: result)
    results: dict[int, Any] = {}
    waiting = enumerate(jobs)
    running: dict[int, _Episode] = {}

    def fill() -> None:
        while len(running) < batch_size:
            job = next(waiting, None)
            if job is None:
                return
            i, (setup, seed) = job
            controller.reset(i)
            running[i] = _Episode(
                setup, seed, controller.executed_steps, config, record_frames, False, env_factory
            )

    fill()
    while running:
        ids = list(running)
        outputs = controller.predict_action_chunks([running[i].observation for i in ids], ids)
        for i, output in zip(ids, outputs, strict=True):
            if running[i].execute(output, threading_flag(controller, i, output)):
                results[i] = finish(i, running.pop(i).finish())
                controller.release(i)  # ids are job indices: never called again
        fill()
    return [results[i] for i in range(len(results))]
