"""``microhook diagnose crossing``: the in-plane miss where a descending point reaches the
loop's plane, on straight descents of known miss (the interpolation), on rows written as
``microhook evaluate`` writes them (the frame change), on the expert's own takes, and
the bad inputs."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from microhook.cli import main
from microhook.evaluate.crossing import (
    crossing_offset,
    crossings_of,
    format_table,
    rollout_crossings,
    summarize,
)
from microhook.sim.geometry import rotation_camera_from_robot

R_CR = rotation_camera_from_robot(np.deg2rad(30.0))
LOOP_R = np.array([80.0, -70.0, 40.0])


def descent(miss_xy, start_height, step, drift_xy=(0.0, 0.0), cycles=40):
    """A point coming straight down (R's Z + down) by ``step`` a cycle from
    ``start_height`` um above the loop, drifting ``drift_xy`` a cycle, so that it is
    ``miss_xy`` off the loop's centre where it reaches the loop's height."""
    t = np.arange(cycles, dtype=float)
    z = LOOP_R[2] - start_height + step * t
    at_plane = start_height / step
    xy = np.asarray(miss_xy) + np.outer(t - at_plane, drift_xy)
    tip = np.column_stack([LOOP_R[0] + xy[:, 0], LOOP_R[1] + xy[:, 1], z])
    return tip, np.tile(LOOP_R, (cycles, 1))


@settings(max_examples=60, deadline=None)
@given(
    miss=st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
    start=st.floats(5, 200),
    step=st.floats(0.5, 20),
    drift=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
)
def test_a_straight_descent_misses_by_its_offset_at_the_plane(miss, start, step, drift):
    cycles = int(start / step) + 3
    tip, loop = descent(miss, start, step, drift, cycles)
    assert crossing_offset(tip, loop) == pytest.approx(np.hypot(*miss), abs=1e-6)


def test_the_loop_is_taken_where_it_rests_before_the_needle_moves_it():
    tip, loop = descent((4.0, 0.0), 20.0, 2.0)
    loop[5:, 2] += 100.0  # pressed down with the needle from cycle 5: never reached
    loop[5:, 0] += 4.0  # and pushed sideways
    assert crossing_offset(tip, loop) == pytest.approx(4.0)


def test_a_point_that_never_reaches_the_plane_has_no_crossing():
    tip, loop = descent((1.0, 1.0), 200.0, 1.0, cycles=50)
    assert crossing_offset(tip, loop) is None


def test_mismatched_arrays_are_refused():
    with pytest.raises(ValueError, match=r"two \(T, 3\) arrays"):
        crossing_offset(np.zeros((4, 3)), np.zeros((5, 3)))


def rollout_row(setup, outcome, miss):
    tip_R, loop_R = descent(miss, 30.0, 3.0)
    return {
        "setup": setup,
        "outcome": outcome,
        "positions_C": (tip_R @ R_CR.T).tolist(),
        "loop_C": (loop_R @ R_CR.T).tolist(),
    }


def test_rollout_rows_are_turned_back_into_the_robot_frame(tmp_path):
    rows = [
        rollout_row("standard", "success", (1.0, 2.0)),
        rollout_row("standard", "fme_pushed", (8.0, 6.0)),
        rollout_row("new_angle", "fme_pushed", (0.0, 12.0)),
    ]
    (tmp_path / "rollouts.json").write_text(json.dumps(rows))
    crossings = crossings_of(tmp_path)
    assert [c.offset_um for c in crossings] == pytest.approx([np.sqrt(5.0), 10.0, 12.0])
    summary = summarize(crossings)
    assert summary["by_outcome"]["fme_pushed"]["median_um"] == pytest.approx(11.0)
    assert summary["by_setup"]["standard"]["takes"] == 2
    assert summary["no_crossing"] == 0


def test_a_take_that_hovers_is_told_by_its_heights(tmp_path, capsys):
    """A take that never comes down is summarised by where it started and the closest
    it came, apart from those that crossed."""
    hover_R, loop_R = descent((0.0, 0.0), 1500.0, 1.0, cycles=60)  # 59 um down in 60 cycles
    rows = [
        rollout_row("standard", "success", (1.0, 0.0)),
        {"setup": "new_background", "outcome": "time_limit",
         "positions_C": (hover_R @ R_CR.T).tolist(), "loop_C": (loop_R @ R_CR.T).tolist()},
    ]  # fmt: skip
    (tmp_path / "rollouts.json").write_text(json.dumps(rows))
    crossings = crossings_of(tmp_path)
    assert crossings[0].start_height_um == pytest.approx(30.0)
    assert crossings[0].closest_height_um < 0.0  # went on below the plane
    assert crossings[1].offset_um is None
    assert crossings[1].start_height_um == pytest.approx(1500.0)
    assert crossings[1].closest_height_um == pytest.approx(1441.0)
    summary = summarize(crossings)
    heights = summary["no_crossing_heights"]
    assert list(heights) == ["time_limit"]
    assert heights["time_limit"]["closest"]["median_um"] == pytest.approx(1441.0)
    assert summary["start_height_by_outcome"]["success"]["median_um"] == pytest.approx(30.0)
    text = format_table("eval", summary)
    assert "never down, time_limit: n=1, started 1500 um above the loop, came within 1441" in text


def test_rows_without_the_loop_name_the_field(tmp_path):
    row = rollout_row("standard", "success", (1.0, 0.0))
    del row["loop_C"]
    path = tmp_path / "rollouts.json"
    path.write_text(json.dumps([row]))
    with pytest.raises(ValueError, match=r"rollouts.json: row 0: field 'loop_C' missing"):
        rollout_crossings(path)


def test_the_experts_takes_come_down_within_the_hole(demos):
    summary = summarize(crossings_of(demos))
    assert summary["takes"] == 3 and summary["no_crossing"] == 0
    # Within the stepped tip's clearance (28 um in the built-in loop's 50 um hole).
    assert summary["overall"]["median_um"] < 11.0


def test_the_command_prints_and_writes_each_sources_summary(demos, tmp_path, capsys):
    (tmp_path / "eval").mkdir()
    rows = [rollout_row("standard", "success", (3.0, 4.0))]
    (tmp_path / "eval" / "rollouts.json").write_text(json.dumps(rows))
    out = tmp_path / "crossing.json"
    command = ["diagnose", "crossing", str(demos), str(tmp_path / "eval"), "--out", str(out)]
    assert main(command) == 0
    report = json.loads(out.read_text())
    assert report[str(tmp_path / "eval")]["overall"]["median_um"] == pytest.approx(5.0)
    assert "never at the loop's plane" in capsys.readouterr().out


def test_a_source_that_is_neither_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"expected a rollouts.json or a directory"):
        crossings_of(tmp_path / "missing")
