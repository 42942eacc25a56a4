"""The optics measured on rendered images, not assumed from the formulas."""

import dataclasses

import numpy as np
import pytest
from scipy.optimize import curve_fit
from scipy.special import erf

from microhook.sim.config import load_setup
from microhook.sim.optics import DefocusBlur, depth_of_field_um, psf_sigma_um, sharpness_limit_um
from microhook.sim.render import Renderer
from microhook.sim.scene import sample_scene

OPTICS = load_setup("standard").optics
PX = OPTICS.um_per_px


def _edge_model(x, x0, sigma, amplitude):
    return amplitude * 0.5 * (1.0 + erf((x - x0) / (np.sqrt(2.0) * sigma)))


def measure_edge_sigma_um(dz: float) -> float:
    """Render a knife edge (half-plane of absorbance 1) at defocus ``dz`` and fit its blur."""
    size = 420
    edge = np.zeros((64, size), dtype=np.float32)
    edge_at = size / 2 + 0.3  # sub-pixel edge position, anti-aliased
    columns = np.arange(size) + 0.5
    edge[:] = np.clip(columns - edge_at + 0.5, 0.0, 1.0)
    out = np.zeros_like(edge)
    DefocusBlur(OPTICS).blur_into(out, edge, np.float32(dz), 0, 0)
    profile = out[32]
    (x0, sigma, _amplitude), _ = curve_fit(
        _edge_model, columns, profile, p0=(edge_at, 2.0 + abs(dz) / 100.0, 1.0)
    )
    assert abs(x0 - edge_at) < 0.1
    return abs(sigma) * PX


@pytest.fixture(scope="module")
def measured_sigmas() -> dict[float, float]:
    depths = [0.0, *np.arange(100.0, 300.0, 5.0), 300.0, 500.0, 800.0, 1200.0, 1600.0, 2000.0]
    return {float(dz): measure_edge_sigma_um(float(dz)) for dz in depths}


def _blur_diameter(sigmas: dict[float, float], dz: float) -> float:
    """Geometric blur-circle diameter implied by a measured edge: 4 sqrt(s^2 - s_focus^2)."""
    return 4.0 * np.sqrt(max(sigmas[dz] ** 2 - sigmas[0.0] ** 2, 0.0))


def test_blur_grows_linearly_with_slope_two_na(measured_sigmas):
    depths = np.array([dz for dz in measured_sigmas if dz >= 300.0])
    diameters = np.array([_blur_diameter(measured_sigmas, dz) for dz in depths])
    slope, _ = np.polyfit(depths, diameters, 1)
    expected = 2.0 * OPTICS.numerical_aperture
    assert slope == pytest.approx(expected, rel=0.10)
    # Linear: the residuals are small against the blur itself.
    fit = np.polyval(np.polyfit(depths, diameters, 1), depths)
    assert np.max(np.abs(fit - diameters) / diameters) < 0.05


def test_depth_of_field_is_420um(measured_sigmas):
    """Sharp: blur-circle diameter no larger than the diffraction spot plus one pixel."""
    limit = sharpness_limit_um(OPTICS)
    sharp = [dz for dz in measured_sigmas if _blur_diameter(measured_sigmas, dz) <= limit]
    blurred = [dz for dz in measured_sigmas if _blur_diameter(measured_sigmas, dz) > limit]
    half_range = max(sharp)
    assert min(blurred) > half_range  # the criterion holds on one interval
    assert 2.0 * half_range == pytest.approx(420.0, rel=0.10)
    assert depth_of_field_um(OPTICS) == pytest.approx(420.0, rel=0.01)


def test_in_focus_blur_is_the_diffraction_spot(measured_sigmas):
    assert measured_sigmas[0.0] == pytest.approx(float(psf_sigma_um(0.0, OPTICS)), rel=0.1)


def _quiet_setup():
    setup = load_setup("standard")
    return setup.replace(
        needle=dataclasses.replace(setup.needle, specular=0.0),
        sensor=dataclasses.replace(setup.sensor, noise=False),
        background=dataclasses.replace(setup.background, debris_count=0),
        fme=dataclasses.replace(setup.fme, texture_contrast=0.0),
        illumination=dataclasses.replace(setup.illumination, field_amplitude=0.0, vignetting=0.0),
    )


def _fit_band(profile: np.ndarray, centre: float, half_width: float) -> float:
    """Sigma (px) of a blurred band of known edges fitted to a row of absorbance."""
    x = np.arange(profile.size) + 0.5

    def model(x, sigma, amplitude):
        s = np.sqrt(2.0) * abs(sigma)
        return (
            amplitude
            * 0.5
            * (erf((x - centre + half_width) / s) - erf((x - centre - half_width) / s))
        )

    (sigma, _), _ = curve_fit(model, x, profile, p0=(3.0, 0.9))
    return abs(sigma)


def test_needle_body_and_tip_blur_by_their_own_depth():
    """The tilted needle's parts at different depths are blurred differently."""
    setup = _quiet_setup()
    scene = sample_scene(setup, 0)
    renderer = Renderer(scene)
    cam = scene.camera
    # Tip 700 um above focus along C's Z, at the left of the view.
    tip = cam.point_on_ray_at_depth(-250.0, -200.0, -700.0)
    absorb = renderer.needle_absorbance(tip)
    margin = renderer.margin
    u_axis = (cam.to_camera(tip)[0] / PX) + OPTICS.roi_px / 2 + margin
    sin_t, cos_t = np.sin(cam.tilt_rad), np.cos(cam.tilt_rad)
    v_tip = cam.to_camera(tip)[1] / PX + OPTICS.roi_px / 2 + margin
    radius_px = scene.needle.body_radius / PX
    for s in (450.0, 700.0, 950.0):  # distances up the body from the point, um
        row = int(v_tip + s * sin_t / PX)
        depth = cam.to_camera(tip)[2] - (row + 0.5 - v_tip) * PX / sin_t * cos_t
        expected = float(psf_sigma_um(depth - cam.z_focus, setup.optics)) / PX
        sigma = _fit_band(absorb[row], u_axis, radius_px)
        assert sigma == pytest.approx(expected, rel=0.12), s
    # The point of the tip, deeper, is sharper than the body far above it.
    tip_row = int(v_tip + 150.0 * sin_t / PX)
    body_row = int(v_tip + 950.0 * sin_t / PX)
    tip_sigma = _fit_band(absorb[tip_row], u_axis, scene.needle.tip_radius / PX)
    body_sigma = _fit_band(absorb[body_row], u_axis, radius_px)
    assert tip_sigma < 0.8 * body_sigma


def test_one_micrometre_move_changes_the_image():
    setup = _quiet_setup()
    scene = sample_scene(setup, 0)
    renderer = Renderer(scene)
    tip = scene.loop_center_R + np.array([30.0, 0.0, -150.0])
    a = renderer.render(tip, np.zeros(3), 0)
    for axis in range(3):
        moved = tip.copy()
        moved[axis] += 1.0
        b = renderer.render(moved, np.zeros(3), 0)
        assert np.abs(a.astype(int) - b.astype(int)).sum() > 50, axis


def test_loop_deflection_is_visible():
    setup = _quiet_setup()
    scene = sample_scene(setup, 0)
    renderer = Renderer(scene)
    tip = scene.loop_center_R + np.array([300.0, 0.0, -800.0])
    rest = renderer.render(tip, np.zeros(3), 0).astype(int)
    pushed = renderer.render(tip, np.array([0.0, 4.0, 0.0]), 0).astype(int)
    assert np.abs(rest - pushed).max() > 10
