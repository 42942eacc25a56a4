"""Needle-loop contact, loop compliance and the rollout outcome.

The loop is a compliant ring in a horizontal plane at the free end of the electrode's
polyimide cantilever. With ``d`` the needle axis' offset from the loop centre, ``s`` the
height of the rim above the needle's point and ``r(s)`` the needle's radius there, a
needle whose axis is inside the hole pushes the rim outwards by
``u = |d| + r(s) - R_hole`` when that is positive (the loop moves in the image).

``contact_model: thresholds`` (every built-in setup's, through the ``calibrated``
contact): up to ``slip_deflection_um`` the needle slides along the rim; above it the rim
sticks and is dragged down (fully at ``stick_deflection_um``); a drag beyond
``max_drag_um`` or a deflection beyond ``max_lateral_deflection_um`` bends the FME, a
push from above beyond ``max_push_um`` pushes it. The four rim limits are scaled by
``contact_tolerance``, the one parameter calibrated to the paper's operator (1.75; 1 is
the ``strict`` contact; docs/simulator.md, "Calibration").

``contact_model: mechanics`` (``loop_mechanics.py``): the rim is held on the needle by
Coulomb friction and carried down with it (drag ``w``) until the ribbon's vertical spring
force overcomes friction, ``w = K u tan(alpha + phi)``; then it slides up the needle. The
rim is solved for that quasi-static equilibrium after every 1 um of needle motion. A drag
beyond ``bend_drag_um`` bends the FME with the needle (``fme_bent``), and so does a push
from above on the ring or thread beyond it (``fme_pushed``).

Either way: an axis outside the electrode whose point is ``miss_depth_um`` below the loop
has passed beside it (unidirectional hooking cannot recover: ``missed_loop``). Success:
the axis is inside the hole and the point is ``success_depth_um`` (150 um, half the
stepped tip) below the loop's (dragged) mid-plane. Motion is sub-stepped at 1 um near the
loop so that fast moves cannot jump through the ring.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from microhook.sim.loop_mechanics import LoopMechanics
from microhook.sim.scene import Scene

SUCCESS = "success"
FME_BENT = "fme_bent"
FME_PUSHED = "fme_pushed"
MISSED = "missed_loop"
OUT_OF_VIEW = "tip_out_of_view"
TIME_LIMIT = "time_limit"


@dataclass
class ContactState:
    """The loop's current state."""

    deflection_R: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Displacement of the loop centre from rest, in {R} (um)."""
    contact: bool = False
    """Whether the needle touches the electrode."""
    rim_contact: bool = False
    """Whether the needle touches the loop's inner edge (the threading cue)."""
    drag_um: float = 0.0
    """Downward drag accumulated while the rim sticks to the needle."""
    outcome: str | None = None
    """None while running, else SUCCESS or a failure cause."""


class ContactModel:
    """Advances the contact state as the needle point moves (see the module docstring)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.cfg = scene.fme.config
        self.success_depth = scene.setup.episode.success_depth_um
        self.miss_depth = scene.setup.episode.miss_depth_um
        self.state = ContactState()
        self.mechanics = LoopMechanics.from_config(self.cfg)
        steps = {"thresholds": self._threshold_step, "mechanics": self._mechanics_step}
        if self.cfg.contact_model not in steps:
            raise ValueError(
                f"setup {scene.setup.name!r}: field 'fme.contact_model': expected one of "
                f"{sorted(steps)}, got {self.cfg.contact_model!r}"
            )
        self._step = steps[self.cfg.contact_model]

    def advance(self, start_R: np.ndarray, end_R: np.ndarray) -> ContactState:
        """Move the point from ``start_R`` to ``end_R``; returns the updated state."""
        start_R, end_R = np.asarray(start_R, float), np.asarray(end_R, float)
        if self.state.outcome is not None:
            return self.state
        top = self.scene.loop_center_R[2] - self.cfg.thickness_um / 2.0
        near = max(start_R[2], end_R[2]) > top - 5.0
        steps = max(1, int(np.ceil(np.linalg.norm(end_R - start_R)))) if near else 1
        previous = start_R
        for i in range(1, steps + 1):
            point = start_R + (end_R - start_R) * (i / steps)
            self._step(previous, point)
            previous = point
            if self.state.outcome is not None:
                break
        return self.state

    def _threshold_step(self, previous: np.ndarray, tip: np.ndarray) -> None:
        scene, cfg, state = self.scene, self.cfg, self.state
        rest = scene.loop_center_R
        xi, eta = scene.to_fme_plane(np.array(tip[0]), np.array(tip[1]))
        offset = np.array([float(xi), float(eta)])
        distance = float(np.hypot(*offset))
        top = rest[2] + state.drag_um - cfg.thickness_um / 2.0
        h = tip[2] - top
        state.contact = state.rim_contact = False
        if h <= 0.0:
            self._relax()
            return
        radius = float(scene.needle.radius_at(h))
        direction = offset / distance if distance > 1e-9 else np.array([1.0, 0.0])
        hole = scene.fme.hole_radius(direction)
        if distance < hole:
            push = distance + radius - hole
            if push > 0.0:
                state.contact = state.rim_contact = True
                lateral = scene.frame_axes.T @ (push * direction)
                k = cfg.contact_tolerance
                slip, stick_full = k * cfg.slip_deflection_um, k * cfg.stick_deflection_um
                if push > slip and tip[2] > previous[2]:
                    stick = (push - slip) / (stick_full - slip)
                    state.drag_um += min(stick, 1.0) * (tip[2] - previous[2])
                state.deflection_R = np.array([lateral[0], lateral[1], state.drag_um])
                if push > k * cfg.max_lateral_deflection_um or state.drag_um > k * cfg.max_drag_um:
                    state.outcome = FME_BENT
                    return
            else:
                self._relax()
            mid_plane = rest[2] + state.drag_um
            if tip[2] - mid_plane >= self.success_depth:
                state.outcome = SUCCESS
            return
        depth = tip[2] - (rest[2] - cfg.thickness_um / 2.0)
        self._press_or_miss(float(xi), float(eta), depth, radius, cfg.max_push_um)

    def _mechanics_step(self, previous: np.ndarray, tip: np.ndarray) -> None:
        scene, cfg, state, mech = self.scene, self.cfg, self.state, self.mechanics
        rest = scene.loop_center_R
        xi, eta = scene.to_fme_plane(np.array(tip[0]), np.array(tip[1]))
        offset = np.array([float(xi), float(eta)])
        distance = float(np.hypot(*offset))
        depth = tip[2] - (rest[2] - cfg.thickness_um / 2.0)  # below the resting top face
        pushed_rim = state.rim_contact
        state.contact = state.rim_contact = False
        direction = offset / distance if distance > 1e-9 else np.array([1.0, 0.0])
        hole = scene.fme.hole_radius(direction)
        # A rim already pushed moves with the needle: the axis stays inside the moved hole.
        if distance < hole or pushed_rim:
            # A rim in contact first moves with the needle; a released one has sprung back.
            carried = state.drag_um + (tip[2] - previous[2]) if pushed_rim else 0.0
            ratio = mech.stiffness_ratio(float(np.arctan2(abs(direction[1]), abs(direction[0]))))
            drag, push = self._rim_equilibrium(depth, carried, distance, hole, ratio)
            state.drag_um = drag
            lateral = scene.frame_axes.T @ (max(push, 0.0) * direction)
            state.deflection_R = np.array([lateral[0], lateral[1], drag])
            state.contact = state.rim_contact = push > 0.0
            if drag > mech.bend_drag_um or push > mech.lateral_limit_um:
                state.outcome = FME_BENT
                return
            if tip[2] - (rest[2] + drag) >= self.success_depth:
                state.outcome = SUCCESS
            return
        if depth <= 0.0:
            self._relax()
            return
        radius = float(scene.needle.radius_at(depth))
        self._press_or_miss(float(xi), float(eta), depth, radius, mech.bend_drag_um)

    def _press_or_miss(
        self, xi: float, eta: float, depth: float, radius: float, push_limit: float
    ) -> None:
        """The axis is outside the hole, the point ``depth`` below the resting top face:
        over the electrode the needle presses it down (pushed beyond ``push_limit``),
        beside it the point passes it (a miss ``miss_depth`` below)."""
        state = self.state
        material = float(self.scene.fme.material_sdf(np.array(xi), np.array(eta)))
        if material < radius:
            state.contact = True
            state.drag_um = 0.0
            state.deflection_R = np.array([0.0, 0.0, depth])
            if depth > push_limit:
                state.outcome = FME_PUSHED
            return
        self._relax()
        if depth > self.miss_depth:
            state.outcome = MISSED

    def _taper(self, s: float) -> float:
        """Half-angle (rad) of the needle's surface at height ``s`` above the point."""
        needle = self.scene.needle.config
        if s < needle.point_length_um:
            return float(np.arctan2(needle.tip_diameter_um / 2.0, needle.point_length_um))
        return 0.0 if s < needle.tip_length_um else np.pi / 2

    def _rim_equilibrium(
        self, depth: float, carried: float, distance: float, hole: float, ratio: float
    ) -> tuple[float, float]:
        """(drag, push) of the rim once friction and the ribbon's springs balance.

        ``carried`` is the drag if the rim stuck to the needle since the last sub-step. Too
        much drag for friction to hold and the rim slides up the needle (less drag); too
        little on a steep taper and the taper wedges it down (more drag)."""
        mech, needle = self.mechanics, self.scene.needle

        def push_at(drag: float) -> float:
            s = depth - drag
            return distance + float(needle.radius_at(s)) - hole if s > 0.0 else -1.0

        def excess(drag: float) -> tuple[float, float]:
            low, high = mech.drag_limits(push_at(drag), self._taper(depth - drag), ratio)
            return drag - high, drag - low

        carried = min(max(carried, 0.0), max(depth, 0.0))
        over, under = excess(carried)
        if over > 0.0:
            drag = self._first_root(lambda w: excess(w)[0] <= 0.0, carried, 0.0)
        elif under < 0.0:
            drag = self._first_root(lambda w: excess(w)[1] >= 0.0, carried, max(depth, 0.0))
        else:
            drag = carried
        return drag, push_at(drag)

    @staticmethod
    def _first_root(
        holds: Callable[[float], bool], start: float, stop: float, step: float = 0.5
    ) -> float:
        """The first drag from ``start`` towards ``stop`` at which ``holds`` (to 0.01 um)."""
        sign = 1.0 if stop > start else -1.0
        previous, current = start, start
        while sign * (stop - current) > 0.0:
            current = start + sign * min(abs(stop - start), abs(current - start) + step)
            if holds(current):
                low, high = previous, current
                while abs(high - low) > 0.01:
                    middle = (low + high) / 2.0
                    low, high = (low, middle) if holds(middle) else (middle, high)
                return high
            previous = current
        return stop

    def _relax(self) -> None:
        """Released, the elastic loop springs back to rest."""
        self.state.deflection_R = np.zeros(3)
        self.state.drag_um = 0.0
