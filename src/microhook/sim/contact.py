"""Needle-loop contact, loop compliance and the rollout outcome.

The loop is a compliant ring in a horizontal plane, held by the thread's cantilever.
With ``h`` the depth of the needle point below the ring's top face and ``r(h)`` the
needle radius at the ring (the widest part inside the ring's thickness):

* axis inside the hole, ``|d| + r(h) <= R_hole``: the needle passes freely;
* axis inside the hole but the needle overlaps the rim: the rim is pushed outwards by
  ``m = |d| + r(h) - R_hole`` (visible deflection). Up to ``slip_deflection_um`` the
  needle slides along the rim; above it friction makes the rim stick and the loop is
  dragged down with the needle (fully at ``stick_deflection_um``). A drag beyond
  ``max_drag_um`` or a deflection beyond ``max_lateral_deflection_um`` bends the FME;
* axis outside the hole over polyimide or support: the needle presses the electrode
  down with it; beyond ``max_push_um`` the FME is bent (a missed hook);
* axis outside the electrode: a tip ``miss_depth_um`` below the loop has passed beside
  it (unidirectional hooking cannot recover: failure).

Success: the axis is inside the hole and the point is ``success_depth_um`` (150 um,
half the stepped tip) below the loop's mid-plane. Motion is sub-stepped at 1 um so that
fast moves cannot jump through the ring.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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

    def _step(self, previous: np.ndarray, tip: np.ndarray) -> None:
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
                if push > cfg.slip_deflection_um and tip[2] > previous[2]:
                    stick = (push - cfg.slip_deflection_um) / (
                        cfg.stick_deflection_um - cfg.slip_deflection_um
                    )
                    state.drag_um += min(stick, 1.0) * (tip[2] - previous[2])
                state.deflection_R = np.array([lateral[0], lateral[1], state.drag_um])
                if push > cfg.max_lateral_deflection_um or state.drag_um > cfg.max_drag_um:
                    state.outcome = FME_BENT
                    return
            else:
                self._relax()
            mid_plane = rest[2] + state.drag_um
            if tip[2] - mid_plane >= self.success_depth:
                state.outcome = SUCCESS
            return
        depth = tip[2] - (rest[2] - cfg.thickness_um / 2.0)
        material = float(scene.fme.material_sdf(np.array(xi), np.array(eta)))
        if material < radius:
            state.contact = True
            # The electrode is pressed down with the needle point.
            state.drag_um = 0.0
            state.deflection_R = np.array([0.0, 0.0, depth])
            if depth > cfg.max_push_um:
                state.outcome = FME_PUSHED
            return
        self._relax()
        if depth > self.miss_depth:
            state.outcome = MISSED

    def _relax(self) -> None:
        """Released, the elastic loop springs back to rest."""
        self.state.deflection_R = np.zeros(3)
        self.state.drag_um = 0.0
