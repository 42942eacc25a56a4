"""Frames {R} and {C} and the telecentric camera.

{R}: stage axes, Z vertically down. {C}: X equals R's X, Z is the optical axis (into the
scene), tilted by ``tilt`` from R's Z about R's X. ``R_CR @ v_R = v_C``. The telecentric
lens projects orthographically along C's Z: ``u = roi/2 + x_C / um_per_px``,
``v = roi/2 + y_C / um_per_px``, so a pixel (row i, column j) covers
``u in [j, j+1)``, ``v in [i, i+1)``. The frames share their origin, which projects onto
the ROI centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microhook.sim.config import OpticsConfig


def rotation_camera_from_robot(tilt_rad: float) -> np.ndarray:
    """``R_CR``: rotation about R's X that tilts C's Z by ``tilt_rad`` from R's Z."""
    c, s = np.cos(tilt_rad), np.sin(tilt_rad)
    # Rows are C's axes expressed in {R}: x_C = x_R, y_C = (0, c, -s), z_C = (0, s, c).
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class Camera:
    """The ROI camera: orthographic projection and the focal plane."""

    R_CR: np.ndarray
    um_per_px: float
    roi_px: int
    z_focus: float
    """Focal plane, as a C's Z coordinate (um)."""

    @classmethod
    def from_config(cls, optics: OpticsConfig, z_focus: float) -> Camera:
        return cls(
            R_CR=rotation_camera_from_robot(np.deg2rad(optics.tilt_deg)),
            um_per_px=optics.um_per_px,
            roi_px=optics.roi_px,
            z_focus=z_focus,
        )

    @property
    def tilt_rad(self) -> float:
        return float(np.arctan2(self.R_CR[2, 1], self.R_CR[2, 2]))

    def to_camera(self, p_R: np.ndarray) -> np.ndarray:
        """Points or vectors from {R} to {C} (last axis of length 3)."""
        return np.asarray(p_R, dtype=float) @ self.R_CR.T

    def to_robot(self, p_C: np.ndarray) -> np.ndarray:
        """Points or vectors from {C} to {R}."""
        return np.asarray(p_C, dtype=float) @ self.R_CR

    def project(self, p_R: np.ndarray) -> np.ndarray:
        """(u, v, depth) of points in {R}: pixel coordinates and C's Z in um."""
        p_C = self.to_camera(p_R)
        half = self.roi_px / 2.0
        uv = half + p_C[..., :2] / self.um_per_px
        return np.concatenate([uv, p_C[..., 2:3]], axis=-1)

    def defocus(self, p_R: np.ndarray) -> np.ndarray:
        """Signed distance from the focal plane along C's Z (um), + = deeper."""
        return self.to_camera(p_R)[..., 2] - self.z_focus

    def pixel_to_camera_xy(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """C's X and Y (um) of pixel coordinates."""
        half = self.roi_px / 2.0
        return (np.asarray(u) - half) * self.um_per_px, (np.asarray(v) - half) * self.um_per_px

    def point_on_ray_at_height(self, x_C: float, y_C: float, z_R: float) -> np.ndarray:
        """The point in {R} that images at (x_C, y_C) and lies at height ``z_R``."""
        # z_R = R_CR[:, 2] . p_C, solved for z_C.
        col = self.R_CR[:, 2]
        z_C = (z_R - col[0] * x_C - col[1] * y_C) / col[2]
        return self.to_robot(np.array([x_C, y_C, z_C]))

    def point_on_ray_at_depth(self, x_C: float, y_C: float, z_C: float) -> np.ndarray:
        """The point in {R} with camera coordinates (x_C, y_C, z_C)."""
        return self.to_robot(np.array([x_C, y_C, z_C]))

    def in_view(self, p_R: np.ndarray, margin_px: float = 0.0) -> bool:
        u, v, _ = self.project(p_R)
        lo, hi = margin_px, self.roi_px - margin_px
        return bool(lo <= u <= hi and lo <= v <= hi)
