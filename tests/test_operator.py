"""The person-like operator benchmark: cells, the grid and its table."""

import json

import cv2
import numpy as np
import pytest

from microhook.demo.collect import command_to_camera
from microhook.demo.expert import ExpertConfig, ScriptedExpert
from microhook.demo.operator import (
    OperatorCell,
    alignment_checks,
    bench_contact,
    calibrate_contact,
    calibration_table,
    grid_table,
    pick_tolerance,
    play_cell,
    play_take,
    straight_down,
    switch_window,
)
from microhook.sim.config import contact_fields, load_setup
from microhook.sim.contact import FME_PUSHED, SUCCESS
from microhook.sim.env import HookingEnv
from microhook.sim.render import Renderer


def test_a_cell_counts_its_takes():
    result = play_cell(OperatorCell(2.0, 2, takes=2))
    assert result["takes"] == 2
    assert sum(result["outcomes"].values()) == 2
    assert result["successes"] == result["outcomes"].get("success", 0)


def test_an_operator_who_never_sees_the_contact_never_hooks():
    result = play_cell(OperatorCell(1e9, 0, takes=2))
    assert result["successes"] == 0


def test_bad_cells_are_rejected():
    with pytest.raises(ValueError, match="takes >= 1"):
        OperatorCell(2.0, 2, takes=0)
    with pytest.raises(ValueError, match="delay_cycles >= 0"):
        OperatorCell(2.0, -1, takes=3)


def test_the_bench_grid_and_its_table():
    grid = bench_contact(
        takes="1", headline_takes="2", cues="2", delays="0,2", workers="1", fme=json.dumps({})
    )
    assert [c["takes"] for c in grid["cells"]] == [1, 2]
    assert grid["fme"] == contact_fields("calibrated")
    lines = grid["table"].splitlines()
    assert lines[0] == "| cue (px) | 0 cycles | 2 cycles |"
    assert lines[2].startswith("| 2 | ")
    assert grid_table(grid) == grid["table"]


def test_the_image_cue_reads_the_loops_shift_through_the_lens():
    env = HookingEnv("standard")
    env.reset(seed=0)
    expert = ScriptedExpert(
        ExpertConfig(contact_cue="image", contact_cue_px=2.0), env.R_CR, env.setup.optics, 0
    )
    # Along C's Z the loop does not move in the image; across it, 2.3 um is one pixel.
    along_optical_axis = env.R_CR.T @ [0.0, 0.0, 10.0]
    assert expert.loop_shift_px(along_optical_axis) == pytest.approx(0.0, abs=1e-9)
    assert expert.loop_shift_px([4.6, 0.0, 0.0]) == pytest.approx(2.0)
    assert expert._sees_contact(env.R_CR.T @ [4.7, 0.0, 0.0])
    assert not expert._sees_contact(along_optical_axis)


def test_an_unknown_cue_is_rejected():
    with pytest.raises(ValueError, match="contact_cue"):
        ExpertConfig(contact_cue="telepathy")


def _loop_image_shift_px(renderer, scene, deflection_R) -> float:
    """The loop's shift in rendered frames (ECC translation on a 40 px window around it),
    the needle kept out of the window at its start position."""
    u, v, _ = scene.camera.project(scene.loop_center_R)
    c, r = round(float(u)), round(float(v))

    def window(deflection):
        image = renderer.render(scene.tip_start_R, np.asarray(deflection, float), 0)
        return image.astype(np.float32).mean(axis=2)[r - 20 : r + 20, c - 20 : c + 20]

    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    warp = np.eye(2, 3, dtype=np.float32)
    _, warp = cv2.findTransformECC(
        window(np.zeros(3)), window(deflection_R), warp, cv2.MOTION_TRANSLATION, criteria, None, 1
    )
    return float(np.hypot(*warp[:, 2]))


def test_the_image_cue_is_what_the_rendered_frames_show():
    """When the operator model says the loop has moved 2 px, it has, in the image."""
    env = HookingEnv("standard", needle="demo", noise=False)
    _, info = env.reset(seed=4)
    expert = ScriptedExpert(ExpertConfig(), env.R_CR, env.setup.optics, env.scene.entropy)
    cued = None
    while info["outcome"] is None:
        if expert.loop_shift_px(info["deflection_R"]) >= expert.config.contact_cue_px:
            cued = info["deflection_R"]
            break
        _, _, _, _, info = env.step(command_to_camera(env, expert.act(info)))
    assert cued is not None, "the take ended before the loop was seen to move"
    renderer = Renderer(env.scene, noise=False)
    seen = _loop_image_shift_px(renderer, env.scene, cued)
    assert seen == pytest.approx(expert.loop_shift_px(cued), abs=0.5)
    assert seen >= expert.config.contact_cue_px - 0.5
    # And in any direction of the deflection, including along R's Z (the drag).
    for deflection in ([4.6, 0.0, 0.0], [0.0, 5.3, 0.0], [0.0, 0.0, 9.2], [3.0, -3.0, 3.0]):
        assert _loop_image_shift_px(renderer, env.scene, deflection) == pytest.approx(
            expert.loop_shift_px(deflection), abs=0.5
        )


def test_after_a_press_the_operator_waits_until_it_can_see_it():
    env = HookingEnv("standard", needle="demo", images=False)
    _, info = env.reset(seed=2)
    delay = 2
    config = ExpertConfig(reaction_delay_cycles=delay, slip_probability=0.0)
    expert = ScriptedExpert(config, env.R_CR, env.setup.optics, env.scene.entropy)
    pressed: list[list[int]] = [[], []]
    cycle = 0
    while info["outcome"] is None and cycle < 400:
        command = expert.act(info)
        if command.frame == "C":
            for axis in range(2):
                if command.delta[axis]:
                    pressed[axis].append(cycle)
        _, _, _, _, info = env.step(command_to_camera(env, command))
        cycle += 1
    assert pressed[0] and pressed[1]
    for cycles in pressed:
        assert min(np.diff(cycles), default=delay + 1) > delay


def test_an_operator_who_never_switches_never_hooks():
    result = play_cell(OperatorCell(2.0, 2, takes=3, expert={"switch_lag_cycles": 400}))
    assert result["successes"] == 0


def test_a_late_switch_fails_where_the_persons_threads():
    person = play_cell(OperatorCell(2.0, 2, takes=8))
    late = play_cell(OperatorCell(2.0, 2, takes=8, expert={"switch_lag_cycles": 10}))
    assert person["successes"] >= 7
    assert late["successes"] <= 2


def test_the_operators_takes_do_not_depend_on_rendering():
    rendered = HookingEnv("standard", needle="eval")
    blind = HookingEnv("standard", needle="eval", images=False)
    for seed in (0, 1):
        assert play_take(rendered, seed, ExpertConfig()) == play_take(blind, seed, ExpertConfig())


def test_straight_down_through_the_centre_threads_and_outside_the_hole_presses():
    setup = load_setup("standard")
    assert straight_down(setup, "demo", 0.0, 0.0) == SUCCESS
    assert straight_down(setup, "eval", 5.0, 90.0) == FME_PUSHED
    checks = alignment_checks("standard", "demo", 1.75)
    assert checks["met"] and set(checks["outside"].values()) == {FME_PUSHED}


def test_the_switch_window_is_the_first_lag_under_half():
    def cell(lag, successes, takes=24):
        return {"expert": {"switch_lag_cycles": lag}, "successes": successes, "takes": takes}

    person = {"expert": {}, "successes": 99, "takes": 100}
    assert switch_window([cell(2, 20), cell(4, 12), cell(6, 11), cell(8, 2)], person) == 6
    assert switch_window([cell(2, 20), cell(4, 13)], person) is None
    assert switch_window([cell(2, 1)], {**person, "successes": 40}) == 0


def _row(tolerance, person, met):
    return {
        "tolerance": tolerance,
        "met": met,
        "needles": {"demo": {"person": {"successes": person}, "person_met": person >= 95}},
    }


def test_the_rule_picks_the_strictest_member_that_meets_the_targets():
    rows = [_row(3.0, 99, True), _row(1.0, 10, False), _row(2.0, 97, True), _row(1.5, 95, False)]
    assert pick_tolerance(rows) == {"tolerance": 2.0, "rule": "every target"}
    rows = [_row(1.0, 10, False), _row(1.5, 95, False), _row(2.0, 97, False)]
    assert pick_tolerance(rows) == {"tolerance": 1.5, "rule": "the person target"}
    rows = [_row(1.0, 10, False), _row(1.5, 90, False), _row(2.0, 90, False)]
    assert pick_tolerance(rows) == {"tolerance": 1.5, "rule": "the person's plateau"}


def test_the_calibration_sweep_and_its_table():
    calibration = calibrate_contact(
        tolerances=(1.0, 3.0),
        needles=("demo",),
        person_takes=2,
        window_takes=1,
        lags=(6,),
        workers=1,
        progress=False,
    )
    low, high = calibration["rows"]
    assert low["tolerance"] == 1.0 and high["tolerance"] == 3.0
    assert high["extended"]["takes"] == 250
    assert high["extended"]["successes"] > low["extended"]["successes"]
    assert low["needles"]["demo"]["late_switch"][0]["expert"] == {"switch_lag_cycles": 6}
    lines = calibration_table(calibration).splitlines()
    assert len(lines) == 4 and lines[2].startswith("| 1 | demo | ")
    assert calibration["default"]["tolerance"] in (1.0, 3.0)
