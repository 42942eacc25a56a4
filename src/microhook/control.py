"""The closed-loop controller interface: what drives the needle one 150 ms cycle at a time.

A learned policy (``microhook.policy.inference.Policy``) and the scripted demonstration
expert (``microhook.demo.expert.ExpertController``) both implement it, and rollouts,
expert corrections and the rig's control loop use nothing else. It is shaped like
LeRobot's ``PreTrainedPolicy``:

* ``predict_action_chunk(observation)``: a chunk of k cumulative displacements in {C}
  (um) from the current position, eq. 8, with whatever there is to visualise;
* ``select_action(observation)``: the next cycle's relative move in {C} (um): the
  controller is called every ``executed_steps`` cycles and the first ``executed_steps``
  steps of its chunk are executed in between (no temporal ensembling, as the paper);
* ``reset()``: start a new rollout (empties the queue and any per-rollout state);
* ``release(rollout)``: a rollout has ended, its state may go (a policy that keeps
  features per rollout would otherwise hold every finished rollout's);
* ``predict_action_chunks(observations, rollouts)``: the batched form, one chunk per
  running rollout in one call; state is kept per rollout id, and the single-rollout
  methods are rollout ``0``.

An observation is a mapping with ``"image"`` (uint8 (H, W, 3) RGB frame) and, in the
simulator, ``"info"`` (its ground truth, read only by scripted controllers such as the
expert; a learned policy looks at the image alone).

This module sits below every room (it imports none), so that ``demo`` can implement it
and ``evaluate`` run it without either importing the other.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Observation = Mapping[str, Any]
"""``{"image": uint8 (H, W, 3), "info": the simulator's ground truth (optional)}``."""


@dataclass
class ChunkOutput:
    """One controller call."""

    chunk: np.ndarray
    """(k, 3) cumulative displacements in {C}, um, from the position the frame was taken
    at (step i moves by ``chunk[i] - chunk[i - 1]``)."""


def chunk_steps(chunk: np.ndarray, executed_steps: int) -> list[np.ndarray]:
    """The relative moves (3,) of a chunk's first ``executed_steps`` steps, in order."""
    steps = np.asarray(chunk, dtype=float)[:executed_steps]
    return list(np.diff(np.vstack([np.zeros(3), steps]), axis=0))


class Controller(ABC):
    """Reset / select_action / predict_action_chunk, over per-rollout chunk queues."""

    def __init__(self, executed_steps: int) -> None:
        if executed_steps < 1:
            raise ValueError(f"executed_steps: expected at least 1, got {executed_steps}")
        self.executed_steps = executed_steps
        """Chunk steps executed per call (the paper's policies: 2; the expert: 1)."""
        self._queues: dict[int, deque[np.ndarray]] = {}

    def reset(self, rollout: int = 0) -> None:
        """Start rollout ``rollout`` afresh: its queue empties and its state restarts."""
        self._queues[rollout] = deque()
        self.start(rollout)

    def start(self, rollout: int) -> None:  # noqa: B027 - a hook, empty by default
        """Per-rollout state to restart at ``reset`` (HLF's stage, the expert's memory)."""

    def release(self, rollout: int = 0) -> None:
        """Rollout ``rollout`` has ended: free its queue and per-rollout state (a later
        ``reset`` starts it afresh)."""
        self._queues.pop(rollout, None)
        self.forget(rollout)

    def forget(self, rollout: int) -> None:  # noqa: B027 - a hook, empty by default
        """Drop the per-rollout state that ``start`` began."""

    def select_action(self, observation: Observation, rollout: int = 0) -> np.ndarray:
        """The (3,) move in {C} (um) to execute this cycle: the next step of the queued
        chunk, or of a new chunk when the last one's executed steps are used up."""
        queue = self._queues.setdefault(rollout, deque())
        if not queue:
            output = self.predict_action_chunk(observation, rollout)
            queue.extend(chunk_steps(output.chunk, self.executed_steps))
        return queue.popleft()

    def predict_action_chunk(self, observation: Observation, rollout: int = 0) -> ChunkOutput:
        """The chunk for one observation of rollout ``rollout``."""
        (output,) = self.predict_action_chunks([observation], [rollout])
        return output

    @abstractmethod
    def predict_action_chunks(
        self, observations: Sequence[Observation], rollouts: Sequence[int]
    ) -> list[ChunkOutput]:
        """One chunk per observation, row i for rollout ``rollouts[i]``, each row as
        ``predict_action_chunk`` would give it alone (up to floating-point order)."""
