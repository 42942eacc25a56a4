"""Brightfield image formation: rasterise, defocus per depth, composite, expose.

Each object (background sheet, electrode, needle) is rasterised on a canvas slightly
larger than the ROI as an anti-aliased absorbance map (coverage from its signed distance,
so a 1 um move changes the image) with a per-pixel defocus. ``DefocusBlur`` blurs it by
each pixel's own depth. Transmitted light multiplies through the objects:
``I = lamp * (1 - A_background) * (1 - A_fme) * (1 - A_needle)``, then the sensor adds
shot and read noise and quantises to 8 bits. Static layers are rendered once per scene;
the electrode is re-rendered only where the needle deflects it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from microhook.sim.optics import DefocusBlur, expose, illumination_field, psf_sigma_um
from microhook.sim.scene import Scene
from microhook.sim.shapes import ellipse_sdf

CANVAS_MARGIN_PX = 32
GOLD_TINT = np.array([0.55, 0.75, 0.95], dtype=np.float32)
SUPPORT_TINT = np.array([0.92, 0.92, 0.95], dtype=np.float32)


def coverage_from_sdf(sdf_px: np.ndarray) -> np.ndarray:
    """Pixel coverage of a shape from its signed distance in pixels (a 1-px box filter)."""
    return np.clip(0.5 - sdf_px, 0.0, 1.0).astype(np.float32)


def sdf_to_pixels(sdf: np.ndarray) -> np.ndarray:
    """Rescale a field whose zero set is a shape boundary into pixels, by its gradient.

    Works for any smooth field sampled on the pixel grid (plane SDFs seen under
    foreshortening, approximate SDFs), since only its values near zero matter.
    """
    gy, gx = np.gradient(sdf)
    return sdf / np.maximum(np.hypot(gx, gy), 1e-3)


@dataclass(frozen=True)
class GroundTruth:
    """Per-frame ground truth (pixel boxes are (u0, v0, u1, v1) in ROI pixels)."""

    tip_R: np.ndarray
    loop_R: np.ndarray
    tip_box: np.ndarray
    loop_box: np.ndarray
    tip_defocus_um: float
    loop_defocus_um: float
    tip_blur_sigma_um: float
    loop_blur_sigma_um: float

    def as_dict(self) -> dict[str, object]:
        return {
            "tip_R": self.tip_R.copy(),
            "loop_R": self.loop_R.copy(),
            "tip_box": self.tip_box.copy(),
            "loop_box": self.loop_box.copy(),
            "tip_defocus_um": self.tip_defocus_um,
            "loop_defocus_um": self.loop_defocus_um,
            "tip_blur_sigma_um": self.tip_blur_sigma_um,
            "loop_blur_sigma_um": self.loop_blur_sigma_um,
        }


def ground_truth(scene: Scene, tip_R: np.ndarray, deflection_R: np.ndarray) -> GroundTruth:
    """Boxes, 3D positions and defocus of the stepped tip and the (deflected) loop."""
    cam = scene.camera
    px = cam.um_per_px
    u, v, _ = cam.project(tip_R)
    needle = scene.needle
    tip_rise_px = needle.config.tip_length_um * np.sin(cam.tilt_rad) / px
    r_tip = needle.tip_radius / px
    tip_box = np.array([u - r_tip, v, u + r_tip, v + tip_rise_px])

    loop_R = scene.loop_center_R + deflection_R
    lu, lv, _ = cam.project(loop_R)
    a, b = scene.fme.outer_axes
    axes = scene.frame_axes
    # The ring's semi-axis vectors in R's XY, then seen by the camera.
    vec_a = cam.R_CR[:2, :2] @ (a * axes[0])
    vec_b = cam.R_CR[:2, :2] @ (b * axes[1])
    half = np.hypot(vec_a, vec_b) / px
    loop_box = np.array([lu - half[0], lv - half[1], lu + half[0], lv + half[1]])
    optics = scene.setup.optics
    tip_dz = float(cam.defocus(tip_R))
    loop_dz = float(cam.defocus(loop_R))
    return GroundTruth(
        tip_R=np.asarray(tip_R, dtype=float),
        loop_R=loop_R,
        tip_box=tip_box,
        loop_box=loop_box,
        tip_defocus_um=tip_dz,
        loop_defocus_um=loop_dz,
        tip_blur_sigma_um=float(psf_sigma_um(tip_dz, optics)),
        loop_blur_sigma_um=float(psf_sigma_um(loop_dz, optics)),
    )


class Renderer:
    """Renders the ROI image of a scene for a needle position and loop deflection."""

    def __init__(self, scene: Scene, noise: bool | None = None) -> None:
        self.scene = scene
        setup = scene.setup
        self.optics = setup.optics
        self.noise = setup.sensor.noise if noise is None else noise
        self.blur = DefocusBlur(self.optics)
        self.margin = CANVAS_MARGIN_PX
        n = self.optics.roi_px + 2 * self.margin
        self.canvas_px = n
        centres = np.arange(n, dtype=np.float64) + 0.5 - self.margin - self.optics.roi_px / 2
        centres *= self.optics.um_per_px
        self.x_C, self.y_C = np.meshgrid(centres, centres)
        rng = np.random.default_rng(scene.texture_seed)
        self.lamp = illumination_field(setup.illumination, self.optics, rng)
        self._fme_texture = self._smooth_noise(rng, 128, 3.0)
        self.background_A = self._render_background(rng)
        self._fme_rest_A, self._fme_weight = self._render_fme()
        self._fme_A = self._fme_rest_A
        self._fme_deflection = np.zeros(3)
        grid = np.arange(n, dtype=np.float32)
        self._canvas_u, self._canvas_v = np.meshgrid(grid, grid)

    # --- helpers -------------------------------------------------------------------------

    @staticmethod
    def _smooth_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
        noise = rng.standard_normal((size, size)).astype(np.float32)
        noise = cv2.GaussianBlur(noise, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        return noise / max(float(noise.std()), 1e-6)

    def _plane_points(
        self, z_R: float, rows: slice, cols: slice
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """R's X, Y and C's Z where the canvas pixels' rays meet the plane R-Z = z_R."""
        R = self.scene.camera.R_CR
        x_C, y_C = self.x_C[rows, cols], self.y_C[rows, cols]
        col = R[:, 2]
        z_C = (z_R - col[0] * x_C - col[1] * y_C) / col[2]
        x_R = R[0, 0] * x_C + R[1, 0] * y_C + R[2, 0] * z_C
        y_R = R[0, 1] * x_C + R[1, 1] * y_C + R[2, 1] * z_C
        return x_R, y_R, z_C

    def _to_roi(self, canvas: np.ndarray) -> np.ndarray:
        m, n = self.margin, self.optics.roi_px
        return canvas[m : m + n, m : m + n]

    # --- background ----------------------------------------------------------------------

    def _render_background(self, rng: np.random.Generator) -> np.ndarray:
        """Blurred (H, W, 3) absorbance of the sheet below the electrode."""
        scene = self.scene
        bg = scene.setup.background
        z_plane = scene.loop_center_R[2] + bg.depth_below_loop_um
        full = (slice(0, self.canvas_px), slice(0, self.canvas_px))
        x_R, y_R, z_C = self._plane_points(z_plane, *full)
        res = 2.0  # um per texture pixel
        x0, y0 = x_R.min() - 50.0, y_R.min() - 50.0
        width = int((x_R.max() + 50.0 - x0) / res) + 1
        height = int((y_R.max() + 50.0 - y0) / res) + 1
        texture = np.zeros((height, width), dtype=np.float32)

        def to_tex(points_um: np.ndarray) -> np.ndarray:
            # cv2 drawing takes fixed-point coordinates with 4 fractional bits.
            return np.round((points_um - (x0, y0)) / res * 16).astype(np.int32)

        if bg.kind == "fabric":
            for batch in np.array_split(np.arange(bg.fiber_count), 4):
                layer = np.zeros((height, width), dtype=np.uint8)
                for _ in batch:
                    centre = rng.uniform((x0, y0), (x0 + width * res, y0 + height * res))
                    angle = rng.uniform(0, np.pi)
                    length = rng.uniform(300.0, 1500.0)
                    bend = rng.normal(0.0, 0.4e-3)
                    t = np.linspace(-0.5, 0.5, 24) * length
                    direction = np.array([np.cos(angle), np.sin(angle)])
                    normal = np.array([-direction[1], direction[0]])
                    pts = centre + t[:, None] * direction + (0.5 * bend * t**2)[:, None] * normal
                    diameter = max(
                        4.0, rng.normal(bg.fiber_diameter_um, 0.25 * bg.fiber_diameter_um)
                    )
                    thick = max(1, round(diameter / res))
                    # A round fibre absorbs most along its centre line.
                    cv2.polylines(layer, [to_tex(pts)], False, 150, thick, cv2.LINE_AA, 4)
                    cv2.polylines(
                        layer, [to_tex(pts)], False, 255, max(1, thick // 2), cv2.LINE_AA, 4
                    )
                texture += layer.astype(np.float32) * (bg.fiber_absorbance / 255.0)
        for _ in range(bg.debris_count):
            centre = rng.uniform((x0, y0), (x0 + width * res, y0 + height * res))
            diameter = rng.uniform(*bg.debris_diameter_um)
            layer = np.zeros((height, width), dtype=np.uint8)
            cv2.circle(
                layer, tuple(to_tex(centre)), int(diameter / res * 8), 255, -1, cv2.LINE_AA, 4
            )
            texture += layer.astype(np.float32) * (rng.uniform(0.3, 0.8) / 255.0)
        texture = np.clip(texture, 0.0, 1.0)
        map_x = ((x_R - x0) / res - 0.5).astype(np.float32)
        map_y = ((y_R - y0) / res - 0.5).astype(np.float32)
        absorb = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        tint = np.asarray(bg.color, dtype=np.float32)
        transmit = (1.0 - absorb[..., None] * tint) * (1.0 - bg.tint_absorbance * tint)
        canvas = np.zeros((self.canvas_px, self.canvas_px, 3), dtype=np.float32)
        dz = (z_C - scene.camera.z_focus).astype(np.float32)
        self.blur.blur_into(canvas, (1.0 - transmit).astype(np.float32), dz, 0, 0)
        return np.clip(self._to_roi(canvas), 0.0, 1.0)

    # --- electrode -----------------------------------------------------------------------

    def _render_fme(self) -> tuple[np.ndarray, np.ndarray]:
        """Blurred (canvas, 3) absorbance of the electrode at rest, and per canvas pixel
        the fraction of the loop's deflection that the thread there follows."""
        scene = self.scene
        cfg = scene.fme.config
        px = self.optics.um_per_px
        full = (slice(0, self.canvas_px), slice(0, self.canvas_px))
        x_R, y_R, z_C = self._plane_points(scene.loop_center_R[2], *full)
        xi, eta = scene.to_fme_plane(x_R, y_R)
        shape = scene.fme
        body = sdf_to_pixels(shape.body_sdf(xi, eta))
        cover = coverage_from_sdf(body)
        edge = cover * np.clip(1.0 + body / (cfg.edge_width_um / px), 0.0, 1.0)
        scale = cfg.texture_scale_um
        texture = cv2.remap(
            self._fme_texture,
            (xi / scale).astype(np.float32),
            (eta / scale).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT_101,
        )
        poly = cover * cfg.absorbance * np.clip(1.0 + cfg.texture_contrast * texture, 0.2, 2.0)
        poly = np.clip(poly + cfg.edge_absorbance * edge, 0.0, 1.0)
        traces = (
            coverage_from_sdf(
                sdf_to_pixels(np.maximum(shape.trace_sdf(xi, eta), shape.body_sdf(xi, eta)))
            )
            * cfg.trace_absorbance
        )
        support = coverage_from_sdf(sdf_to_pixels(shape.support_sdf(xi, eta)))
        support *= cfg.support_absorbance
        tint = np.asarray(cfg.color, dtype=np.float32)
        transmit = (
            (1.0 - poly[..., None] * tint)
            * (1.0 - traces[..., None] * GOLD_TINT)
            * (1.0 - support[..., None] * SUPPORT_TINT)
        )
        absorb = (1.0 - transmit).astype(np.float32)
        dz = (z_C - scene.camera.z_focus).astype(np.float32)
        out = np.zeros(absorb.shape, dtype=np.float32)
        self.blur.blur_into(out, absorb, dz, 0, 0)
        return out, scene.fme.deflection_weight(xi).astype(np.float32)

    def fme_absorbance(self, deflection_R: np.ndarray) -> np.ndarray:
        """Blurred electrode absorbance on the canvas, for a loop deflection (um, {R}).

        The deflected electrode is the rest image warped by the thread's displacement
        field (smooth, at most a few um, so warping and defocus blur commute).
        """
        deflection_R = np.asarray(deflection_R, dtype=float)
        if np.allclose(deflection_R, self._fme_deflection, atol=1e-3):
            return self._fme_A
        self._fme_deflection = deflection_R.copy()
        if np.allclose(deflection_R, 0.0, atol=1e-3):
            self._fme_A = self._fme_rest_A
            return self._fme_A
        shift_px = (self.scene.camera.R_CR @ deflection_R)[:2] / self.optics.um_per_px
        map_x = self._canvas_u - self._fme_weight * np.float32(shift_px[0])
        map_y = self._canvas_v - self._fme_weight * np.float32(shift_px[1])
        self._fme_A = cv2.remap(
            self._fme_rest_A, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        return self._fme_A

    # --- needle --------------------------------------------------------------------------

    def needle_absorbance(self, tip_R: np.ndarray) -> np.ndarray:
        """Blurred (canvas) absorbance of the needle with its point at ``tip_R``."""
        scene = self.scene
        cam = scene.camera
        cfg = scene.needle.config
        px = self.optics.um_per_px
        n = self.canvas_px
        out = np.zeros((n, n), dtype=np.float32)
        tip_C = cam.to_camera(tip_R)
        u_tip = tip_C[0] / px + self.optics.roi_px / 2 + self.margin
        v_tip = tip_C[1] / px + self.optics.roi_px / 2 + self.margin
        radius_px = scene.needle.body_radius / px
        c0, c1 = int(np.floor(u_tip - radius_px - 3)), int(np.ceil(u_tip + radius_px + 3))
        r0 = int(np.floor(v_tip - 3))
        c0, c1, r0 = max(c0, 0), min(c1, n), max(r0, 0)
        if c1 <= c0 or r0 >= n:
            return out
        rows, cols = slice(r0, n), slice(c0, c1)
        du = self.x_C[rows, cols] - tip_C[0]
        dv = self.y_C[rows, cols] - tip_C[1]
        sin_t, cos_t = np.sin(cam.tilt_rad), np.cos(cam.tilt_rad)
        # Going up the vertical needle by s moves its image by s * sin(tilt) along +v.
        s = dv / sin_t
        radius = scene.needle.radius_at(np.minimum(s, cfg.tip_length_um - 1e-6))
        tip_sdf = np.where(s < 0, np.hypot(du, dv), np.abs(du) - radius)
        tip_sdf = np.where(s > cfg.tip_length_um, np.inf, tip_sdf)
        big = scene.needle.body_radius
        step_v = cfg.tip_length_um * sin_t
        band = np.maximum(np.abs(du) - big, step_v - dv)
        # The body's flat end, a disc seen obliquely, is an ellipse below the step.
        cap = ellipse_sdf(du, dv - step_v, big, big * cos_t)
        body_sdf = np.minimum(band, cap)
        coverage = coverage_from_sdf(sdf_to_pixels(np.minimum(tip_sdf, body_sdf)))
        on_body = body_sdf < tip_sdf
        glint = 1.0 - cfg.specular * np.exp(-((du / (0.3 * big)) ** 2))
        absorb = coverage * cfg.absorbance * np.where(on_body, glint, 1.0)
        depth = tip_C[2] - np.maximum(s, 0.0) * cos_t
        self.blur.blur_into(
            out, absorb.astype(np.float32), (depth - cam.z_focus).astype(np.float32), r0, c0
        )
        return out

    # --- frame ---------------------------------------------------------------------------

    def render(self, tip_R: np.ndarray, deflection_R: np.ndarray, frame_index: int) -> np.ndarray:
        """The (H, W, 3) uint8 RGB ROI image."""
        fme = self._to_roi(self.fme_absorbance(deflection_R))
        needle = self._to_roi(self.needle_absorbance(np.asarray(tip_R, dtype=float)))
        tint = np.asarray(self.scene.needle.config.color, dtype=np.float32)
        rng = np.random.default_rng([self.scene.seed, self.scene.texture_seed, frame_index])
        flicker = 1.0 + self.scene.setup.illumination.flicker * float(rng.standard_normal())
        transmit = (1.0 - self.background_A) * (1.0 - np.clip(fme, 0, 1))
        transmit *= 1.0 - np.clip(needle, 0.0, 1.0)[..., None] * tint
        intensity = self.lamp * transmit * flicker
        sensor = self.scene.setup.sensor
        return expose(intensity, sensor, rng if self.noise else None)
