"""Hand-placed needle paths: through the centre, against the rim, far off."""

import gymnasium
import numpy as np
import pytest

import microhook  # noqa: F401 - registers the env
from microhook.sim.contact import FME_BENT, FME_PUSHED, MISSED, SUCCESS


def thread_vertically(offset_xy, setup="standard", seed=1, needle=None, step=4.0):
    """Start 100 um above the loop at a horizontal offset and move straight down R's Z."""
    env = gymnasium.make(
        "microhook/Hooking-v0", setup=setup, needle=needle, action_frame="R", noise=False
    )
    env.reset(seed=seed)
    loop = env.unwrapped.scene.loop_center_R
    tip = loop + np.array([offset_xy[0], offset_xy[1], -100.0])
    env.reset(seed=seed, options={"tip_R": tip})
    rim = False
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, step]))
        rim |= info["rim_contact"]
        if terminated or truncated:
            return info["outcome"], rim, reward
    raise AssertionError("the path never ended")


@pytest.mark.parametrize("needle", ["demo", "eval"])
@pytest.mark.parametrize("seed", [1, 7])
def test_through_the_centre_succeeds(needle, seed):
    outcome, rim, reward = thread_vertically((0.0, 0.0), seed=seed, needle=needle)
    assert outcome == SUCCESS and reward == 1.0
    assert not rim


@pytest.mark.parametrize("needle", ["demo", "eval"])
@pytest.mark.parametrize("direction", [0.0, 90.0, 180.0, 270.0, 45.0])
def test_twenty_micrometres_off_meets_the_rim_and_fails(needle, direction):
    angle = np.radians(direction)
    outcome, rim, reward = thread_vertically(
        (20.0 * np.cos(angle), 20.0 * np.sin(angle)), needle=needle
    )
    assert rim
    assert outcome == FME_BENT and reward == 0.0


@pytest.mark.parametrize("offset", [(0.0, 200.0), (0.0, -200.0), (-200.0, 0.0), (150.0, 0.0)])
def test_far_off_misses(offset):
    outcome, rim, _ = thread_vertically(offset)
    assert not rim
    assert outcome in (MISSED, FME_PUSHED)


def test_far_off_onto_the_thread_pushes_it():
    # The thread runs from the loop towards +xi; 150 um along it the needle lands on it.
    env = gymnasium.make("microhook/Hooking-v0", action_frame="R", noise=False)
    env.reset(seed=1)
    scene = env.unwrapped.scene
    along = scene.frame_axes[0] * 150.0
    offset = (along[0], along[1] + scene.fme.centreline(np.array(150.0)))
    outcome, _, _ = thread_vertically(offset)
    assert outcome == FME_PUSHED


def test_approach_along_the_optical_axis_touches_the_far_inner_edge():
    """Stage 3 of the strategy: advancing along C's Z ends in contact with the rim."""
    env = gymnasium.make("microhook/Hooking-v0", noise=False)
    env.reset(seed=3)
    scene = env.unwrapped.scene
    cam = scene.camera
    x_C, y_C, _ = cam.to_camera(scene.loop_center_R)
    tip = np.round(cam.point_on_ray_at_height(x_C, y_C, scene.loop_center_R[2] - 60.0))
    env.reset(seed=3, options={"tip_R": tip})
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 2.0]))
        if info["rim_contact"]:
            break
        assert not terminated
    assert info["rim_contact"]
    # Moving along C's Z carries the tip towards R's +Y: it meets the rim on that side.
    assert info["deflection_R"][1] > 0.0
