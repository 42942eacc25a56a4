"""Calibration of R_CR: tip localisation, the rotation fit, the simulated procedure, CLI."""

import json

import numpy as np
import pytest

from microhook.cli import main
from microhook.robot.calibrate import (
    CalibrationConfig,
    CalibrationError,
    calibrate,
    calibrate_simulated,
    fit_rotation,
    locate_tip,
    move_pattern,
    rotation_angle_deg,
    tilt_deg,
)
from microhook.robot.sim_rig import SimRig
from microhook.sim.geometry import rotation_camera_from_robot


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def test_move_pattern_is_isotropic_and_returns_home():
    poses = move_pattern(150.0)
    assert np.array_equal(poses[0], np.zeros(3)) and np.array_equal(poses[-1], np.zeros(3))
    centred = poses - poses.mean(axis=0)
    np.testing.assert_allclose(centred.T @ centred, 4 * 150.0**2 * np.eye(3), atol=1e-6)


def test_fit_rotation_recovers_a_rotation_from_image_motion():
    rng = np.random.default_rng(0)
    truth = random_rotation(rng)
    if truth[2, 2] < 0:
        truth = np.diag([1.0, -1.0, -1.0]) @ truth
    positions = 1000.0 + move_pattern(150.0)
    image = positions @ truth[:2].T + np.array([-40.0, 12.0])
    R, M, residuals = fit_rotation(positions, image)
    assert rotation_angle_deg(R, truth) < 1e-6
    np.testing.assert_allclose(M, truth[:2], atol=1e-9)
    assert np.abs(residuals).max() < 1e-9
    noisy = image + rng.normal(0.0, 0.5, image.shape)  # 0.5 um of localisation noise
    R, _, residuals = fit_rotation(positions, noisy)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert rotation_angle_deg(R, truth) < 0.5
    assert 0.2 < residuals.std() < 0.6


def test_fit_rotation_needs_three_dimensional_moves():
    positions = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    with pytest.raises(CalibrationError, match="three dimensions"):
        fit_rotation(positions, positions[:, :2])


def test_tip_localisation_does_not_depend_on_defocus():
    """Moves along R's Z change the tip's depth (and blur) by +-150 um: the located tip
    must follow the true projection to a fraction of a pixel."""
    rig = SimRig("standard", noise=False)
    rig.reset_for_calibration(seed=3, u_px=192.0, v_px=134.0, clearance_um=300.0)
    home = rig.stage.position_R()
    rig.stage.move_relative(np.array([-350.0, 0.0, 0.0]))
    background = rig.camera.grab()
    errors, blur = [], []
    for dz in (-150.0, -75.0, 0.0, 75.0, 150.0):
        rig.stage.move_relative(home + np.array([0.0, 0.0, dz]) - rig.stage.position_R())
        tip = locate_tip(rig.camera.grab(), background)
        truth = rig.env.camera.project(rig.stage.position_R())
        errors.append([tip.u_px - truth[0], tip.v_px - truth[1]])
        blur.append(rig.info["tip_blur_sigma_um"])
    errors = np.array(errors)
    assert max(blur) > 1.5 * min(blur)
    assert np.abs(errors[:, 0]).max() < 0.1
    assert np.ptp(errors[:, 1]) < 0.3  # v carries a constant, shape-given offset


def test_locate_tip_reports_images_it_cannot_use():
    rig = SimRig("standard", noise=False)
    rig.reset_for_calibration(seed=3, u_px=192.0, v_px=134.0, clearance_um=300.0)
    frame = rig.camera.grab()
    with pytest.raises(CalibrationError, match="no dark needle"):
        locate_tip(frame, frame)  # no needle against its own background
    rig.stage.move_relative(np.array([-380.0, 0.0, 0.0]))  # needle 25 px from the side
    side = rig.camera.grab()
    with pytest.raises(CalibrationError, match="image side"):
        locate_tip(side, frame)
    with pytest.raises(CalibrationError, match="bottom edge"):
        locate_tip(frame[::-1], side[::-1])  # upside down: the needle enters from the top


@pytest.mark.parametrize("tilt", [25.0])
def test_user_setup_with_another_tilt_is_recovered(tmp_path, tilt):
    setup = tmp_path / "tilt.yaml"
    setup.write_text(f"inherits: standard\nname: tilt{tilt:g}\noptics:\n  tilt_deg: {tilt}\n")
    report = calibrate_simulated(setup, seed=1)
    sim = report["simulation"]
    assert sim["image_noise"] and sim["true_tilt_deg"] == pytest.approx(tilt)
    assert sim["tilt_error_deg"] < 0.5
    assert sim["rotation_error_deg"] < 0.5
    assert report["residual_rms_px"] < 0.5


def test_cli_calibrates_the_standard_setup_and_writes_json(tmp_path, capsys):
    out = tmp_path / "calibration.json"
    assert main(["calibrate", "--setup", "standard", "--seed", "0", "--out", str(out)]) == 0
    assert "rotation error" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.json"]  # no temporary left
    R = np.array(report["R_CR"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    truth = rotation_camera_from_robot(np.deg2rad(30.0))
    assert rotation_angle_deg(R, truth) == pytest.approx(report["simulation"]["rotation_error_deg"])
    assert abs(report["tilt_deg"] - 30.0) < 0.5
    assert tilt_deg(R) == pytest.approx(report["tilt_deg"])
    assert report["simulation"]["image_noise"] is True
    assert len(report["frames"]) == 16
    assert all(abs(s - 1.0) < 0.01 for s in report["scale"])  # um_per_px confirmed


class MirroredCamera:
    """A camera whose image is flipped left-right (a mirror in the optical path)."""

    def __init__(self, camera):
        self.camera = camera
        self.um_per_px = camera.um_per_px

    def grab(self):
        return self.camera.grab()[:, ::-1]


def test_mirrored_image_is_refused():
    rig = SimRig("standard", noise=False)
    rig.reset_for_calibration(seed=0, u_px=192.0, v_px=134.0, clearance_um=300.0)
    with pytest.raises(CalibrationError, match="mirrored"):
        calibrate(MirroredCamera(rig.camera), rig.stage, CalibrationConfig(frames_per_pose=1))


def test_cli_reports_bad_input(tmp_path, capsys):
    assert main(["calibrate", "--setup", "nosuch", "--out", str(tmp_path / "c.json")]) == 2
    assert "nosuch" in capsys.readouterr().err
    missing = tmp_path / "missing" / "c.json"
    assert main(["calibrate", "--out", str(missing)]) == 2
    assert str(missing.parent) in capsys.readouterr().err
