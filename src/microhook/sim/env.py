"""Gymnasium environment ``microhook/Hooking-v0`` and the simulated 3-axis stage.

Observation: the 384x384 RGB ROI image (uint8); with ``obs_type="pixels_agent_pos"`` a
dict ``{"pixels": image, "agent_pos": stage reading in {R}, um}`` (LeRobot's gym envs
use these names). Action: a relative needle move in um, in {C} by default
(``action_frame="C"``); with ``action_frame="R"`` actions are in {R} (threading moves
along R's Z with R's X corrections). Either way the move is converted to {R}, clipped to
``episode.max_step_um`` per {R} axis (the stage's speed limit) and executed by stages
with 1 um resolution. ``action_space`` is declared in the action frame: in {R} it is
exactly that clip; in {C}, where the limit is a tilted cube, it is the smallest box that
holds every move the stage can make (``action_bound_um``). One step is one 150 ms
control cycle; the episode is truncated after ``episode.max_cycles`` (400 in every
bundled setup, the registered ``max_episode_steps``).

``info`` holds the ground truth of the new frame (tip and loop boxes in pixels, 3D
positions in {R}, defocus and blur), the stage reading ``position_R``, the contact
state and, when the episode ends, ``outcome`` (success or the failure cause).
``reset(options={"tip_R": [x, y, z]})`` places the needle by hand.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Literal

import gymnasium
import numpy as np
from gymnasium import spaces

from microhook.sim.config import (
    NeedleConfig,
    SetupConfig,
    contact_fields,
    load_needle,
    load_setup,
)
from microhook.sim.contact import OUT_OF_VIEW, SUCCESS, TIME_LIMIT, ContactModel
from microhook.sim.geometry import Camera, rotation_camera_from_robot
from microhook.sim.render import Renderer, ground_truth
from microhook.sim.scene import Scene, sample_scene


class Stage:
    """Three linear stages along R's X, Y, Z, quantised to ``resolution_um``.

    Relative moves accumulate on a continuous target and the reading is the target
    rounded to the resolution, so repeated small moves in {C} do not drift.
    """

    def __init__(self, position_R: np.ndarray, resolution_um: float = 1.0) -> None:
        self.resolution_um = resolution_um
        self._target = np.asarray(position_R, dtype=float).copy()

    @property
    def position_R(self) -> np.ndarray:
        return np.round(self._target / self.resolution_um) * self.resolution_um

    def move(self, delta_R: np.ndarray) -> np.ndarray:
        """Move by ``delta_R`` (um) and return the new reading."""
        self._target = self._target + np.asarray(delta_R, dtype=float)
        return self.position_R


OBS_TYPES = ("pixels", "pixels_agent_pos")
Observation = np.ndarray | dict[str, np.ndarray]


def action_bound_um(setup: SetupConfig, action_frame: Literal["C", "R"]) -> np.ndarray:
    """Per-axis bound (um) of the moves in ``action_frame`` that the stage can make in one
    cycle: the smallest box that holds them.

    The stage moves at most ``episode.max_step_um`` per {R} axis, a cube in {R}. A move in
    {C} is ``R_CR @ m_R``, so C's axis i reaches ``max_step_um * sum_j |R_CR[i, j]|``: the
    full limit on X and ``max_step_um * (cos t + sin t)`` on Y and Z for the tilt t
    (163.9 um of 120 at 30 deg). In {R} the bound is the limit itself.
    """
    step = setup.episode.max_step_um
    if action_frame == "R":
        return np.full(3, step)
    R_CR = rotation_camera_from_robot(np.deg2rad(setup.optics.tilt_deg))
    return step * np.abs(R_CR).sum(axis=1)


def _as_setup(setup: str | Path | SetupConfig, contact: str | None) -> SetupConfig:
    if not isinstance(setup, SetupConfig):
        return load_setup(setup, contact)
    if contact is None:
        return setup
    return setup.replace(fme=dataclasses.replace(setup.fme, **contact_fields(contact)))


def _as_needle(needle: str | Path | NeedleConfig | None) -> NeedleConfig | None:
    if needle is None or isinstance(needle, NeedleConfig):
        return needle
    return load_needle(needle)


class HookingEnv(gymnasium.Env):
    """Needle-micro-loop hooking under the simulated monocular microscope."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 1 / 0.15}

    def __init__(
        self,
        setup: str | Path | SetupConfig = "standard",
        needle: str | Path | NeedleConfig | None = None,
        action_frame: Literal["C", "R"] = "C",
        noise: bool | None = None,
        max_cycles: int | None = None,
        render_mode: Literal["rgb_array"] | None = None,
        obs_type: Literal["pixels", "pixels_agent_pos"] = "pixels",
        images: bool = True,
        contact: str | None = None,
        paired: bool = False,
    ) -> None:
        if action_frame not in ("C", "R"):
            raise ValueError(f"action_frame: expected 'C' or 'R', got {action_frame!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type: expected one of {OBS_TYPES}, got {obs_type!r}")
        self.setup = _as_setup(setup, contact)
        self.paired = paired
        """Scenes drawn from the seed alone, the same geometry in every setup."""
        self.needle_config = _as_needle(needle)
        self.action_frame = action_frame
        self.noise = noise
        self.max_cycles = max_cycles or self.setup.episode.max_cycles
        self.render_mode = render_mode
        self.obs_type = obs_type
        self.images = images
        """False: no frame is rendered and the pixels stay black; the ground truth in
        ``info`` and the outcomes are the same (for the operator benchmark, which reads
        only the ground truth, at a fraction of the cost)."""
        n = self.setup.optics.roi_px
        pixels = spaces.Box(0, 255, (n, n, 3), dtype=np.uint8)
        if obs_type == "pixels":
            self.observation_space = pixels
        else:
            # Unbounded: the simulated stage has no travel limit.
            agent_pos = spaces.Box(-np.inf, np.inf, (3,), dtype=np.float64)
            self.observation_space = spaces.Dict({"pixels": pixels, "agent_pos": agent_pos})
        bound = action_bound_um(self.setup, action_frame).astype(np.float32)
        self.action_space = spaces.Box(-bound, bound, dtype=np.float32)
        self.scene: Scene | None = None
        self._image: np.ndarray | None = None

    # --- gymnasium API -------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Observation, dict[str, Any]]:
        super().reset(seed=seed)
        scene_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31))
        self.scene = sample_scene(self.setup, scene_seed, self.needle_config, self.paired)
        self.renderer = Renderer(self.scene, noise=self.noise) if self.images else None
        self.contact = ContactModel(self.scene)
        tip = self.scene.tip_start_R
        if options and "tip_R" in options:
            tip = np.asarray(options["tip_R"], dtype=float)
            if tip.shape != (3,) or not np.isfinite(tip).all():
                raise ValueError(f"options['tip_R']: expected 3 finite numbers (um), got {tip}")
        self.stage = Stage(tip)
        self.cycle = 0
        self._image = self._render(np.zeros(3))
        return self._observation(), self._info(None)

    def step(self, action: np.ndarray) -> tuple[Observation, float, bool, bool, dict[str, Any]]:
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=float)
        if action.shape != (3,) or not np.isfinite(action).all():
            raise ValueError(f"action: expected 3 finite numbers (um), got {action}")
        delta_R = self.camera.to_robot(action) if self.action_frame == "C" else action
        # The limit is the stage's, so it holds per {R} axis whatever the action frame.
        step = self.setup.episode.max_step_um
        delta_R = np.clip(delta_R, -step, step)
        before = self.stage.position_R
        after = self.stage.move(delta_R)
        state = self.contact.advance(before, after)
        self.cycle += 1
        outcome = state.outcome
        if outcome is None and not self.camera.in_view(after):
            outcome = OUT_OF_VIEW
        terminated = outcome is not None
        truncated = not terminated and self.cycle >= self.max_cycles
        if truncated:
            outcome = TIME_LIMIT
        self._image = self._render(state.deflection_R)
        reward = 1.0 if outcome == SUCCESS else 0.0
        return self._observation(), reward, terminated, truncated, self._info(outcome)

    def render(self) -> np.ndarray | None:
        """The current frame with ``render_mode="rgb_array"``; None (and a warning) without."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "HookingEnv.render() without a render mode: "
                'make the env with render_mode="rgb_array" to get frames'
            )
            return None
        return self._image

    # --- helpers -------------------------------------------------------------------------

    @property
    def camera(self) -> Camera:
        return self.scene.camera

    @property
    def R_CR(self) -> np.ndarray:
        return self.scene.camera.R_CR

    def _render(self, deflection_R: np.ndarray) -> np.ndarray:
        if self.renderer is None:
            n = self.setup.optics.roi_px
            return np.zeros((n, n, 3), dtype=np.uint8)
        return self.renderer.render(self.stage.position_R, deflection_R, self.cycle)

    def _observation(self) -> Observation:
        if self.obs_type == "pixels":
            return self._image
        return {"pixels": self._image, "agent_pos": self.stage.position_R.copy()}

    def _info(self, outcome: str | None) -> dict[str, Any]:
        state = self.contact.state
        truth = ground_truth(self.scene, self.stage.position_R, state.deflection_R)
        return {
            **truth.as_dict(),
            "position_R": self.stage.position_R.copy(),
            "cycle": self.cycle,
            "time_s": self.cycle * self.setup.episode.control_period_s,
            "contact": state.contact,
            "rim_contact": state.rim_contact,
            "deflection_R": state.deflection_R.copy(),
            "outcome": outcome,
            "seed": self.scene.seed,
            "scene_entropy": self.scene.entropy,
        }
