"""End to end: collect, train, evaluate and report, on a tiny scale (the real pipeline).

The pipelines start from the session's three demonstrations (``conftest.demos``, what the
collect stage would make) and share the session's feature cache."""

import json
import shutil

import pytest

from microhook.cli import main

# The preset's ViT on a 112 px input (8x8 tokens, a quarter of the preset's cost) and a
# narrow transformer: these tests are about the pipeline, not the backbone
# (tests/test_backbones.py) or the policy's size (tests/test_train_scale.py).
SMALL_POLICY = ("--set", "input_size=112", "--set", "dim=64", "--set", "feedforward=128",
                "--set", "heads=4")  # fmt: skip


@pytest.mark.slow
def test_reproduce_tiny_end_to_end(tmp_path, demos):
    out = tmp_path / "out"
    shutil.copytree(demos, out / "demos")  # reproduce keeps them (collecting: below)
    args = [
        "reproduce",
        "--out",
        str(out),
        "--episodes",
        "3",
        "--epochs",
        "1",
        "--val-episodes",
        "1",
        "--rollouts-per-setup",
        "1",
        "--max-cycles",
        "12",
        *SMALL_POLICY,
        "--stages",
        "collect",
        "train",
        "evaluate",
        "report",
    ]
    assert main(args) == 0
    results = json.loads((out / "results.json").read_text())
    table = results["table_I_paper_protocol"]["microhookact"]
    assert table["overall"]["rollouts"] == 5
    assert results["training_seconds"]["microhookact"] > 0
    run_config = json.loads((out / "runs" / "microhookact" / "config.json").read_text())
    assert run_config["input_size"] == 112  # --set reached the trained config
    evaluated = json.loads((out / "stages" / "evaluate.done").read_text())
    assert set(evaluated["seconds"]) == {"microhookact/paper", "expert/paper"}
    assert set(table) == {
        "standard",
        "hard_position",
        "new_background",
        "new_angle",
        "new_fme",
        "overall",
    }
    report = (out / "report.md").read_text()
    assert "Ours (MicroHookACT) (measured)" in report and "(paper)" in report
    for figure in ("trajectories_C.png", "aligned_endpoints.png", "rollout_attention_progress.png"):
        assert (out / "figures" / figure).stat().st_size > 10_000
    page = (out / "report.html").read_text()  # Table I and both methods' 5 rollouts
    assert "Ours (MicroHookACT) (paper)" in page and page.count('<tr class="rollout"') == 10
    # A finished stage is not redone: a second run only reports that.
    assert main(args) == 0
    assert (out / "stages" / "train.done").exists()
    # A redone report lists the stages finished before it, not its own earlier time.
    assert main([*args[: args.index("--stages")], "--stages", "report", "--redo", "report"]) == 0
    report = (out / "report.md").read_text()
    assert "- train: " in report and "- report: " not in report
    # Rollouts saved with other settings are not reused; the same ones are.
    source = json.loads((out / "results" / "microhookact_paper.source.json").read_text())
    assert source["controller"].startswith("sha256:") and source["max_cycles"] == 12
    shorter = [*args[: args.index("--max-cycles") + 1], "10", "--stages", "evaluate"]
    assert main(shorter) == 0
    evaluated = json.loads((out / "stages" / "evaluate.done").read_text())
    assert set(evaluated["seconds"]) == {"microhookact/paper", "expert/paper"}
    assert main([*shorter, "--redo", "evaluate"]) == 0
    assert json.loads((out / "stages" / "evaluate.done").read_text())["seconds"] == {}
    # The trained policy runs under the expert's watch; its report lists every rollout.
    corrections = tmp_path / "corrections"
    run = str(out / "runs" / "microhookact")
    argv = ["correct", run, "--out", str(corrections), "--rollouts", "2", "--workers", "1"]
    assert main([*argv, "--max-cycles", "12", "--set", "misaligned_um=9.5"]) == 0
    report = json.loads((corrections / "corrections_seed50000.json").read_text())
    assert [r["seed"] for r in report["rollout_rows"]] == [50_000, 50_001]
    assert report["intervention"]["misaligned_um"] == 9.5
    assert report["saved"] == len(list(corrections.glob("correction_*.h5")))


@pytest.mark.slow
def test_reproduce_all_methods_trains_side_by_side(tmp_path, demos):
    """--all-methods: every baseline and the CNN variant train (two at a time on two
    cores), are evaluated, and make Table I and Table II."""
    out = tmp_path / "out"
    shutil.copytree(demos, out / "demos")
    args = ["reproduce", "--out", str(out), "--all-methods", "--episodes", "3", "--epochs", "1",
            "--val-episodes", "1", "--rollouts-per-setup", "1", "--max-cycles", "8",
            "--table-two-frames", "5", *SMALL_POLICY,
            "--stages", "collect", "train", "evaluate", "report"]  # fmt: skip
    assert main(args) == 0
    trained = json.loads((out / "stages" / "train.done").read_text())
    methods = ["microhookact", "microhookact_noadapt", "dinov3act", "microact3d", "hlf"]
    for method in [*methods, "microhookact_cnn"]:
        assert trained[method]["final"]["epoch"] == 1
        assert (out / "runs" / method / "best" / "model.safetensors").exists()
    results = json.loads((out / "results.json").read_text())
    assert set(results["table_I_paper_protocol"]) == {*methods, "expert"}
    assert results["table_II"] is not None
    compared = results["comparisons_with_microhookact"]["paper"]
    assert set(compared) == {*methods[1:], "expert"}
    assert all(0.0 < row["fisher_p"] <= 1.0 for row in compared.values())
    report = (out / "report.md").read_text()
    assert "Table II" in report and "MicroHookACT against each method" in report
    causes = report.split("Failure causes (paper protocol):\n\n")[1].split("\n\n")[0]
    assert causes.startswith("- microhookact: ") and "{" not in causes


@pytest.mark.slow
def test_stage_markers_record_their_scope(tmp_path, capsys):
    """A stage finished for one scope is not taken as done for another, and rerunning
    collect keeps the demonstrations it already has."""
    out = tmp_path / "out"
    base = ["reproduce", "--out", str(out), "--stages", "collect"]
    assert main([*base, "--episodes", "1"]) == 0
    demos = sorted((out / "demos").glob("episode_*.h5"))
    stamps = [p.stat().st_mtime_ns for p in demos]
    marker = json.loads((out / "stages" / "collect.done").read_text())
    assert marker["scope"] == {"episodes": 1}
    capsys.readouterr()
    assert main([*base, "--episodes", "1"]) == 0
    assert "already done" in capsys.readouterr().out
    # A marker without a scope (an older version's) is rerun; the demos are kept.
    marker.pop("scope")
    (out / "stages" / "collect.done").write_text(json.dumps(marker))
    assert main([*base, "--episodes", "1"]) == 0
    assert "keeping the 1 demonstration in" in capsys.readouterr().out
    assert [p.stat().st_mtime_ns for p in demos] == stamps
    # So is an unreadable one (a half-written file, say), with a message.
    (out / "stages" / "collect.done").write_text("{not json")
    assert main([*base, "--episodes", "1"]) == 0
    assert "unreadable" in capsys.readouterr().out
    assert [p.stat().st_mtime_ns for p in demos] == stamps
    # Another scope runs the stage again.
    assert main([*base, "--episodes", "2"]) == 0
    assert len(list((out / "demos").glob("episode_*.h5"))) == 2
    final = json.loads((out / "stages" / "collect.done").read_text())
    assert final["scope"] == {"episodes": 2} and final["runs"] == 2
    assert final["total_wall_time_s"] > final["wall_time_s"]


def test_train_scope_grows_with_all_methods():
    import argparse

    from microhook.reproduce import PipelineOptions, add_parser, method_config, stage_scope

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    plain = PipelineOptions.from_namespace(parser.parse_args(["reproduce"]))
    every = PipelineOptions.from_namespace(parser.parse_args(["reproduce", "--all-methods"]))
    assert plain == PipelineOptions(stages=plain.stages)  # the parser's defaults are these
    assert stage_scope("train", plain)["methods"] == ["microhookact"]
    assert "microhookact_cnn" in stage_scope("train", every)["methods"]
    assert stage_scope("evaluate", plain) != stage_scope("evaluate", every)
    # --set reaches every method's config and the scope of the stages it changes; without
    # it the scope is what older markers recorded.
    small = PipelineOptions.from_namespace(
        parser.parse_args(["reproduce", "--set", "input_size=112", "--table-two-frames", "5"])
    )
    assert small.policy_overrides == ("input_size=112",)
    for stage in ("train", "correct", "evaluate", "report"):
        assert stage_scope(stage, small)["overrides"] == ["input_size=112"]
        assert "overrides" not in stage_scope(stage, plain)
    assert stage_scope("report", small)["table_two_frames"] == 5
    assert "table_two_frames" not in stage_scope("report", plain)
    assert method_config("microact3d", "cpu", small.policy_overrides).input_size == 112
    assert method_config("microact3d", "cpu").backbone == "efficientnet_lite0"


def test_extended_evaluation_gives_the_paper_protocol_its_rollouts(tmp_path, monkeypatch):
    """With --extended each controller runs the extended protocol once; its paper
    protocol is the extended rollouts of the paper's seeds, saved as its own entry."""
    import microhook.evaluate.runner as runner
    import microhook.reproduce as reproduce
    from microhook.sim.protocols import protocol_jobs

    ran: list[tuple[str, int]] = []

    def fake_evaluate(spec, protocol, config, jobs):
        ran.append((protocol, len(jobs)))
        return [
            {"setup": setup, "seed": seed, "success": seed % 3 == 0, "time_s": 12.0,
             "outcome": "success" if seed % 3 == 0 else "fme_pushed", "who": spec.kind}
            for setup, seed in jobs
        ]  # fmt: skip

    monkeypatch.setattr(runner, "evaluate", fake_evaluate)
    monkeypatch.setattr(reproduce, "_controller_id", lambda spec: spec.kind)
    options = reproduce.PipelineOptions(out=tmp_path, extended=True)
    summary = reproduce._stage_evaluate(tmp_path, options)
    assert ran == [("extended", 250), ("extended", 250)]  # MicroHookACT, the expert
    for name in ("microhookact", "expert"):
        paper = json.loads((tmp_path / "results" / f"{name}_paper.json").read_text())
        assert [(r["setup"], r["seed"]) for r in paper] == protocol_jobs("paper")
        assert summary[f"{name}/paper"]["overall"]["successes"] == sum(r["success"] for r in paper)
        assert (tmp_path / "results" / f"{name}_paper.source.json").is_file()
    assert "microhookact/paper" not in summary["seconds"]
    # A rerun reuses both protocols' saved rollouts; without --extended, the paper ones.
    ran.clear()
    reproduce._stage_evaluate(tmp_path, options)
    reproduce._stage_evaluate(tmp_path, reproduce.PipelineOptions(out=tmp_path))
    assert ran == []


@pytest.mark.slow
def test_reproduce_with_corrections_evaluates_the_last_round(tmp_path, demos):
    """--corrections 2: each round corrects the previous round's policy, adds the takes
    to the previous round's data and fine-tunes from it; the last round is evaluated.
    A policy trained this little is not taken over within 12 cycles (it was not within
    40 either): this test is about the rounds, tests/test_corrections.py about take-overs."""
    from microhook.policy.backbones.base import file_sha256

    out = tmp_path / "out"
    shutil.copytree(demos, out / "demos")
    args = ["reproduce", "--out", str(out), "--episodes", "3", "--epochs", "1",
            "--val-episodes", "1", "--rollouts-per-setup", "1", "--max-cycles", "12",
            "--corrections", "2", "--correction-rollouts", "2",
            "--correction-epochs", "1", *SMALL_POLICY]  # fmt: skip
    stages = ["--stages", "collect", "train", "correct", "evaluate", "report"]
    assert main([*args, *stages]) == 0
    rounds = [out / "data" / f"microhookact_round{r}" for r in (1, 2)]
    for r, data in enumerate(rounds, start=1):
        assert len(list(data.glob("episode_*.h5"))) == 3
        record = json.loads((data / "round.json").read_text())
        previous = "runs/microhookact" if r == 1 else "runs/microhookact_round1"
        weights = out / previous / "best" / "model.safetensors"
        assert record["policy"] == previous
        assert record["controller"] == "sha256:" + file_sha256(weights)
        report = json.loads((data / f"corrections_seed{50_000 + 1000 * (r - 1)}.json").read_text())
        assert len(report["rollout_rows"]) == 2
        init = json.loads((out / "runs" / f"microhookact_round{r}" / "init_from.json").read_text())
        assert init["run"] == str(out / previous)
    first, second = ({p.name for p in d.glob("correction_*.h5")} for d in rounds)
    assert first <= second
    last = out / "runs" / "microhookact_round2" / "best" / "model.safetensors"
    source = json.loads((out / "results" / "microhookact_paper.source.json").read_text())
    assert source["controller"] == "sha256:" + file_sha256(last)
    results = json.loads((out / "results.json").read_text())
    assert results["evaluated_runs"]["microhookact"] == "runs/microhookact_round2"
    report = (out / "report.md").read_text()
    assert "Not the paper's protocol" in report and "microhookact_round2" in report
    # Redone, the rounds whose policy has not changed are kept, not made again.
    stamp = (rounds[0] / "round.json").stat().st_mtime_ns
    assert main([*args, "--stages", "correct", "--redo", "correct"]) == 0
    assert (rounds[0] / "round.json").stat().st_mtime_ns == stamp


def test_pipeline_options_refuse_bad_values_by_name(capsys):
    import dataclasses

    import pytest

    from microhook.cli import main
    from microhook.reproduce import PipelineOptions

    options = PipelineOptions()
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.episodes = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="--episodes 0: expected at least 1"):
        PipelineOptions(episodes=0)
    with pytest.raises(ValueError, match="--max-cycles 0: expected at least 1"):
        PipelineOptions(max_cycles=0)
    with pytest.raises(ValueError, match="stage 'deploy'"):
        PipelineOptions(redo=("deploy",))
    with pytest.raises(ValueError, match="--set 'no_such_field=1': expected KEY=VALUE"):
        PipelineOptions(policy_overrides=("no_such_field=1",))
    with pytest.raises(ValueError, match="--table-two-frames 0: expected at least 1"):
        PipelineOptions(table_two_frames=0)
    assert main(["reproduce", "--corrections", "-1"]) == 2
    assert "--corrections -1: expected at least 0" in capsys.readouterr().err
