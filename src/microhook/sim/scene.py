"""Scene sampling: a setup plus a seed fully determines where everything starts.

The loop lies in the focal plane (the microscope is focused on it at the start of every
rollout) at an image position drawn from the setup's loop region. The needle tip starts
500-2000 um above the loop (R's -Z), inside the field of view and outside the depth of
field. All randomness of a scene comes from one stream, ``scene_entropy``: the seed with
the setup's name, so that setups draw independent scenes from the same seed; a paired
scene uses the seed alone, so that every setup shows the same geometry under its own look.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from microhook.sim.config import NeedleConfig, SetupConfig
from microhook.sim.geometry import Camera
from microhook.sim.optics import depth_of_field_um
from microhook.sim.shapes import FMEShape, NeedleShape


@dataclass(frozen=True)
class Scene:
    """Everything fixed for one rollout."""

    setup: SetupConfig
    seed: int
    camera: Camera
    needle: NeedleShape
    fme: FMEShape
    loop_center_R: np.ndarray
    """Rest position of the loop centre (mid-plane of the ring) in {R}, um."""
    holder_angle_rad: float
    """Direction of the thread (loop -> support) in R's XY plane, from R's +X."""
    tip_start_R: np.ndarray
    """Initial needle tip position in {R}, um (integer: the stage has 1 um steps)."""
    texture_seed: int
    """Seed of the static textures (background, polyimide, illumination)."""
    entropy: tuple[int, ...]
    """The scene's random stream (``scene_entropy``); the scripted expert's noise is drawn
    from it too."""

    @property
    def frame_axes(self) -> np.ndarray:
        """(2, 2): rows are the FME's xi and eta axes in R's XY plane."""
        c, s = np.cos(self.holder_angle_rad), np.sin(self.holder_angle_rad)
        return np.array([[c, s], [-s, c]])

    def to_fme_plane(self, x_R: np.ndarray, y_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """FME plane coordinates (xi, eta) of R's X, Y (um)."""
        dx, dy = x_R - self.loop_center_R[0], y_R - self.loop_center_R[1]
        axes = self.frame_axes
        return axes[0, 0] * dx + axes[0, 1] * dy, axes[1, 0] * dx + axes[1, 1] * dy


def _loop_image_position(setup: SetupConfig, seed: int, rng: np.random.Generator) -> np.ndarray:
    region = setup.loop_region
    if region.mode == "blocks":
        if not region.blocks_um:
            raise ValueError(f"setup {setup.name!r}: field 'loop_region.blocks_um' is empty")
        x0, y0, x1, y1 = region.blocks_um[seed % len(region.blocks_um)]
        return np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
    centre = np.asarray(region.center_um)
    half = np.asarray(region.half_extent_um)
    return centre + rng.uniform(-half, half)


def scene_entropy(setup_name: str, seed: int, paired: bool = False) -> tuple[int, ...]:
    """The random stream of a scene: the seed and a CRC-32 of the setup's name (paired:
    the seed alone, the same draws in every setup)."""
    return (int(seed),) if paired else (int(seed), zlib.crc32(setup_name.encode()))


def sample_scene(
    setup: SetupConfig, seed: int, needle: NeedleConfig | None = None, paired: bool = False
) -> Scene:
    """Draw the scene of ``setup`` for ``seed`` (``needle`` overrides the setup's;
    ``paired``: the draws of the seed alone, shared by every setup)."""
    entropy = scene_entropy(setup.name, seed, paired)
    rng = np.random.default_rng(entropy)
    needle_config = needle or setup.needle
    optics = setup.optics
    fme = setup.fme
    half_fov = optics.roi_px * optics.um_per_px / 2.0

    loop_xy_C = _loop_image_position(setup, seed, rng)
    # Loop centre in the plane C-Z = 0; focus on it (plus an optional focus error).
    camera = Camera.from_config(optics, z_focus=optics.focus_offset_um)
    loop_center = camera.point_on_ray_at_depth(loop_xy_C[0], loop_xy_C[1], 0.0)
    holder = np.deg2rad(fme.holder_angle_deg + rng.uniform(-1, 1) * fme.holder_angle_jitter_deg)
    curvature_sign = float(rng.choice([-1.0, 1.0]))

    half_dof = depth_of_field_um(optics) / 2.0
    margin = setup.start.fov_margin_um
    for _ in range(1000):
        height = rng.uniform(setup.start.height_min_um, setup.start.height_max_um)
        tip_xy = rng.uniform(-half_fov + margin, half_fov - margin, size=2)
        tip = np.round(camera.point_on_ray_at_height(tip_xy[0], tip_xy[1], loop_center[2] - height))
        if abs(float(camera.defocus(tip))) > half_dof and camera.in_view(
            tip, margin / optics.um_per_px
        ):
            break
    else:  # pragma: no cover - only for setups whose start region cannot be satisfied
        raise ValueError(
            f"setup {setup.name!r}: field 'start': no tip start outside the depth of field "
            "was found inside the field of view"
        )
    return Scene(
        setup=setup,
        seed=int(seed),
        camera=camera,
        needle=NeedleShape(needle_config),
        fme=FMEShape(fme, curvature_sign),
        loop_center_R=loop_center,
        holder_angle_rad=float(holder),
        tip_start_R=tip,
        texture_seed=int(rng.integers(2**31)),
        entropy=entropy,
    )
