"""Frames, projection and the position of rendered objects."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microhook.sim.config import load_setup
from microhook.sim.geometry import Camera, rotation_camera_from_robot
from microhook.sim.render import Renderer
from microhook.sim.scene import sample_scene

finite = st.floats(-3000, 3000, allow_nan=False)


@given(st.floats(0.0, 1.2))
def test_R_CR_is_a_proper_rotation(tilt):
    R = rotation_camera_from_robot(tilt)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # C's Z is tilted by `tilt` from R's Z, about R's X.
    z_C_in_R = R[2]
    angle = np.arctan2(np.linalg.norm(np.cross(z_C_in_R, [0, 0, 1])), z_C_in_R @ [0, 0, 1])
    assert angle == pytest.approx(tilt, abs=1e-12)
    assert R[0] @ [1, 0, 0] == pytest.approx(1.0)


def test_default_tilt_is_30_degrees():
    cam = Camera.from_config(load_setup("standard").optics, 0.0)
    assert np.degrees(cam.tilt_rad) == pytest.approx(30.0)


@settings(max_examples=50)
@given(finite, finite, finite)
def test_round_trip_and_ray_helpers(x, y, z):
    cam = Camera.from_config(load_setup("standard").optics, 0.0)
    p = np.array([x, y, z])
    np.testing.assert_allclose(cam.to_robot(cam.to_camera(p)), p, atol=1e-9)
    x_C, y_C, _ = cam.to_camera(p)
    q = cam.point_on_ray_at_height(x_C, y_C, z)
    np.testing.assert_allclose(q, p, atol=1e-8)
    u, v, _ = cam.project(p)
    assert u == pytest.approx(192 + x_C / 2.3)
    assert v == pytest.approx(192 + y_C / 2.3)


def _quiet(name="standard"):
    setup = load_setup(name)
    return setup.replace(
        fme=dataclasses.replace(setup.fme, texture_contrast=0.0),
        background=dataclasses.replace(setup.background, debris_count=0),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loop_centre_projects_onto_its_pixel(seed):
    """The bright hole's centroid in the rendered electrode is the loop's projection."""
    scene = sample_scene(_quiet(), seed)
    renderer = Renderer(scene, noise=False)
    absorb = renderer._to_roi(renderer.fme_absorbance(np.zeros(3))).mean(axis=2)
    u, v, _ = scene.camera.project(scene.loop_center_R)
    a, b = scene.fme.inner_axes
    rows, cols = np.mgrid[0 : absorb.shape[0], 0 : absorb.shape[1]] + 0.5
    x_C, y_C = (cols - u) * 2.3, (rows - v) * 2.3
    # Pixels well inside the (foreshortened) hole: weight by transmitted light.
    inside = (x_C / a) ** 2 + (y_C / (b * np.cos(np.radians(30)))) ** 2 < 0.8**2
    weight = (1.0 - absorb) * inside
    centroid_u = (weight * cols).sum() / weight.sum()
    centroid_v = (weight * rows).sum() / weight.sum()
    assert abs(centroid_u - u) < 0.1
    assert abs(centroid_v - v) < 0.1


def test_needle_axis_projects_onto_its_column():
    scene = sample_scene(_quiet(), 0)
    renderer = Renderer(scene, noise=False)
    tip = scene.camera.point_on_ray_at_depth(-200.3, -100.0, -30.0)
    absorb = renderer._to_roi(renderer.needle_absorbance(tip))
    u, v, _ = scene.camera.project(tip)
    row = int(v + 120)  # on the body
    cols = np.arange(absorb.shape[1]) + 0.5
    centroid = (absorb[row] * cols).sum() / absorb[row].sum()
    assert abs(centroid - u) < 0.1


def test_ground_truth_boxes_contain_the_objects():
    from microhook.sim.render import ground_truth

    scene = sample_scene(load_setup("standard"), 4)
    truth = ground_truth(scene, scene.tip_start_R, np.zeros(3))
    u, v, _ = scene.camera.project(scene.tip_start_R)
    assert truth.tip_box[0] < u < truth.tip_box[2]
    assert truth.tip_box[1] == pytest.approx(v)
    # The stepped tip's 300 um rise 150 um in the image (sin 30 deg).
    assert (truth.tip_box[3] - truth.tip_box[1]) * 2.3 == pytest.approx(150.0)
    lu, lv, _ = scene.camera.project(scene.loop_center_R)
    assert truth.loop_box[0] < lu < truth.loop_box[2]
    assert truth.loop_box[1] < lv < truth.loop_box[3]
    assert truth.loop_defocus_um == pytest.approx(0.0, abs=1e-9)
    assert abs(truth.tip_defocus_um) > 210.0
