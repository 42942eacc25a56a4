"""Hand-placed needle paths: through the centre, against the rim, far off."""

import dataclasses

import gymnasium
import numpy as np
import pytest

import microhook  # noqa: F401 - registers the env
from microhook.sim.config import load_setup
from microhook.sim.contact import FME_BENT, FME_PUSHED, MISSED, SUCCESS
from microhook.sim.loop_mechanics import LoopMechanics


def thread_vertically(offset_xy, setup="standard", seed=1, needle=None, step=4.0):
    """Start 100 um above the loop at a horizontal offset and move straight down R's Z
    (``setup``: a name or a SetupConfig)."""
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


def start_on_the_ray_through_the_loop(env, seed, height=60.0):
    """Reset ``env`` with the tip ``height`` um above the loop, image-aligned with its
    centre (on the camera ray through it), as the paper's approach arrives."""
    env.reset(seed=seed)
    scene = env.unwrapped.scene
    x_C, y_C, _ = scene.camera.to_camera(scene.loop_center_R)
    tip = np.round(scene.camera.point_on_ray_at_height(x_C, y_C, scene.loop_center_R[2] - height))
    env.reset(seed=seed, options={"tip_R": tip})


@pytest.mark.parametrize("needle", ["demo", "eval"])
@pytest.mark.parametrize("seed", [1, 7])
def test_through_the_centre_succeeds(needle, seed):
    outcome, rim, reward = thread_vertically((0.0, 0.0), seed=seed, needle=needle)
    assert outcome == SUCCESS and reward == 1.0
    assert not rim


DIRECTIONS = [0.0, 90.0, 180.0, 270.0, 45.0]


def _offset(distance: float, direction_deg: float) -> tuple[float, float]:
    angle = np.radians(direction_deg)
    return distance * np.cos(angle), distance * np.sin(angle)


@pytest.mark.parametrize("needle", ["demo", "eval"])
@pytest.mark.parametrize("direction", DIRECTIONS)
def test_on_the_strict_contact_twenty_micrometres_off_meets_the_rim_and_fails(needle, direction):
    strict = load_setup("standard", contact="strict")
    outcome, rim, reward = thread_vertically(_offset(20.0, direction), strict, needle=needle)
    assert rim
    assert outcome == FME_BENT and reward == 0.0


# The calibrated default (contact_tolerance 1.75): the rim slides below a push of
# 1.75 x 6.5 = 11.4 um, sticks above it and bends the FME at 1.75 x 25 = 43.75 um of drag.
# The stepped tip's radius is 14 um (demonstration) or 13 um (evaluation), the hole's 25 um.


@pytest.mark.parametrize("needle", ["demo", "eval"])
@pytest.mark.parametrize("direction", DIRECTIONS)
def test_on_the_calibrated_contact_a_graze_of_eleven_micrometres_threads(needle, direction):
    # 22 um off: a push of 11 um (demonstration tip), under the slip limit.
    outcome, rim, reward = thread_vertically(_offset(22.0, direction), needle=needle)
    assert rim
    assert outcome == SUCCESS and reward == 1.0


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_on_the_calibrated_contact_a_push_past_the_slip_limit_bends_the_fme(direction):
    # 24 um off with the demonstration tip: a 13 um push, so the rim sticks and is dragged.
    outcome, rim, _ = thread_vertically(_offset(24.0, direction), needle="demo")
    assert rim
    assert outcome == FME_BENT


@pytest.mark.parametrize("needle", ["demo", "eval"])
@pytest.mark.parametrize("direction", DIRECTIONS)
@pytest.mark.parametrize("outside", [1.0, 5.0, 10.0])
def test_on_the_calibrated_contact_an_axis_outside_the_hole_presses_the_fme(
    needle, direction, outside
):
    outcome, rim, _ = thread_vertically(_offset(25.0 + outside, direction), needle=needle)
    assert not rim
    assert outcome == FME_PUSHED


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
    start_on_the_ray_through_the_loop(env, seed=3)
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 2.0]))
        if info["rim_contact"]:
            break
        assert not terminated
    assert info["rim_contact"]
    # Moving along C's Z carries the tip towards R's +Y: it meets the rim on that side.
    assert info["deflection_R"][1] > 0.0


# --- the mechanics contact model (loop_mechanics.py) ------------------------------------


def mechanics_setup(base="standard", **fme):
    setup = load_setup(base)
    return setup.replace(fme=dataclasses.replace(setup.fme, contact_model="mechanics", **fme))


@pytest.mark.parametrize("needle", ["demo", "eval"])
def test_mechanics_through_the_centre_succeeds_without_touching(needle):
    outcome, rim, _ = thread_vertically((0.0, 0.0), setup=mechanics_setup(), needle=needle)
    assert outcome == SUCCESS and not rim


@pytest.mark.parametrize("direction", [0.0, 90.0, 180.0, 270.0])
def test_mechanics_twenty_micrometres_off_drags_the_loop_and_bends_it(direction):
    angle = np.radians(direction)
    outcome, rim, _ = thread_vertically(
        (20.0 * np.cos(angle), 20.0 * np.sin(angle)), setup=mechanics_setup()
    )
    assert rim and outcome == FME_BENT


def max_drag_of_a_graze(setup, offset_eta, needle="demo"):
    """Thread straight down with the axis ``offset_eta`` um across the thread; returns the
    outcome and the greatest drag."""
    env = gymnasium.make(
        "microhook/Hooking-v0", setup=setup, needle=needle, action_frame="R", noise=False
    )
    env.reset(seed=1)
    scene = env.unwrapped.scene
    across = scene.frame_axes[1] * offset_eta
    tip = scene.loop_center_R + np.array([across[0], across[1], -60.0])
    env.reset(seed=1, options={"tip_R": tip})
    most = 0.0
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(np.array([0.0, 0.0, 2.0]))
        most = max(most, env.unwrapped.contact.state.drag_um)
        if terminated or truncated:
            return info["outcome"], most
    raise AssertionError("the path never ended")


def test_a_graze_drags_the_loop_by_the_stiffness_ratio_times_the_taper_friction():
    # No bend limit in reach: the rim rides the point's cone, then slides up the needle.
    setup = mechanics_setup(bend_drag_um=5000.0, friction_coefficient=0.1)
    mech = LoopMechanics.from_config(setup.fme)
    needle = setup.needle
    taper = np.arctan2(needle.tip_diameter_um / 2, needle.point_length_um)
    offset = 14.0
    push = offset + needle.tip_diameter_um / 2 - setup.fme.loop_inner_diameter_um / 2
    outcome, drag = max_drag_of_a_graze(setup, offset)
    # The holder's jitter turns the push a few degrees off "across the thread".
    expected = mech.stiffness_ratio(np.pi / 2) * push * np.tan(taper + mech.friction_angle)
    assert outcome == SUCCESS
    assert drag == pytest.approx(expected, rel=0.1)


def test_a_drag_past_the_bend_limit_bends_the_fme_and_less_does_not():
    outcome, drag = max_drag_of_a_graze(mechanics_setup(bend_drag_um=5000.0), 13.0)
    assert outcome == SUCCESS
    assert max_drag_of_a_graze(mechanics_setup(bend_drag_um=0.8 * drag), 13.0)[0] == FME_BENT
    assert max_drag_of_a_graze(mechanics_setup(bend_drag_um=1.2 * drag), 13.0)[0] == SUCCESS


@pytest.mark.parametrize("model", ["thresholds", "mechanics"])
def test_creeping_along_the_optical_axis_long_after_the_contact_fails(model):
    setup = load_setup("standard")
    setup = setup.replace(fme=dataclasses.replace(setup.fme, contact_model=model))
    env = gymnasium.make("microhook/Hooking-v0", setup=setup, noise=False)
    start_on_the_ray_through_the_loop(env, seed=3)
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(np.array([0.0, 0.0, 2.0]))
        if terminated or truncated:
            break
    assert info["outcome"] in (FME_BENT, FME_PUSHED)


def test_mechanics_a_rim_wedged_by_the_point_moves_in_the_image():
    """On the cone the taper wedges the rim down (drag >= K u tan(alpha - phi)), and the
    drag, seen through the tilted camera, moves the loop along the image's v."""
    env = gymnasium.make("microhook/Hooking-v0", setup=mechanics_setup(), noise=False)
    start_on_the_ray_through_the_loop(env, seed=3)
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 2.0]))
        if info["rim_contact"] and info["deflection_R"][2] > 5.0:
            break
        assert not terminated
    shift_C = env.unwrapped.R_CR @ info["deflection_R"]
    assert info["deflection_R"][1] > 0.0  # pushed towards R's +Y, the far rim
    assert shift_C[1] < -1.0  # the drag dominates: the loop moves up the image


def test_an_unknown_contact_model_is_refused_with_the_field_named():
    setup = load_setup("standard")
    setup = setup.replace(fme=dataclasses.replace(setup.fme, contact_model="rubber"))
    env = gymnasium.make("microhook/Hooking-v0", setup=setup)
    with pytest.raises(ValueError, match=r"fme\.contact_model.*'rubber'"):
        env.reset(seed=0)


def _descend_until_outcome(offset_xy, needle="demo"):
    """Straight down R's Z in 1 um steps from 100 um above the loop; the tip's depth below
    the loop's rest mid-plane when the outcome is declared."""
    env = gymnasium.make(
        "microhook/Hooking-v0", needle=needle, action_frame="R", noise=False, images=False
    )
    env.reset(seed=1)
    loop = env.unwrapped.scene.loop_center_R
    env.reset(seed=1, options={"tip_R": loop + np.array([offset_xy[0], offset_xy[1], -100.0])})
    for _ in range(400):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 1.0]))
        if terminated:
            return info["outcome"], info["tip_R"][2] - loop[2]
    raise AssertionError("no outcome")


def test_success_is_declared_150_um_past_the_mid_plane_and_a_miss_100_um_below():
    # The stage reads whole um, so each is declared at the first reading past its depth.
    outcome, depth = _descend_until_outcome((0.0, 0.0))
    assert outcome == SUCCESS and 150.0 <= depth < 151.0
    # Beside the electrode (across the thread, well clear of the ring): 100 um below the
    # loop's resting top face, half the 6 um thickness above its mid-plane.
    env = gymnasium.make("microhook/Hooking-v0", noise=False)
    env.reset(seed=1)
    across = env.unwrapped.scene.frame_axes[1] * 150.0
    outcome, depth = _descend_until_outcome((across[0], across[1]))
    assert outcome == MISSED and 97.0 < depth <= 98.0
