"""The simulator behind the rig interfaces: camera frames, stage moves, rollout end."""

import numpy as np
import pytest

from microhook.robot.interfaces import CameraInterface, StageInterface
from microhook.robot.sim_rig import RolloutEndedError, SimRig
from microhook.sim.contact import OUT_OF_VIEW


@pytest.fixture
def rig():
    rig = SimRig("standard")
    rig.reset(seed=2)
    return rig


def test_adapters_implement_the_interfaces(rig):
    assert isinstance(rig.camera, CameraInterface)
    assert isinstance(rig.stage, StageInterface)
    assert rig.camera.um_per_px == pytest.approx(2.3)
    assert rig.stage.resolution_um == 1.0


def test_first_grab_is_the_observation_then_fresh_exposures(rig):
    image, _, _, _, _ = rig.env.step(np.zeros(3))
    rig.camera.new_cycle()
    first = rig.camera.grab()
    assert first.dtype == np.uint8 and first.shape == (384, 384, 3)
    assert np.array_equal(first, image)
    first[:] = 0  # a copy: the env's frame is untouched
    assert rig.env.render().any()
    second = rig.camera.grab()
    # Same scene, new sensor noise: pixels differ, the mean hardly.
    assert not np.array_equal(second, image)
    assert abs(second.mean() - image.mean()) < 1.0


def test_large_moves_are_split_into_control_cycles(rig):
    start = rig.stage.position_R()
    cycle = rig.env.cycle
    rig.stage.move_relative(np.array([0.0, 250.0, -30.0]))  # max 120 um per cycle
    assert rig.env.cycle == cycle + 3
    np.testing.assert_allclose(rig.stage.position_R(), start + np.array([0.0, 250.0, -30.0]))
    rig.stage.move_relative(np.array([5.0, 0.0, 0.0]))
    assert rig.env.cycle == cycle + 4
    assert rig.info["cycle"] == rig.env.cycle


def test_moves_after_the_rollout_ended_are_refused(rig):
    for _ in range(20):
        rig.stage.move_relative(np.array([100.0, 0.0, 0.0]))
        if rig.done:
            break
    assert rig.done and rig.outcome == OUT_OF_VIEW
    with pytest.raises(RolloutEndedError, match="tip_out_of_view"):
        rig.stage.move_relative(np.zeros(3))
    rig.reset(seed=2)
    assert not rig.done and rig.outcome is None


def test_bad_moves_are_rejected(rig):
    with pytest.raises(ValueError, match="3 finite numbers"):
        rig.stage.move_relative(np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="3 finite numbers"):
        rig.stage.move_relative(np.array([np.nan, 0.0, 0.0]))


@pytest.mark.parametrize("setup", ["standard", "hard_position"])
def test_calibration_start_is_where_asked_and_above_the_loop(setup):
    rig = SimRig(setup)
    rig.reset_for_calibration(seed=1, u_px=192.0, v_px=134.0, clearance_um=300.0)
    u, v, _ = rig.env.camera.project(rig.stage.position_R())
    assert abs(u - 192.0) < 0.5 and abs(v - 134.0) < 0.5
    scene = rig.env.scene
    top = scene.loop_center_R[2] - scene.fme.config.thickness_um / 2.0
    assert rig.stage.position_R()[2] == pytest.approx(top - 300.0, abs=0.5)
    assert not rig.info["contact"]
