"""Scene sampling: over many seeds of every setup, the loop lies in its setup's region and
the needle starts 500-2000 um above it, out of focus, in view with its margin."""

import numpy as np
import pytest

from microhook.sim.config import BUILTIN_SETUPS, load_setup
from microhook.sim.optics import depth_of_field_um
from microhook.sim.scene import sample_scene

SEEDS = range(60)


@pytest.mark.parametrize("name", BUILTIN_SETUPS)
def test_the_loop_lies_in_its_setups_region(name):
    setup = load_setup(name)
    region = setup.loop_region
    for seed in SEEDS:
        scene = sample_scene(setup, seed)
        x, y, _ = scene.camera.to_camera(scene.loop_center_R)
        if region.mode == "blocks":
            # Hard Position: block i for seeds i, i + 6, ...
            assert len(region.blocks_um) == 6
            x0, y0, x1, y1 = region.blocks_um[seed % 6]
            assert x0 <= x <= x1 and y0 <= y <= y1, (seed, x, y)
        else:
            (cx, cy), (hx, hy) = region.center_um, region.half_extent_um
            assert abs(x - cx) <= hx and abs(y - cy) <= hy, (seed, x, y)


@pytest.mark.parametrize("name", BUILTIN_SETUPS)
def test_the_needle_starts_above_the_loop_out_of_focus_and_in_view(name):
    setup = load_setup(name)
    optics = setup.optics
    half_dof = depth_of_field_um(optics) / 2.0
    margin_px = setup.start.fov_margin_um / optics.um_per_px
    for seed in SEEDS:
        scene = sample_scene(setup, seed)
        tip = scene.tip_start_R
        np.testing.assert_array_equal(tip, np.round(tip))  # the stage's 1 um steps
        # R's Z points down; rounding the tip to whole um moves it by at most 0.5 um.
        height = scene.loop_center_R[2] - tip[2]
        assert 500.0 - 0.5 <= height <= 2000.0 + 0.5, (seed, height)
        assert abs(scene.camera.defocus(tip)) > half_dof, seed
        u, v, _ = scene.camera.project(tip)
        for coordinate in (u, v):
            assert margin_px <= coordinate <= optics.roi_px - margin_px, (seed, u, v)
