"""Scripted expert: the paper's four-stage unidirectional strategy played like a person.

The expert sees what an operator sees, not the simulator's state: its estimate of the
tip's image position is noisier the more the tip is defocused (noise correlated from
cycle to cycle, as a person's misjudgement is), it judges the tip's defocus from how
blurred the tip looks (so within the depth of field, where the blur hardly changes, it
cannot tell 40 um from 90 um), it reacts to what it saw ``reaction_delay_cycles`` ago,
and it presses keys with fixed increments, sometimes one increment too many, corrected
afterwards.

Stages (paper Fig. 2c): 1 coarse alignment in C's XY while the tip is blurred; 2
approach along C's Z keeping the alignment; 3 fine alignment in small steps and advance
along C's Z until the loop is seen to deflect (the tip touches its inner edge); 4
threading along R's Z with small R's X corrections, the threading flag set from the
first threading command on. Depth never decreases: no palpation.

``ScriptedExpert`` plays one episode from the env's info; ``ExpertController`` is the same
expert behind the closed-loop ``microhook.control.Controller`` interface (one command per
cycle), as the reference the policies are evaluated against.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from microhook.control import ChunkOutput, Controller, Observation
from microhook.sim.config import OpticsConfig, load_setup
from microhook.sim.geometry import rotation_camera_from_robot
from microhook.sim.optics import diffraction_sigma_um, psf_sigma_um

COARSE, APPROACH, FINE, THREADING = 1, 2, 3, 4


@dataclass(frozen=True)
class ExpertConfig:
    """Key increments (um) and the perception model of the scripted expert."""

    coarse_step_um: float = 40.0
    """In-plane key step while far from alignment (more than 60 um off)."""
    medium_step_um: float = 10.0
    """In-plane key step between 12 and 60 um off."""
    fine_step_um: float = 2.0
    """In-plane key step for fine alignment."""
    depth_steps_um: tuple[float, float, float] = (100.0, 50.0, 15.0)
    """C's Z steps while the judged defocus is over 800 um, over 300 um, and below."""
    contact_step_um: float = 2.0
    """C's Z step in stage 3, until the rim is touched."""
    thread_step_um: float = 8.0
    """R's Z step while threading."""
    thread_correction_um: float = 1.0
    """R's X correction step while threading."""
    coarse_tolerance_um: float = 25.0
    """Stage 1 ends when the judged in-plane error is below this."""
    approach_tolerance_um: float = 8.0
    """Stage 2 corrects the alignment when the error exceeds this."""
    fine_tolerance_um: float = 4.0
    """Stage 3 corrects the alignment beyond this error while it advances."""
    thread_tolerance_um: float = 3.0
    """Threading corrects R's X beyond this error."""
    fine_defocus_um: float = 60.0
    """Judged defocus below which stage 3 starts."""
    aim_offset_um: float = 0.0
    """Aim point relative to the loop centre along the image's v (negative: the near rim),
    so that the approach along C's Z enters the loop well before it meets the far rim."""
    aim_spread_um: float = 0.0
    """Half-width of the per-episode spread of the aim point along v around
    ``aim_offset_um`` (uniform): where in the loop a person aims varies from take to take,
    and with it the depth at which the tip meets the far rim."""
    reaction_delay_cycles: int = 2
    """Cycles between seeing and acting (150 ms each): a person's 300 ms. After an
    in-plane key press the operator waits until the press could show in what they see
    (this many cycles) before pressing that axis again, so the lag does not make them
    overshoot."""
    switch_lag_cycles: int = 0
    """Extra cycles between seeing the contact and switching to threading, the alignment
    unchanged (0: a person's switch; ``microhook bench contact`` measures the contact's
    switch window with it)."""
    position_noise_px: float = 0.4
    """Tip localisation error (std) when in focus."""
    blur_noise_gain: float = 0.3
    """Extra localisation error per pixel of blur sigma."""
    loop_noise_px: float = 0.3
    """Loop localisation error (in focus)."""
    noise_correlation: float = 0.7
    """Cycle-to-cycle correlation of the localisation errors."""
    blur_judgement_error: float = 0.1
    """Relative error (std) of the judged blur width of the tip, from which the operator
    judges its defocus (``judged_defocus_um``). People tell blur widths apart to about
    10-20 %; near focus the PSF is diffraction-limited, so a 10 % error there makes a
    tip in focus read anywhere from 0 to 70 um."""
    overshoot_probability: float = 0.12
    """Chance that an in-plane key is pressed once too often."""
    contact_cue: str = "image"
    """How the contact is seen. ``image`` (a person's): the loop has moved
    ``contact_cue_px`` in the image; ``state``: the loop's true deflection exceeds
    ``deflection_cue_um`` (read from the simulator: a privileged cue, about 0.4 px, which
    the image barely shows)."""
    deflection_cue_um: float = 1.0
    """``state`` cue: loop deflection (um, any direction) at which the contact is seen."""
    contact_cue_px: float = 2.0
    """``image`` cue: the loop's shift in the image (pixels) that is seen; a person
    notices about 2 px of motion of a sharp edge."""
    slip_probability: float = 0.1
    """Chance per cycle, while approaching and in fine alignment, that an unwanted
    in-plane key is pressed (a slip of the finger or a misread axis); the operator sees
    the resulting misalignment later and corrects it, as people do. Without slips the
    demonstrations hold the tip within a few um of the loop's axis all the way in, and a
    policy never sees how to recover from a larger in-plane error near focus."""
    slip_steps: tuple[int, int] = (1, 2)
    """Range of presses of one slip: medium steps while approaching, fine steps in fine
    alignment. A slipped finger presses once and a misread axis gets the presses meant for
    the other one, which are one or two (``overshoot_probability``)."""

    def __post_init__(self) -> None:
        if self.contact_cue not in ("state", "image"):
            raise ValueError(
                f"ExpertConfig field 'contact_cue': expected 'state' or 'image', "
                f"got {self.contact_cue!r}"
            )
        if self.switch_lag_cycles < 0 or self.reaction_delay_cycles < 0:
            raise ValueError(
                "ExpertConfig fields 'reaction_delay_cycles' and 'switch_lag_cycles': "
                f"expected cycles >= 0, got {self.reaction_delay_cycles!r} and "
                f"{self.switch_lag_cycles!r}"
            )
        if not self.aim_spread_um >= 0.0:
            raise ValueError(
                f"ExpertConfig field 'aim_spread_um': expected a half-width >= 0 um, "
                f"got {self.aim_spread_um!r}"
            )


def judged_defocus_um(defocus_um: float, optics: OpticsConfig, blur_error: float) -> float:
    """The |defocus| an operator reads off the tip's blur when they misjudge its width by
    the relative ``blur_error``: the PSF model inverted (a blur no wider than the
    in-focus spot reads as 0)."""
    seen = float(psf_sigma_um(defocus_um, optics)) * (1.0 + blur_error)
    excess = max(seen**2 - diffraction_sigma_um(optics) ** 2, 0.0)
    return 2.0 * float(np.sqrt(excess)) / optics.numerical_aperture


@dataclass(frozen=True)
class Command:
    """One control cycle's command."""

    delta: np.ndarray
    """Relative move (um) in ``frame``."""
    frame: str
    """"C" or "R"."""
    threading: bool
    """Threading flag b_t of this cycle."""
    stage: int
    """Stage 1-4 of the strategy."""


class ScriptedExpert:
    """Plays one episode; call ``act(info)`` once per cycle with the env's info dict."""

    def __init__(
        self, config: ExpertConfig, R_CR: np.ndarray, optics: Any, seed: int | Sequence[int]
    ) -> None:
        self.config = config
        self.R_CR = np.asarray(R_CR)
        self.optics = optics
        self.rng = np.random.default_rng(seed)
        self.stage = COARSE
        self.threading = False
        self._seen: deque[dict[str, Any]] = deque(maxlen=config.reaction_delay_cycles + 1)
        self._tip_noise = np.zeros(2)
        self._loop_noise = np.zeros(2)
        self.last_seen: dict[str, Any] = {}
        """The (delayed) perception the last command was based on."""
        self._cycle = 0
        self._pressed_at = np.full(2, -np.inf)
        """Cycle of the last intended key press on X (C's and R's are the same) and C's Y."""
        self._cue_cycle: int | None = None
        """Cycle at which the contact was seen."""
        self._loop_at_rest: np.ndarray | None = None
        """The loop's image position (C's XY, um) as seen when fine alignment began: the
        loop stands still until touched, so the operator aligns to where it rests and does
        not chase it once the needle pushes it."""
        self.aim_v_um = config.aim_offset_um
        """This episode's aim point along v relative to the loop centre."""
        if config.aim_spread_um > 0.0:
            # Drawn only with a spread, so takes without one replay bit for bit.
            self.aim_v_um += self.rng.uniform(-config.aim_spread_um, config.aim_spread_um)

    def _perceive(self, info: dict[str, Any]) -> dict[str, Any]:
        """What the operator reads off the current image."""
        c = self.config
        px = self.optics.um_per_px
        blur_px = float(psf_sigma_um(info["tip_defocus_um"], self.optics)) / px
        rho = c.noise_correlation
        innovation = np.sqrt(1.0 - rho**2)
        tip_std = (c.position_noise_px + c.blur_noise_gain * blur_px) * px
        self._tip_noise = rho * self._tip_noise + innovation * self.rng.normal(0, tip_std, 2)
        loop_std = c.loop_noise_px * px
        self._loop_noise = rho * self._loop_noise + innovation * self.rng.normal(0, loop_std, 2)
        tip_xy = (self.R_CR @ info["tip_R"])[:2] + self._tip_noise
        loop_xy = (self.R_CR @ info["loop_R"])[:2] + self._loop_noise
        defocus = judged_defocus_um(
            info["tip_defocus_um"], self.optics, c.blur_judgement_error * self.rng.normal()
        )
        return {
            "tip_xy": tip_xy,
            "loop_xy": loop_xy,
            "defocus": defocus,
            "deflected": self._sees_contact(info["deflection_R"]),
        }

    def _sees_contact(self, deflection_R: np.ndarray) -> bool:
        c = self.config
        if c.contact_cue == "image":
            return self.loop_shift_px(deflection_R) >= c.contact_cue_px
        return float(np.linalg.norm(deflection_R)) > c.deflection_cue_um

    def loop_shift_px(self, deflection_R: np.ndarray) -> float:
        """How far the loop has moved in the image (pixels): its deflection seen through
        the telecentric lens, the shift the renderer gives the electrode."""
        shift_C = self.R_CR @ np.asarray(deflection_R, dtype=float)
        return float(np.hypot(shift_C[0], shift_C[1])) / self.optics.um_per_px

    def _waiting(self, axis: int) -> bool:
        """Whether a press on ``axis`` is too recent to show in what is seen now."""
        return self._cycle - self._pressed_at[axis] <= self.config.reaction_delay_cycles

    def _key_steps(
        self, error: np.ndarray, tolerance: float, fine_only: bool = False
    ) -> np.ndarray:
        """In-plane key presses for each axis: fixed increments, sometimes one too many,
        none on an axis whose last press cannot be seen yet."""
        c = self.config
        move = np.zeros(2)
        for axis in range(2):
            e = error[axis]
            if abs(e) <= tolerance or self._waiting(axis):
                continue
            self._pressed_at[axis] = self._cycle
            if fine_only or abs(e) <= 12.0:
                step = c.fine_step_um
            elif abs(e) <= 60.0:
                step = c.medium_step_um
            else:
                step = c.coarse_step_um
            presses = 1
            if self.rng.random() < c.overshoot_probability:
                presses += 1
            move[axis] = np.sign(e) * step * presses
        return move

    def act(self, info: dict[str, Any]) -> Command:
        """The command for this cycle, from what was seen ``reaction_delay`` cycles ago."""
        self._seen.append(self._perceive(info))
        seen = self.last_seen = self._seen[0]
        command = self._command(seen)
        self._cycle += 1
        return command

    def _command(self, seen: dict[str, Any]) -> Command:
        c = self.config
        loop = seen["loop_xy"] if self._loop_at_rest is None else self._loop_at_rest
        seen["error_xy"] = loop + np.array([0.0, self.aim_v_um]) - seen["tip_xy"]
        if self.stage == FINE and seen["deflected"] and self._cue_cycle is None:
            self._cue_cycle = self._cycle
        switch = (
            self._cue_cycle is not None and self._cycle >= self._cue_cycle + c.switch_lag_cycles
        )
        if self.stage == THREADING or switch:
            self.stage = THREADING
            self.threading = True
            error_x = seen["error_xy"][0]
            correction = 0.0
            if abs(error_x) > c.thread_tolerance_um and not self._waiting(0):
                correction = np.sign(error_x) * c.thread_correction_um
                self._pressed_at[0] = self._cycle
            delta = np.array([correction, 0.0, c.thread_step_um])
            return Command(delta, "R", True, THREADING)
        error = seen["error_xy"]
        if self.stage == COARSE:
            if np.linalg.norm(error) > c.coarse_tolerance_um:
                return self._in_plane(self._key_steps(error, c.coarse_tolerance_um / 2), COARSE)
            self.stage = APPROACH
        if self.stage == APPROACH:
            if seen["defocus"] > c.fine_defocus_um:
                # Depth keys and alignment keys are pressed together while approaching.
                fix = self._key_steps(error, c.approach_tolerance_um)
                far, mid, near = c.depth_steps_um
                defocus = seen["defocus"]
                dz = far if defocus > 800.0 else mid if defocus > 300.0 else near
                fix = fix + self._slip(c.medium_step_um)
                return Command(np.array([fix[0], fix[1], dz]), "C", False, APPROACH)
            self.stage = FINE
            self._loop_at_rest = seen["loop_xy"]
        # Fine alignment and the advance go together: small corrections while creeping in,
        # but no advance onto the loop's plane while the tip is visibly off its axis.
        fix = self._key_steps(error, c.fine_tolerance_um)
        fix = fix + self._slip(c.fine_step_um)
        dz = c.contact_step_um if np.abs(error).max() <= c.approach_tolerance_um else 0.0
        return Command(np.array([fix[0], fix[1], dz]), "C", False, FINE)

    def _slip(self, step: float) -> np.ndarray:
        """An unwanted in-plane key press on a random axis and side (usually none)."""
        c = self.config
        move = np.zeros(2)
        if self.rng.random() < c.slip_probability:
            presses = self.rng.integers(c.slip_steps[0], c.slip_steps[1] + 1)
            move[self.rng.integers(2)] = self.rng.choice([-1.0, 1.0]) * step * presses
        return move

    @staticmethod
    def _in_plane(move: np.ndarray, stage: int) -> Command:
        return Command(np.array([move[0], move[1], 0.0]), "C", False, stage)


EXPERT_EXECUTED_STEPS = 1
"""The scripted expert reacts every cycle, whatever the policies' call period."""


class ExpertController(Controller):
    """The scripted expert as a controller: a one-step chunk per cycle from the
    observation's ``info`` (the simulator's ground truth, through the expert's perception
    model). Each rollout gets a fresh expert whose operator noise is seeded with the
    rollout's scene stream (as in collection), so a rollout's result does not depend on
    which worker ran it or what it ran before."""

    def __init__(self, config: ExpertConfig | None = None) -> None:
        super().__init__(EXPERT_EXECUTED_STEPS)
        self.config = config or ExpertConfig()
        self.optics = load_setup("standard").optics
        self.R_CR = rotation_camera_from_robot(np.deg2rad(self.optics.tilt_deg))
        self.experts: dict[int, ScriptedExpert] = {}

    def start(self, rollout: int) -> None:
        # The expert is made on the rollout's first frame, whose info names the scene stream.
        self.experts.pop(rollout, None)

    def predict_action_chunks(
        self, observations: Sequence[Observation], rollouts: Sequence[int]
    ) -> list[ChunkOutput]:
        outputs = []
        for observation, rollout in zip(observations, rollouts, strict=True):
            if "info" not in observation:
                raise ValueError("observation: the expert needs 'info' (the simulator's)")
            if rollout not in self.experts:
                seed = observation["info"]["scene_entropy"]
                self.experts[rollout] = ScriptedExpert(self.config, self.R_CR, self.optics, seed)
            command = self.experts[rollout].act(observation["info"])
            delta = command.delta if command.frame == "C" else self.R_CR @ command.delta
            outputs.append(ChunkOutput(np.asarray(delta, dtype=float)[None]))
        return outputs
