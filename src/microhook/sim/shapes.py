"""Shapes of the needle and of the electrode, shared by the renderer and the contact model.

Both are signed distance functions (negative inside, um). The electrode (FME) lies in a
horizontal plane and is described in its own plane coordinates: xi along the thread,
from the loop centre towards the cantilever support, and eta across it. The needle is a
body of revolution about a vertical axis: a conical point, the stepped tip, the body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microhook.sim.config import FMEConfig, NeedleConfig


def ellipse_sdf(x: np.ndarray, y: np.ndarray, a: float, b: float) -> np.ndarray:
    """First-order signed distance to an axis-aligned ellipse with semi-axes a, b."""
    k = np.sqrt((x / a) ** 2 + (y / b) ** 2)
    grad = np.sqrt((x / a**2) ** 2 + (y / b**2) ** 2)
    # k / grad is exact for a circle and tends to min(a, b)-scaled distance at the centre.
    return np.where(grad > 1e-9, (k - 1.0) * k / np.maximum(grad, 1e-9), -min(a, b))


@dataclass(frozen=True)
class NeedleShape:
    """Radius profile of the stepped needle, measured from its point upwards."""

    config: NeedleConfig

    @property
    def tip_radius(self) -> float:
        return self.config.tip_diameter_um / 2.0

    @property
    def body_radius(self) -> float:
        return self.config.body_diameter_um / 2.0

    def radius_at(self, s: np.ndarray | float) -> np.ndarray:
        """Radius (um) at distance ``s`` above the point (0 outside the needle)."""
        c = self.config
        s = np.asarray(s, dtype=float)
        cone = self.tip_radius * np.clip(s / c.point_length_um, 0.0, 1.0)
        radius = np.where(s >= c.tip_length_um, self.body_radius, cone)
        return np.where(s < 0, 0.0, radius)


@dataclass(frozen=True)
class FMEShape:
    """Plane shape of the flexible microelectrode: loop ring, thread, traces, support."""

    config: FMEConfig
    curvature_sign: float = 1.0

    @property
    def inner_axes(self) -> tuple[float, float]:
        r = self.config.loop_inner_diameter_um / 2.0
        return r, r * self.config.loop_aspect

    @property
    def outer_axes(self) -> tuple[float, float]:
        r = self.config.loop_outer_diameter_um / 2.0
        return r, r * self.config.loop_aspect

    @property
    def curvature(self) -> float:
        return self.curvature_sign * self.config.thread_curvature_per_mm / 1000.0

    def centreline(self, xi: np.ndarray) -> np.ndarray:
        """Lateral offset of the thread's centre line (a gentle in-plane bend)."""
        return 0.5 * self.curvature * np.maximum(xi, 0.0) ** 2

    def hole_sdf(self, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Signed distance to the loop's hole (negative inside the hole)."""
        return ellipse_sdf(xi, eta, *self.inner_axes)

    def hole_radius(self, direction: np.ndarray) -> float:
        """Radius of the hole along a unit plane direction (xi, eta)."""
        a, b = self.inner_axes
        cx, cy = float(direction[0]), float(direction[1])
        return a * b / float(np.hypot(b * cx, a * cy))

    def body_sdf(self, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Signed distance to the polyimide (ring and thread, with the hole cut out)."""
        c = self.config
        ring = ellipse_sdf(xi, eta, *self.outer_axes)
        # Width blends from the neck at the loop to the full thread over 150 um.
        blend = np.clip((xi - 0.5 * c.loop_outer_diameter_um) / 150.0, 0.0, 1.0)
        width = c.neck_width_um + (c.thread_width_um - c.neck_width_um) * blend * blend * (
            3 - 2 * blend
        )
        thread = np.maximum(np.abs(eta - self.centreline(xi)) - width / 2.0, -xi)
        return np.maximum(np.minimum(ring, thread), -self.hole_sdf(xi, eta))

    def support_sdf(self, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Signed distance to the cantilever support that holds the thread."""
        c = self.config
        offset = self.centreline(np.asarray(c.free_length_um))
        return np.maximum(c.free_length_um - xi, np.abs(eta - offset) - c.support_width_um / 2.0)

    def trace_sdf(self, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Signed distance to the metal traces along the thread (+inf if there are none)."""
        c = self.config
        if c.trace_count == 0:
            return np.full(np.shape(xi), np.inf)
        spacing = min(c.thread_width_um / (c.trace_count + 1), 4.0 * c.trace_width_um)
        offsets = (np.arange(c.trace_count) - (c.trace_count - 1) / 2.0) * spacing
        across = eta - self.centreline(xi)
        lines = np.min(np.abs(across[..., None] - offsets), axis=-1) - c.trace_width_um / 2.0
        start = 0.5 * c.loop_outer_diameter_um + 40.0
        return np.maximum(lines, start - xi)

    def material_sdf(self, xi: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Signed distance to anything solid of the electrode assembly."""
        return np.minimum(self.body_sdf(xi, eta), self.support_sdf(xi, eta))

    def deflection_weight(self, xi: np.ndarray) -> np.ndarray:
        """How much of the loop's deflection a thread point follows (cantilever: 0)."""
        c = self.config
        r_out = 0.5 * c.loop_outer_diameter_um
        free = np.clip((xi - r_out) / max(c.free_length_um - r_out, 1.0), 0.0, 1.0)
        return (1.0 - free) ** 2
