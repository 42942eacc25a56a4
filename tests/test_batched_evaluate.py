"""Batched evaluation: one policy call for a batch of frames gives each frame the output it
gets alone, lockstep rollouts give the results of one-at-a-time rollouts whatever their
batch, and ``evaluate``/``bench evaluate`` agree on both paths."""

import json

import numpy as np
import pytest
import torch

from microhook.control import ChunkOutput, Controller
from microhook.data.dataset import NormStats
from microhook.evaluate.bench import bench_evaluate
from microhook.evaluate.rollout import RolloutConfig, rollout, rollout_batch
from microhook.evaluate.runner import ControllerSpec, default_batch_size, protocol_jobs
from microhook.policy.backbones import backbone_for
from microhook.policy.backbones.base import seeded_init
from microhook.policy.configuration_microhook import preset
from microhook.policy.inference import Policy
from microhook.policy.modeling_microhook import build_model
from microhook.policy.untrained import throwaway_run
from microhook.sim.contact import OUT_OF_VIEW
from microhook.sim.env import HookingEnv

# The cpu preset's real backbone (the embedded DINOv2 ViT-S/14) at 112 px (8x8 tokens) and
# a narrow head: the cheapest real policy path.
TINY = {"input_size": 112, "dim": 32, "feedforward": 64, "heads": 4}


@pytest.fixture(scope="module")
def frames():
    """Frames of three setups, at the start and after two moves (different scenes, blur
    and needle positions)."""
    images = []
    for setup, seed in (("standard", 100_000), ("new_background", 100_001), ("new_fme", 7)):
        env = HookingEnv(setup, needle="eval")
        image, _ = env.reset(seed=seed)
        images.append(image)
        for _ in range(2):
            image, *_ = env.step(np.array([20.0, -10.0, 40.0]))
        images.append(image)
    return np.stack(images)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return throwaway_run(tmp_path_factory.mktemp("run"), **TINY)


def _policy(method):
    config = preset("cpu").replace(method=method, **TINY)
    backbone = backbone_for(config)
    with seeded_init(1):
        model = build_model(config, backbone.out_channels, backbone.grid_size())
    stats = NormStats((1.0, -2.0, 10.0), (3.0, 3.0, 5.0), 0.0, 1.0, 10, 300.0, ())
    return Policy(config, backbone, model, stats)


@pytest.mark.parametrize("method", ["microhookact", "hlf"])
def test_a_batch_gives_each_frame_the_output_it_gets_alone(frames, method):
    policy = _policy(method)
    alone = []
    for image in frames:
        policy.reset()
        alone.append(policy.predict_action_chunk({"image": image}))
    rollouts = list(range(len(frames)))
    for i in rollouts:
        policy.reset(i)
    batched = policy.predict_action_chunks([{"image": image} for image in frames], rollouts)
    assert len(batched) == len(frames)
    # A batch sums in another order: float32 noise through six ViT blocks (about 1e-5 on
    # tokens of order 1), far below the stages' 1 um steps in the chunk.
    for one, row in zip(alone, batched, strict=True):
        np.testing.assert_allclose(row.chunk, one.chunk, rtol=1e-5, atol=1e-4)
        assert row.stage == one.stage
        for name in ("attention", "centroid", "global_tokens", "local_tokens"):
            if getattr(one, name) is not None:
                np.testing.assert_allclose(getattr(row, name), getattr(one, name), atol=1e-4)
        for name in ("progress", "w_global", "w_local"):
            if getattr(one, name) is not None:
                assert getattr(row, name) == pytest.approx(getattr(one, name), abs=1e-4)
    if method == "hlf":
        # The stage is per rollout, kept between calls, and only moves forward; reset
        # starts a rollout's again at 0.
        assert policy.stages == {i: out.stage for i, out in enumerate(batched)}
        policy.stages[0] = 2
        again = policy.predict_action_chunks([{"image": image} for image in frames], rollouts)
        assert again[0].stage == 2
        assert all(out.stage >= before.stage for out, before in zip(again, batched, strict=True))
        policy.reset(0)
        assert policy.stages[0] == 0
    with pytest.raises(ValueError, match="rollouts: expected 6"):
        policy.predict_action_chunks([{"image": image} for image in frames], [0])
    with pytest.raises(ValueError, match=r"observation 'image': expected uint8 \(H, W, 3\)"):
        policy.predict_action_chunk({"image": frames})


class Scripted(Controller):
    """Rollout i moves sideways out of view (even i) or slowly down (odd i); records the
    rows of every call; ``job`` set: every rollout plays that job's moves (for a lone
    rollout, whose id is 0, to replay job i)."""

    def __init__(self, job=None):
        super().__init__(executed_steps=2)
        self.calls = []
        self.released = []
        self.job = job

    def forget(self, rollout):
        self.released.append(rollout)

    def predict_action_chunks(self, observations, rollouts):
        self.calls.append(list(rollouts))
        assert len(observations) == len(rollouts)
        assert all("image" in o and "info" in o for o in observations)
        return [self._chunk(i if self.job is None else self.job) for i in rollouts]

    @staticmethod
    def _chunk(i):
        step = [80.0, 0.0, 0.0] if i % 2 == 0 else [0.0, 0.0, 4.0]
        return ChunkOutput(np.cumsum(np.tile(step, (10, 1)), axis=0))


def test_lockstep_envs_drop_out_when_done_and_free_their_slot():
    jobs = [("standard", 100_000 + i) for i in range(5)]
    config = RolloutConfig(max_cycles=20)
    controller = Scripted()
    batched = rollout_batch(controller, jobs, 2, config)
    for i, (setup, seed) in enumerate(jobs):
        alone = rollout(Scripted(job=i), setup, seed, config)
        assert (batched[i].setup, batched[i].seed) == (setup, seed)
        assert batched[i].outcome == alone.outcome and batched[i].cycles == alone.cycles
        np.testing.assert_array_equal(batched[i].positions_R, alone.positions_R)
    assert batched[0].outcome == OUT_OF_VIEW and batched[1].cycles == 20
    assert max(len(rows) for rows in controller.calls) == 2
    # An ended rollout is never called again; the next job takes its slot.
    for i, result in enumerate(batched):
        assert sum(i in rows for rows in controller.calls) == -(-result.cycles // 2)
    first = {i: next(n for n, rows in enumerate(controller.calls) if i in rows) for i in range(5)}
    last = {i: max(n for n, rows in enumerate(controller.calls) if i in rows) for i in range(5)}
    assert first[0] == first[1] == 0 and first[2] == last[0] + 1
    assert sorted(controller.released) == list(range(5))  # each ended rollout's state freed
    with pytest.raises(ValueError, match="batch_size: expected at least 1"):
        rollout_batch(controller, jobs, 0, config)


def test_a_rollout_does_not_depend_on_its_batch(run):
    torch.set_num_threads(1)
    controller = ControllerSpec("policy", str(run)).build()
    jobs = [("standard", 100_000), ("hard_position", 100_001), ("new_angle", 100_002)]
    config = RolloutConfig(max_cycles=12)
    alone = [rollout(controller, setup, seed, config) for setup, seed in jobs]
    in_three = rollout_batch(controller, jobs, 3, config)
    reversed_in_two = rollout_batch(controller, jobs[::-1], 2, config)[::-1]
    for one, *others in zip(alone, in_three, reversed_in_two, strict=True):
        for other in others:
            assert (other.outcome, other.cycles) == (one.outcome, one.cycles)
            # Stage readings are whole um: float noise in a chunk only shows if it crosses
            # a rounding boundary, and did not here.
            np.testing.assert_array_equal(other.positions_R, one.positions_R)
            np.testing.assert_allclose(other.progress, one.progress, atol=1e-5)
    assert default_batch_size("cpu") == 8
    with pytest.raises(ValueError, match="no default batch size"):
        default_batch_size("mps")


def test_evaluate_writes_the_same_rollouts_batched_and_one_at_a_time(run, tmp_path, capsys):
    """The paper protocol's first seed of every setup, through the CLI, two workers."""
    from microhook.cli import main

    common = ["evaluate", str(run), "--per-setup", "1", "--max-cycles", "8", "--workers", "2"]
    assert main([*common, "--out", str(tmp_path / "batched")]) == 0
    assert main([*common, "--batch-size", "1", "--out", str(tmp_path / "alone")]) == 0
    batched, alone = (
        json.loads((tmp_path / name / "rollouts.json").read_text()) for name in ("batched", "alone")
    )
    assert [(r["setup"], r["seed"]) for r in batched] == protocol_jobs("paper", 1)
    for b, a in zip(batched, alone, strict=True):
        assert b.keys() == a.keys()
        assert (b["outcome"], b["cycles"], b["success"]) == (
            a["outcome"],
            a["cycles"],
            a["success"],
        )
        np.testing.assert_allclose(b["positions_C"], a["positions_C"], atol=1e-9)
        np.testing.assert_allclose(b["progress"], a["progress"], atol=1e-5)
    summaries = [
        json.loads((tmp_path / n / "summary.json").read_text()) for n in ("batched", "alone")
    ]
    assert summaries[0].keys() == summaries[1].keys()
    assert summaries[0]["table"] == summaries[1]["table"]
    capsys.readouterr()
    assert main([*common, "--batch-size", "0", "--out", str(tmp_path / "zero")]) != 0
    assert "--batch-size 0: expected at least 1" in capsys.readouterr().err


def test_bench_evaluate_measures_both_paths_on_a_given_run(run):
    result = bench_evaluate(run=str(run), rollouts="2", max_cycles="4", rounds="1", workers="1")
    assert result["run"] == str(run) and result["batch_size"] == 8
    assert result["rollouts"] == 2 and result["workers"] == 1 and result["max_cycles"] == 4
    assert result["unbatched_rollouts_per_s"] > 0 and result["batched_rollouts_per_s"] > 0
    assert result["ratio"] == pytest.approx(
        result["batched_rollouts_per_s"] / result["unbatched_rollouts_per_s"], rel=1e-2
    )
    assert result["same_outcomes"] is True
    assert result["backbone"] == "dinov2_vits14" and result["input_size"] == 112
    # Two rollouts on one worker: its batch is both of them.
    assert result["batch_per_worker"] == 2 and result["torch_threads_per_worker"] >= 1
    split = result["split_one_process"]
    assert split["unbatched"]["policy_frames"] == split["batched"]["policy_frames"]
    for path in split.values():
        assert path["cycles"] == result["cycles_total"]
        # A call every 2 cycles (the last one may execute 1).
        assert path["policy_frames"] == pytest.approx(path["cycles"] / 2, abs=2)
        assert 0 < path["policy_share"] < 1 and path["rest_ms_per_frame"] > 0
    with pytest.raises(ValueError, match="'rounds': expected at least 1"):
        bench_evaluate(run=str(run), rounds="0")
