"""Evaluator: outcome detection on scripted controllers, metrics, Wilson intervals, Fisher's
exact test."""

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import fisher_exact

from microhook.control import ChunkOutput, Controller
from microhook.demo.expert import ExpertController
from microhook.evaluate.figures import (
    comparison_markdown,
    comparisons,
    table_one_markdown,
    table_two_markdown,
)
from microhook.evaluate.metrics import (
    attention_recall_focality,
    box_mask,
    fisher_exact_p,
    wilson_interval,
)
from microhook.evaluate.report import attention_metrics, table_two_rows
from microhook.evaluate.rollout import PREMATURE_STOP, RolloutConfig, rollout
from microhook.evaluate.runner import protocol_jobs, summarise
from microhook.sim.config import load_setup
from microhook.sim.contact import OUT_OF_VIEW, SUCCESS, TIME_LIMIT
from microhook.sim.optics import depth_of_field_um


class Scripted(Controller):
    """The same chunk on every call, ``executed_steps`` of them executed per call."""

    def __init__(self, chunk: np.ndarray, executed_steps: int = 2) -> None:
        super().__init__(executed_steps)
        self.chunk = chunk

    def predict_action_chunks(self, observations, rollouts):
        return [ChunkOutput(self.chunk) for _ in observations]


class Still(Scripted):
    """Never moves: a premature stop."""

    def __init__(self) -> None:
        super().__init__(np.zeros((10, 3)))


class Runaway(Scripted):
    """Moves sideways at full speed: the tip leaves the view."""

    def __init__(self) -> None:
        super().__init__(np.cumsum(np.tile([80.0, 0.0, 0.0], (10, 1)), axis=0))


def test_premature_stop_is_detected():
    result = rollout(Still(), "standard", 5)
    assert result.outcome == PREMATURE_STOP and not result.success
    assert result.cycles == RolloutConfig().stop_cycles


@pytest.mark.parametrize(
    ("um_per_cycle", "stopped"),
    # Over the 10-cycle window: 10 um moved, over the 2 um limit; 1 um, under it.
    [(1.0, False), (0.1, True)],
)
def test_the_premature_stop_rule_at_a_slow_and_a_very_slow_crawl(um_per_cycle, stopped):
    crawl = Scripted(np.cumsum(np.tile([um_per_cycle, 0.0, 0.0], (10, 1)), axis=0))
    result = rollout(crawl, "standard", 5, RolloutConfig(max_cycles=30))
    if stopped:
        assert result.outcome == PREMATURE_STOP and result.cycles == 10
    else:
        assert result.outcome == TIME_LIMIT and result.cycles == 30


def test_leaving_the_view_is_detected():
    result = rollout(Runaway(), "standard", 5)
    assert result.outcome == OUT_OF_VIEW


def test_the_expert_succeeds_and_only_two_steps_per_call_run():
    # Seed 100 000: one of the ~94 % of Standard takes the expert hooks (100 001 it bends).
    result = rollout(ExpertController(), "standard", 100_000)
    assert result.outcome == SUCCESS
    assert result.time_s == pytest.approx(result.cycles * 0.15)
    assert len(result.positions_R) == result.cycles + 1


def test_chunks_are_cumulative_and_two_steps_execute_per_call():
    calls = []

    class Recorder(Scripted):
        def predict_action_chunks(self, observations, rollouts):
            calls.append(observations[0]["info"]["position_R"])
            return super().predict_action_chunks(observations, rollouts)

    chunk = np.cumsum(np.tile([0.0, 0.0, 3.0], (10, 1)), axis=0)
    result = rollout(Recorder(chunk), "standard", 5, RolloutConfig(max_cycles=6))
    assert len(calls) == 3
    steps = np.diff(result.positions_C, axis=0)
    np.testing.assert_allclose(steps[:, 2], 3.0, atol=1.0)  # 3 um per cycle, not 3, 6, ...


def test_wilson_intervals_match_known_values():
    assert wilson_interval(29, 30) == pytest.approx((0.8333, 0.9941), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    low, high = wilson_interval(0, 5)
    assert low == 0.0 and high == pytest.approx(0.4345, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(6, 5)


def test_fisher_exact_matches_known_values():
    assert fisher_exact_p(3, 4, 1, 4) == pytest.approx(0.485714, abs=1e-6)  # the tea tasting
    assert fisher_exact_p(5, 5, 5, 5) == 1.0
    assert fisher_exact_p(10, 10, 0, 10) == pytest.approx(2 / 184756, rel=1e-9)
    assert fisher_exact_p(1, 4, 3, 4) == fisher_exact_p(3, 4, 1, 4)
    with pytest.raises(ValueError, match="successes_b"):
        fisher_exact_p(1, 5, 6, 5)
    with pytest.raises(ValueError, match="trials_a"):
        fisher_exact_p(0, 0, 1, 5)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_fisher_exact_agrees_with_scipy(data):
    n1, n2 = data.draw(st.integers(1, 40)), data.draw(st.integers(1, 40))
    a, b = data.draw(st.integers(0, n1)), data.draw(st.integers(0, n2))
    expected = fisher_exact([[a, n1 - a], [b, n2 - b]])[1]
    assert fisher_exact_p(a, n1, b, n2) == pytest.approx(min(expected, 1.0), rel=1e-9, abs=1e-12)


def test_comparisons_put_each_method_against_microhookact():
    def table(successes, rollouts):
        return {"overall": {"successes": successes, "rollouts": rollouts}}

    rows = comparisons({"microhookact": table(3, 4), "hlf": table(1, 4), "expert": table(4, 4)})
    assert list(rows) == ["hlf", "expert"]
    assert rows["hlf"]["fisher_p"] == pytest.approx(0.485714, abs=1e-6)
    assert rows["hlf"]["reference_successes"] == 3
    text = comparison_markdown(rows)
    assert "| HLF | 1/4 | 3/4 | +50.0 | 0.486 |" in text
    assert "| Scripted expert (reference) | 4/4 | 3/4 | -25.0 |" in text
    assert comparisons({"hlf": table(1, 4)}) == {}


def test_table_one_markdown_rows_from_hand_made_tables():
    def row(successes, rollouts, interval=(0.0, 1.0)):
        return {"successes": successes, "rollouts": rollouts, "wilson95": list(interval)}

    tables = {
        "microact3d": {
            "standard": row(7, 10),
            "hard_position": row(1, 5),
            "new_background": row(2, 5),
            "new_angle": row(3, 5),
            "new_fme": row(4, 5),
            "overall": {**row(17, 30, (0.39, 0.73)), "mean_time_s": 14.84},
        },
        "expert": {  # no paper row; a setup not run and no success
            "standard": row(0, 10),
            "overall": {**row(0, 10), "mean_time_s": None},
        },
    }
    assert table_one_markdown(tables).splitlines() == [
        "| Method | Standard | Hard Position | New Background | New Angle | New FME | Overall "
        "| Time (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        "| MicroACT-3D (measured) | 7/10 | 1/5 | 2/5 | 3/5 | 4/5 | 17/30 | 14.8 |",
        "| MicroACT-3D (paper) | 8/10 | 1/5 | 0/5 | 2/5 | 4/5 | 15/30 | 16.1 |",
        "| Scripted expert (reference) (measured) | 0/10 | – | – | – | – | 0/10 | – |",
    ]
    with_intervals = table_one_markdown(tables, intervals=True).splitlines()
    assert with_intervals[2] == (
        "| MicroACT-3D (measured) | 7/10 [0.00, 1.00] | 1/5 [0.00, 1.00] | 2/5 [0.00, 1.00] "
        "| 3/5 [0.00, 1.00] | 4/5 [0.00, 1.00] | 17/30 [0.39, 0.73] | 14.8 |"
    )
    assert len(with_intervals) == 4  # no paper rows beside intervals


def test_attention_metrics_on_hand_made_maps():
    truth = box_mask((10, 10), [np.array([0.0, 0.0, 4.0, 4.0])])  # 4x4 = 16 pixels
    assert truth.sum() == 16
    attention = np.zeros((10, 10))
    attention[0:2, 0:8] = 0.9  # 16 pixels, 8 of them on the truth
    recall, focality = attention_recall_focality(attention, truth)
    assert recall == pytest.approx(8 / 16) and focality == pytest.approx(8 / 16)
    recall, focality = attention_recall_focality(np.zeros((10, 10)), truth)
    assert recall == 0.0 and focality == 0.0
    recall, focality = attention_recall_focality(np.ones((10, 10)), truth)
    assert recall == 1.0 and focality == pytest.approx(0.16)


@dataclass
class Attended(ChunkOutput):
    attention: np.ndarray | None = None


class DescendingWithAttention(Scripted):
    """Descends along the optical axis at 60 um a cycle, so the tip passes through focus
    on every rollout. On frames with the tip in focus it attends to the tip's and the
    loop's boxes plus as many pixels outside them (recall 1, focality 1/2); on the
    others to nothing (recall and focality 0)."""

    def __init__(self) -> None:
        super().__init__(np.cumsum(np.tile([0.0, 0.0, 60.0], (10, 1)), axis=0))
        self.half_dof = depth_of_field_um(load_setup("standard").optics) / 2.0

    def predict_action_chunks(self, observations, rollouts):
        outputs = []
        for observation in observations:
            info = observation["info"]
            attention = np.zeros((384, 384))
            if abs(info["tip_defocus_um"]) < self.half_dof:
                truth = box_mask((384, 384), [info["tip_box"], info["loop_box"]])
                outside = np.flatnonzero(~truth)[: truth.sum()]
                attention[truth] = 1.0
                attention.flat[outside] = 1.0
            outputs.append(Attended(self.chunk, attention))
        return outputs


def test_attention_metrics_average_the_clear_tip_frames_of_closed_loop_rollouts():
    metrics = attention_metrics(DescendingWithAttention(), frames=6, max_cycles=60)
    assert metrics == {"recall": 1.0, "focality": 0.5, "frames": 6}


def test_table_two_names_the_presets_backbones_and_says_why_a_row_was_not_run():
    measured = {"recall": 0.9, "focality": 0.25, "frames": 50}
    empty = {"recall": None, "focality": None, "frames": 0}
    rows = table_two_rows("cpu", "cpu", measured, empty)
    assert list(rows) == [
        "DINOv2 ViT-S/14 (frozen; the cpu preset's ViT)",
        "EfficientNet-Lite0 (frozen; the cpu preset's CNN)",
        "ResNet-18 (learnable)",
        "DINOv3-ViT (learnable)",
        "ResNet-18 (frozen)",
    ]
    assert rows["EfficientNet-Lite0 (frozen; the cpu preset's CNN)"]["paper"] == (0.95, 0.21)
    assert "this run had none" in rows["DINOv3-ViT (learnable)"]["note"]
    assert (
        "the cpu preset's CNN is EfficientNet-Lite0, frozen"
        in (rows["ResNet-18 (learnable)"]["note"])
    )
    text = table_two_markdown(rows).splitlines()
    assert (
        text[2]
        == "| DINOv2 ViT-S/14 (frozen; the cpu preset's ViT) | 0.90 | 0.25 | 50 | 0.97 / 0.35 |"
    )
    # Run, but no frame had the tip in focus: not "not run".
    assert text[3] == (
        "| EfficientNet-Lite0 (frozen; the cpu preset's CNN) | no clear-tip frame | – | 0 "
        "| 0.95 / 0.21 |"
    )
    assert text[4] == "| ResNet-18 (learnable) | not run | not run | – | 0.99 / 0.21 |"

    rows = table_two_rows("paper", "cuda", measured, measured)
    assert list(rows) == [
        "DINOv3 ViT-B/16 (frozen; the paper preset's ViT)",
        "ResNet-18 (learnable; the paper preset's CNN)",
        "DINOv3-ViT (learnable)",
        "ResNet-18 (frozen)",
    ]
    assert rows["ResNet-18 (learnable; the paper preset's CNN)"]["paper"] == (0.99, 0.21)
    notes = " ".join(row.get("note", "") for row in rows.values())
    assert "GPU" not in notes and "cpu preset" not in notes
    assert (
        "this run had none"
        in table_two_rows("paper", "cpu", measured)["DINOv3-ViT (learnable)"]["note"]
    )


def test_protocols_and_summary():
    jobs = protocol_jobs("paper")
    assert len(jobs) == 30 and sum(s == "standard" for s, _ in jobs) == 10
    assert len(protocol_jobs("extended")) == 250
    assert len(protocol_jobs("paper", per_setup=1)) == 5
    rows = [
        {"setup": "standard", "success": True, "outcome": "success", "time_s": 10.0},
        {"setup": "standard", "success": False, "outcome": "fme_bent", "time_s": 30.0},
        {"setup": "new_fme", "success": True, "outcome": "success", "time_s": 12.0},
    ]
    table = summarise(rows)
    assert table["overall"]["successes"] == 2 and table["overall"]["mean_time_s"] == 11.0
    assert table["standard"]["failures"] == {"fme_bent": 1}
    # Rates and Wilson 95 % intervals, by hand: (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2))
    # / (1 + z^2/n).
    for name, rate, interval in (
        ("overall", 2 / 3, (0.20766, 0.93851)),
        ("standard", 1 / 2, (0.09453, 0.90547)),
        ("new_fme", 1.0, (0.20655, 1.0)),
    ):
        assert table[name]["rate"] == pytest.approx(rate)
        assert table[name]["wilson95"] == pytest.approx(interval, abs=1e-5)


def test_the_extended_protocol_holds_the_paper_protocol():
    from microhook.sim.protocols import protocol_rows

    extended = [{"setup": s, "seed": seed} for s, seed in reversed(protocol_jobs("extended"))]
    paper = protocol_rows(extended, "paper")
    assert [(r["setup"], r["seed"]) for r in paper] == protocol_jobs("paper")
    assert protocol_rows(extended, "paper", per_setup=1) == paper[:1] + [
        r for r in paper[10:] if r["seed"] == paper[0]["seed"]
    ]
    short = [r for r in extended if not (r["setup"] == "new_fme" and r["seed"] == 100_004)]
    with pytest.raises(ValueError, match=r"29 of the 30 .*'new_fme' seed 100004 and 0 more"):
        protocol_rows(short, "paper")


def test_evaluate_cli_writes_rollouts_summary_and_videos(tmp_path):
    import json

    import cv2

    from microhook.cli import main

    out = tmp_path / "eval"
    code = main(
        ["evaluate", "expert", "--protocol", "paper", "--per-setup", "1", "--max-cycles", "6",
         "--workers", "1", "--video", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    rollouts = json.loads((out / "rollouts.json").read_text())
    assert [r["setup"] for r in rollouts] == [s for s, _ in protocol_jobs("paper", 1)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["table"]["overall"]["rollouts"] == 5
    assert summary["executed_steps"] == 1  # the expert reacts every cycle
    assert "Standard" in (out / "summary.md").read_text()
    video = cv2.VideoCapture(str(out / "videos" / rollouts[0]["video"]))
    frames = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    assert frames == rollouts[0]["cycles"] + 1


def test_evaluate_cli_refuses_a_directory_that_is_not_a_run(tmp_path, capsys):
    from microhook.cli import main

    assert main(["evaluate", str(tmp_path), "--out", str(tmp_path / "o")]) != 0
    assert "not a training run" in capsys.readouterr().err


def test_the_expert_plays_with_the_operator_model_it_is_given():
    from microhook.demo.expert import ExpertConfig

    config = RolloutConfig(max_cycles=8)
    centred = rollout(ExpertController(), "standard", 100_000, config)
    default = rollout(ExpertController(ExpertConfig()), "standard", 100_000, config)
    aside = rollout(
        ExpertController(ExpertConfig(aim_offset_um=-40.0)), "standard", 100_000, config
    )
    np.testing.assert_array_equal(centred.positions_R, default.positions_R)
    assert not np.allclose(centred.positions_R, aside.positions_R)


def test_evaluate_cli_takes_operator_overrides_for_the_expert_only(tmp_path, capsys):
    import json

    from microhook.cli import main

    out = tmp_path / "eval"
    code = main(
        ["evaluate", "expert", "--per-setup", "1", "--max-cycles", "3", "--workers", "1",
         "--set", "aim_spread_um=4", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["expert"]["aim_spread_um"] == 4.0
    code = main(["evaluate", str(tmp_path), "--set", "aim_spread_um=4", "--out", str(out / "p")])
    assert code != 0 and "'expert' only" in capsys.readouterr().err
    assert not (out / "p").exists()


class Counting(Scripted):
    """Never moves, counting its calls."""

    def __init__(self, executed_steps: int) -> None:
        super().__init__(np.zeros((10, 3)), executed_steps)
        self.calls = 0

    def predict_action_chunks(self, observations, rollouts):
        self.calls += 1
        return super().predict_action_chunks(observations, rollouts)


@pytest.mark.parametrize("executed_steps, calls", [(1, 6), (2, 3), (3, 2)])
def test_the_policy_is_called_every_executed_steps_cycles(executed_steps, calls):
    config = RolloutConfig(max_cycles=6, stop_cycles=100)
    controller = Counting(executed_steps)
    result = rollout(controller, "standard", 100_000, config)
    assert result.cycles == 6 and controller.calls == calls
    # select_action: the same period, one step at a time from the queued chunk.
    moving = Counting(executed_steps)
    moving.chunk = np.cumsum(np.tile([1.0, 2.0, 3.0], (10, 1)), axis=0)
    moving.reset()
    steps = [moving.select_action({"image": None}) for _ in range(6)]
    assert moving.calls == calls
    np.testing.assert_allclose(steps, np.tile([1.0, 2.0, 3.0], (6, 1)))
    with pytest.raises(ValueError, match="executed_steps: expected at least 1"):
        Counting(0)


def test_evaluate_cli_runs_a_policy_with_the_executed_steps_it_is_given(
    tmp_path, monkeypatch, capsys
):
    import json

    import microhook.evaluate.cli as evaluate_cli
    from microhook.cli import main

    run = tmp_path / "run"
    run.mkdir()
    from microhook.policy.configuration_microhook import preset

    (run / "config.json").write_text(preset("cpu").replace(chunk=10).to_json())
    seen = []

    def fake_evaluate(spec, protocol, config, **kwargs):
        seen.append((spec.run, spec.executed_steps))
        row = {"setup": "standard", "seed": 100_000, "success": True, "outcome": "success"}
        return [row | {"cycles": 60, "time_s": 9.0, "positions_C": [[0.0, 0.0, 0.0]] * 61}]

    monkeypatch.setattr(evaluate_cli, "evaluate", fake_evaluate)
    out = tmp_path / "eval"
    assert main(["evaluate", str(run), "--executed-steps", "1", "--out", str(out)]) == 0
    assert seen == [(str(run), 1)]
    assert json.loads((out / "summary.json").read_text())["executed_steps"] == 1
    assert main(["evaluate", str(run), "--out", str(tmp_path / "paper")]) == 0
    assert seen[-1] == (str(run), 2)
    for bad in ("0", "11"):
        code = main(["evaluate", str(run), "--executed-steps", bad, "--out", str(out / bad)])
        assert code != 0 and "expected 1 to the run's chunk (10)" in capsys.readouterr().err
        assert not (out / bad).exists()
    code = main(["evaluate", "expert", "--executed-steps", "2", "--out", str(out / "e")])
    assert code != 0 and "policies only" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_cli_runs_on_a_named_contact_and_says_so(tmp_path):
    import json

    from microhook.cli import main

    outcomes = {}
    for contact in ("calibrated", "strict"):
        out = tmp_path / contact
        args = ["evaluate", "expert", "--per-setup", "1", "--workers", "1", "--out", str(out)]
        assert main([*args, "--contact", contact]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["contact"] == contact and summary["paired"] is False
        outcomes[contact] = summary["table"]["overall"]["successes"]
    # The person-like expert hooks on the calibrated contact and not on the strict one.
    assert outcomes["calibrated"] >= 4 and outcomes["strict"] <= 1, outcomes
