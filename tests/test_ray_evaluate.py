"""Evaluation on a Ray cluster (a local Ray instance started here) gives the rollouts of
the local worker processes, for the scripted expert and a policy whose run directory
reaches the workers only through Ray's object store."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

ray = pytest.importorskip("ray")
# Starting Ray and its workers takes 10 to 30 s on a busy 2-core machine.
pytestmark = pytest.mark.slow

from microhook.evaluate.bench import throwaway_run  # noqa: E402
from microhook.evaluate.cluster import evaluate_sweep, pack_run  # noqa: E402
from microhook.evaluate.rollout import RolloutConfig  # noqa: E402
from microhook.evaluate.runner import ControllerSpec, make_controller, run_rollouts  # noqa: E402

# 2 seeds x 2 setups, short rollouts: the expert moves every cycle, the throwaway policy
# about 10 um along C-Z per call.
JOBS = [
    ("standard", 100_000),
    ("standard", 100_001),
    ("new_angle", 100_000),
    ("new_angle", 100_001),
]
CONFIG = RolloutConfig(max_cycles=10)
TINY = {"input_size": 112, "dim": 32, "feedforward": 64, "heads": 4}


@pytest.fixture(scope="module")
def cluster():
    context = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield context
    ray.shutdown()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return throwaway_run(tmp_path_factory.mktemp("run"), **TINY)


def _same(rows, local, exact):
    assert [(r["setup"], r["seed"]) for r in rows] == JOBS
    for row, alone in zip(rows, local, strict=True):
        assert (row["outcome"], row["cycles"]) == (alone["outcome"], alone["cycles"])
        np.testing.assert_array_equal(row["positions_C"], alone["positions_C"])
        if exact:
            assert row == alone
        else:
            # Batched with other partners: the policy's outputs agree to float32 noise.
            np.testing.assert_allclose(row["progress"], alone["progress"], atol=1e-5)


@pytest.mark.parametrize("kind", ["expert", "policy"])
def test_a_sweep_on_ray_gives_the_local_rollouts(cluster, run, tmp_path, kind):
    # The run is moved away once Ray has its files: the workers cannot read it from disk.
    if kind == "policy":
        shipped = tmp_path / "shipped"
        shutil.copytree(run, shipped)
        spec = ControllerSpec("policy", str(shipped))
    else:
        spec = ControllerSpec("expert")
    # What each local worker process runs, here in this process.
    controller, batch_size = make_controller(spec, 2)
    local = run_rollouts(controller, JOBS, CONFIG, batch_size, None)
    seen = []
    sweep = {"a": (spec, JOBS), "b": (spec, JOBS[::-1])}
    if kind == "policy":
        files = pack_run(spec)
        assert set(files.files) == {"config.json", "norm_stats.json", "best/model.safetensors"}
    rows = evaluate_sweep(
        sweep,
        "auto",
        CONFIG,
        batch_size=2,
        progress=False,
        on_done=lambda key, done: seen.append((key, len(done))),
    )
    if kind == "policy":
        shutil.rmtree(shipped)
    _same(rows["a"], local, exact=kind == "expert")
    _same(rows["b"][::-1], local, exact=kind == "expert")
    assert sorted(seen) == [("a", 4), ("b", 4)]
    # The setups' scenes differ (not four copies of one rollout).
    assert len({tuple(map(tuple, r["positions_C"])) for r in rows["a"]}) > 1


def test_a_policy_run_must_have_its_files(tmp_path, run):
    partial = tmp_path / "partial"
    shutil.copytree(run, partial)
    (partial / "norm_stats.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"norm_stats.json: missing"):
        pack_run(ControllerSpec("policy", str(partial)))
    with pytest.raises(FileNotFoundError, match="no policy config"):
        pack_run(ControllerSpec("policy", str(tmp_path / "nothing")))


def test_evaluate_cli_on_a_running_cluster_writes_the_local_rollouts(cluster, tmp_path):
    from microhook.cli import main

    out = {where: tmp_path / where for where in ("local", "ray")}
    common = ["evaluate", "expert", "--per-setup", "1", "--max-cycles", "8", "--video"]
    assert main([*common, "--workers", "2", "--out", str(out["local"])]) == 0
    # A separate process connects to the cluster by its address, as a user would.
    subprocess.run(
        [sys.executable, "-m", "microhook.cli", *common, "--out", str(out["ray"]),
         "--ray", cluster.address_info["gcs_address"]],
        check=True,
        capture_output=True,
    )  # fmt: skip
    local, on_ray = (json.loads((out[w] / "rollouts.json").read_text()) for w in ("local", "ray"))
    assert on_ray == local and len(local) == 5
    for row in on_ray:
        assert (out["ray"] / "videos" / row["video"]).stat().st_size > 1000
    summary = json.loads((out["ray"] / "summary.json").read_text())
    assert summary["table"]["overall"]["rollouts"] == 5


def test_evaluate_cli_refuses_workers_with_ray(tmp_path, capsys):
    from microhook.cli import main

    code = main(["evaluate", "expert", "--ray", "auto", "--workers", "2", "--out", str(tmp_path)])
    assert code != 0 and "--workers: local worker processes only" in capsys.readouterr().err


def test_reproduce_evaluates_every_method_at_once_on_ray(cluster, run, tmp_path):
    from microhook.evaluate.runner import protocol_jobs
    from microhook.reproduce import PipelineOptions, _stage_evaluate

    out = tmp_path / "out"
    shutil.copytree(run, out / "runs" / "microhookact")
    args = PipelineOptions(
        out=out, rollouts_per_setup=1, max_cycles=6, ray=cluster.address_info["gcs_address"]
    )
    summary = _stage_evaluate(out, args)
    assert set(summary["seconds"]) == {"microhookact/paper", "expert/paper"}
    for name in ("microhookact", "expert"):
        assert summary[f"{name}/paper"]["overall"]["rollouts"] == 5
        assert (out / "results" / f"{name}_paper.source.json").is_file()
    # The expert's saved rows are the local worker's.
    jobs = protocol_jobs("paper", 1)
    controller, _ = make_controller(ControllerSpec("expert"), None)
    local = run_rollouts(controller, jobs, RolloutConfig(max_cycles=6), 1, None)
    assert json.loads((out / "results" / "expert_paper.json").read_text()) == local
    # A second run reuses what is saved: nothing is evaluated again.
    assert _stage_evaluate(out, args)["seconds"] == {}
