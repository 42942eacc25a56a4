"""Closed-loop rollouts in the simulator, as the paper evaluates.

Every 150 ms cycle the env renders a frame. Every ``executed_steps`` (2) cycles the
policy is called on the current frame and the first 2 steps of its chunk are executed
(the chunk is cumulative displacement from the current position, eq. 8, so step i moves
by ``a_i - a_{i-1}``); no temporal ensembling (the paper found none helped). Rollouts
use the evaluation needle, not the demonstration one.

Outcome: the simulator's success or failure cause (FME bent or pushed, tip out of view,
passed beside the loop, time limit), plus premature stopping: the needle has moved less
than ``stop_motion_um`` over the last ``stop_cycles`` cycles before succeeding.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from microhook.sim.contact import SUCCESS
from microhook.sim.env import HookingEnv

PREMATURE_STOP = "premature_stop"


@dataclass(frozen=True)
class RolloutConfig:
    """How a policy is run closed-loop."""

    executed_steps: int = 2
    """Chunk steps executed per policy call (the paper: 2)."""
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


class Controller(Protocol):
    """Maps the current frame to a chunk (an object with ``.chunk`` (k, 3) in {C}, um).

    Learned policies look at ``image`` only; ``info`` (the simulator's ground truth) is
    passed for scripted references such as the demonstration expert.
    """

    def reset(self) -> None: ...

    def act(self, image: np.ndarray, info: dict[str, Any]) -> Any: ...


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

    def summary(self) -> dict[str, Any]:
        return {
            "setup": self.setup,
            "seed": self.seed,
            "outcome": self.outcome,
            "success": self.success,
            "cycles": self.cycles,
            "time_s": self.time_s,
        }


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
    env = env_factory(setup, needle=config.needle, noise=config.noise, max_cycles=config.max_cycles)
    image, info = env.reset(seed=seed)
    controller.reset()
    positions = [info["position_R"]]
    result = RolloutResult(env.setup.name, seed, "", False, 0, 0.0, np.zeros(0), np.zeros(0))
    outcome = None
    while outcome is None:
        output = controller.act(image, info)
        chunk = np.asarray(output.chunk, dtype=float)
        if record_calls:
            result.calls.append(output)
            result.infos.append(info)
        if getattr(output, "progress", None) is not None:
            result.progress.append(float(output.progress))
            result.w_local.append(float(output.w_local))
        previous = np.zeros(3)
        for step in chunk[: config.executed_steps]:
            if record_frames:
                result.frames.append(image)
            image, _, terminated, truncated, info = env.step(step - previous)
            previous = step
            positions.append(info["position_R"])
            if terminated or truncated:
                outcome = info["outcome"]
                break
            recent = np.asarray(positions[-config.stop_cycles - 1 :])
            if len(recent) > config.stop_cycles:
                travelled = np.abs(np.diff(recent, axis=0)).sum()
                if travelled < config.stop_motion_um:
                    outcome = PREMATURE_STOP
                    break
    if record_frames:
        result.frames.append(image)
    positions_R = np.asarray(positions)
    result.outcome = outcome
    result.success = outcome == SUCCESS
    result.cycles = info["cycle"]
    result.time_s = info["time_s"]
    result.positions_R = positions_R
    result.positions_C = positions_R @ env.R_CR.T
    return result
