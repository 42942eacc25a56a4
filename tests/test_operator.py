"""The person-like operator benchmark: cells, the grid and its table."""

import json

import pytest

from microhook.demo.expert import ExpertConfig, ScriptedExpert
from microhook.demo.operator import OperatorCell, bench_contact, grid_table, play_cell
from microhook.sim.config import contact_fields
from microhook.sim.env import HookingEnv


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
