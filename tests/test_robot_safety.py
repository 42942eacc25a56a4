"""The safety envelope and the guarded stage: every limit refuses the command before the
stage sees it, stops the stage, and names itself in the reason; teleoperation and
calibration on a rig file move through it too."""

import collections
import dataclasses
import json
import os
import pty

import numpy as np
import pytest
import yaml
from hypothesis import event, given, settings
from hypothesis import strategies as st

from microhook.cli import main
from microhook.data.episode import read_episode
from microhook.demo.teleop import TeleopSession
from microhook.robot.calibrate import rotation_angle_deg
from microhook.robot.control_loop import SimulatedClock
from microhook.robot.rig import open_rig
from microhook.robot.rig_calibrate import StepwiseStage
from microhook.robot.rig_config import EnvelopeConfig, load_rig
from microhook.robot.rig_teleop import EnvelopedRig
from microhook.robot.safety import (
    GuardedStage,
    InjectedEstop,
    KeyboardEstop,
    SafetyEnvelope,
    SafetyStop,
)
from microhook.robot.sim_rig import SimRig
from robot_fakes import FakeStage, RecordingStage

LIMITS = EnvelopeConfig(
    box_min_um=(-100.0, -100.0, -50.0),
    box_max_um=(100.0, 100.0, 300.0),
    max_move_um=(25.0, 25.0, 25.0),
    max_depth_past_loop_um=150.0,
    max_duration_s=10.0,
)
START = np.array([1000.0, 2000.0, 500.0])
LOOP_PLANE = 700.0  # R-Z 850 deepest by the depth limit; the box stops at 800 first


def guarded(limits=LIMITS, clock=None, estop=None, stage=None):
    stage = stage or FakeStage(START)
    envelope = SafetyEnvelope(
        limits, loop_plane_z_um=LOOP_PLANE, clock=clock, estop=estop or InjectedEstop()
    )
    guard = GuardedStage(stage, envelope)
    envelope.arm(stage.position_R())
    return guard, stage


@pytest.mark.parametrize(
    ("delta", "reason"),
    [
        ([0.0, 0.0, 81.3], "envelope: max_move_um 25 exceeded on Z (81.3)"),
        ([-30.0, 0.0, 0.0], "envelope: max_move_um 25 exceeded on X (-30.0)"),
        ([0.0, np.nan, 0.0], "envelope: command is not finite on Y (nan)"),
        ([np.inf, 0.0, 0.0], "envelope: command is not finite on X (inf)"),
        ([1.0, 2.0], "envelope: command has shape (2,), expected 3 numbers (um)"),
    ],
)
def test_a_bad_command_never_reaches_the_stage(delta, reason):
    guard, stage = guarded()
    guard.move_relative(np.array([5.0, 0.0, 5.0]))
    with pytest.raises(SafetyStop) as stop:
        guard.move_relative(np.array(delta))
    assert stop.value.reason == reason
    assert len(stage.received) == 1 and stage.stops == 1
    # Halted: every later command is refused with the same reason, and never sent.
    with pytest.raises(SafetyStop) as again:
        guard.move_relative(np.zeros(3))
    assert again.value.reason == reason
    assert len(stage.received) == 1


def test_the_box_is_relative_to_the_start_and_stops_at_its_edge():
    guard, stage = guarded()
    for _ in range(4):
        guard.move_relative(np.array([25.0, 0.0, 0.0]))  # to X = start + 100: on the edge
    with pytest.raises(SafetyStop) as stop:
        guard.move_relative(np.array([1.0, 0.0, 0.0]))
    assert stop.value.reason == "envelope: workspace box [900, 1100] left on X (1101.0)"
    assert len(stage.received) == 4 and stage.stops == 1


def test_an_absolute_box_is_in_stage_readings():
    limits = EnvelopeConfig(
        box_frame="absolute",
        box_min_um=(0.0, 0.0, 0.0),
        box_max_um=(2000.0, 3000.0, 510.0),
        max_depth_past_loop_um=None,
    )
    stage = FakeStage(START)
    envelope = SafetyEnvelope(limits)
    guard = GuardedStage(stage, envelope)
    envelope.arm(START)
    guard.move_relative(np.array([0.0, 0.0, 10.0]))
    with pytest.raises(SafetyStop, match=r"box \[0, 510\] left on Z \(511.0\)"):
        guard.move_relative(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(SafetyStop, match=r"start position .* is outside"):
        SafetyEnvelope(limits).arm(np.array([0.0, 0.0, 600.0]))


def test_the_depth_limit_is_measured_from_the_loop_plane():
    limits = EnvelopeConfig(
        box_min_um=(-100.0, -100.0, -50.0),
        box_max_um=(100.0, 100.0, 1000.0),
        max_move_um=(25.0, 25.0, 25.0),
        max_depth_past_loop_um=150.0,
    )
    guard, stage = guarded(limits)
    # Start R-Z 500, loop plane 700: R-Z 850 is the deepest allowed.
    for _ in range(14):
        guard.move_relative(np.array([0.0, 0.0, 25.0]))
    with pytest.raises(SafetyStop) as stop:
        guard.move_relative(np.array([0.0, 0.0, 1.0]))
    assert stop.value.reason == "envelope: max_depth_past_loop_um 150 exceeded (151.0)"
    assert stage.position_R()[2] == 850.0
    with pytest.raises(ValueError, match="loop_plane_z_um"):
        SafetyEnvelope(limits)


def test_the_emergency_stop_and_the_duration_stop_the_motion():
    estop = InjectedEstop()
    guard, stage = guarded(estop=estop)
    guard.move_relative(np.array([1.0, 0.0, 0.0]))
    estop.press()
    with pytest.raises(SafetyStop, match="emergency stop pressed"):
        guard.move_relative(np.array([1.0, 0.0, 0.0]))
    assert len(stage.received) == 1 and stage.stops == 1

    clock = SimulatedClock()
    guard, stage = guarded(clock=clock.now)
    clock.advance(10.0)
    guard.move_relative(np.array([1.0, 0.0, 0.0]))
    clock.advance(0.01)
    with pytest.raises(SafetyStop, match=r"max_duration_s 10 exceeded \(10.01\)"):
        guard.move_relative(np.array([1.0, 0.0, 0.0]))
    assert len(stage.received) == 1 and stage.stops == 1


def test_a_stage_timeout_stops_the_stage_and_names_the_device():
    guard, stage = guarded(stage=FakeStage(START, fail_after=2))
    guard.move_relative(np.ones(3))
    guard.move_relative(np.ones(3))
    with pytest.raises(SafetyStop) as stop:
        guard.move_relative(np.ones(3))
    assert stop.value.reason == "stage: timeout (no reply from the controller within 200 ms)"
    assert stage.stops == 1


# The box reaches R-Z 900, past the depth limit's 850: on +Z the depth limit stops first,
# on X, Y and -Z the box.
DEEP_BOX = dataclasses.replace(LIMITS, box_max_um=(100.0, 100.0, 400.0))
# Often exactly 0 or the largest move, so that straight runs along one axis are common.
IN_LIMIT = st.one_of(st.sampled_from([0.0, 25.0, -25.0]), st.floats(-25.0, 25.0, width=32))
ANY = st.floats(allow_nan=True, allow_infinity=True, width=32)


@st.composite
def command_runs(draw):
    """Runs of one in-limit move repeated (so that straight runs reach the box's edges and
    the depth limit), and now and then any three floats (NaN, inf, too large)."""
    commands = []
    for _ in range(draw(st.integers(1, 4))):
        if draw(st.integers(0, 4)) == 0:
            commands.append(draw(st.tuples(ANY, ANY, ANY)))
        else:
            heading = draw(st.tuples(IN_LIMIT, IN_LIMIT, IN_LIMIT))
            commands += [heading] * draw(st.integers(1, 40))
    return commands


def stop_kind(reason):
    for kind in ("workspace box", "max_depth_past_loop_um", "max_move_um", "not finite"):
        if kind in reason:
            return kind
    raise AssertionError(reason)


def test_whatever_is_commanded_the_stage_stays_inside():
    stops = collections.Counter()

    @settings(max_examples=200, deadline=None, derandomize=True)
    @given(command_runs())
    def stays_inside(commands):
        guard, stage = guarded(DEEP_BOX)
        for command in commands:
            try:
                guard.move_relative(np.array(command, dtype=np.float64))
            except SafetyStop as stop:
                event(stop_kind(stop.reason))
                stops[stop_kind(stop.reason)] += 1
                break
        # The envelope checks the stage's reading plus the move, and the 1 um stage
        # rounds its reading: the position itself may pass a limit by half a um.
        slack = stage.resolution_um / 2
        position = START.copy()
        for delta in stage.received:
            assert np.isfinite(delta).all() and (np.abs(delta) <= 25.0).all()
            position = position + delta
            assert (np.abs(position[:2] - START[:2]) <= 100.0 + slack).all()
            assert -50.0 - slack <= position[2] - START[2] <= 400.0 + slack
            assert position[2] - LOOP_PLANE <= 150.0 + slack

    stays_inside()
    # The limits were reached, not only the per-command ones.
    assert stops["workspace box"] >= 5 and stops["max_depth_past_loop_um"] >= 5, stops


def test_the_keyboard_estop_reads_a_terminal_without_blocking():
    leader, follower = pty.openpty()
    with os.fdopen(follower, "r") as tty_in, KeyboardEstop(("space",), tty_in) as estop:
        assert KeyboardEstop.available(tty_in)
        assert not estop.pressed()  # nothing typed: returns at once
        os.write(leader, b"x")
        assert not estop.pressed()
        os.write(leader, b" ")
        assert estop.pressed() and estop.pressed()  # latched
    os.close(leader)
    with pytest.raises(ValueError, match="estop_keys: 'f1' cannot be read"):
        KeyboardEstop(("f1",))


# --- every command source goes through the envelope: teleoperation and calibration ---


def sim_rig_file(tmp_path, **envelope):
    path = tmp_path / "sim_rig.yaml"
    path.write_text(
        yaml.safe_dump({"sim": {"setup": "standard", "needle": "demo"}, "envelope": envelope})
    )
    return path


def test_teleop_on_a_rig_moves_through_the_envelope_and_ends_the_take_on_a_violation(tmp_path):
    limits = {"box_min_um": [-100, -100, -100], "box_max_um": [100, 100, 100], "max_move_um": 20}
    rig = EnvelopedRig(open_rig(load_rig(sim_rig_file(tmp_path, **limits))))
    rig.rig.stage = RecordingStage(rig.rig.stage)
    session = TeleopSession(
        rig, tmp_path / "takes", 0, step_sizes_um=(5.0, 10.0, 20.0), recorder_factory=rig.recorder
    )
    start = rig.stage.position_R()
    for _ in range(10):
        session.handle_key("right")  # C-X is R-X: 10 x 10 um to the box's edge
    assert not session.take_over
    message = session.handle_key("right")
    assert session.take_over and "workspace box" in message
    x = start[0]
    box = f"[{x - 100:.0f}, {x + 100:.0f}]"
    assert rig.outcome == f"safety_stop: envelope: workspace box {box} left on X ({x + 110:.1f})"
    assert len(rig.rig.stage.received) == 10 and rig.rig.stage.stops == 1
    session.handle_key("return")
    episode = read_episode(session.saved[0])
    assert episode.outcome.startswith("safety_stop: envelope: workspace box")
    assert episode.source == "teleop" and episode.gt is not None
    # Ten executed moves of 10 um, then the refused one recorded as no move.
    assert episode.command[:, 0].tolist() == [10.0] * 10 + [0.0, 0.0]
    # The next take re-arms the envelope on its own scene: moves are allowed again.
    session.handle_key("right")
    assert not session.take_over and len(rig.rig.stage.received) == 11


def test_microhook_teleop_takes_a_rig(tmp_path, monkeypatch):
    pressed = []

    class ScriptedWindow:
        def __init__(self, session, scale):
            self.session = session

        def run(self):
            pressed.append(self.session.handle_key("right"))
            self.session.handle_key("return")
            self.session.handle_key("escape")

    monkeypatch.setattr("microhook.demo.teleop_window.TeleopWindow", ScriptedWindow)
    monkeypatch.setattr("microhook.demo.teleop_window.import_pygame", lambda: None)
    out = tmp_path / "takes"
    path = sim_rig_file(tmp_path, max_move_um=20)
    assert main(["teleop", "--rig", str(path), "--out", str(out)]) == 0
    assert pressed == ["C +X 10 um"]
    assert read_episode(out / "episode_0000.h5").outcome == "operator_stop"


def test_calibration_on_a_rig_file_keeps_every_command_within_the_envelope(tmp_path):
    path = sim_rig_file(tmp_path, max_move_um=25)
    out = tmp_path / "calibration.json"
    assert main(["calibrate", "--rig", str(path), "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    truth = SimRig("standard", needle="demo")
    truth.reset(0)
    assert rotation_angle_deg(np.array(report["R_CR"]), truth.R_CR) < 0.5
    # 350 um reference shifts and 150 um pattern moves, in commands of at most 25 um.
    assert report["stage_commands"] > 2 * 350 / 25
    # The calibrated R_CR is what a rig file then loads.
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump({"sim": {}, "calibration": {"R_CR": out.name}}))
    np.testing.assert_allclose(load_rig(rig).calibration.R_CR, report["R_CR"])


def test_the_stepwise_stage_splits_long_moves_within_the_limit():
    guard, stage = guarded()
    StepwiseStage(guard, (25.0, 25.0, 25.0)).move_relative(np.array([0.0, 90.0, -40.0]))
    assert len(stage.received) == 4
    np.testing.assert_allclose(np.sum(stage.received, axis=0), [0.0, 90.0, -40.0])
    with pytest.raises(SafetyStop, match="not finite"):
        StepwiseStage(guard, (25.0, 25.0, 25.0)).move_relative(np.array([0.0, np.nan, 0.0]))


def test_teleop_refuses_an_envelope_smaller_than_the_smallest_step(tmp_path, capsys):
    path = sim_rig_file(tmp_path, max_move_um=0.5)
    assert main(["teleop", "--rig", str(path), "--out", str(tmp_path / "takes")]) == 2
    assert "field 'envelope.max_move_um': expected at least 1 um" in capsys.readouterr().err
