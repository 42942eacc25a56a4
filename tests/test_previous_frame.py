"""MicroHookACT with the previous frame (``microhookact_t``, ours, not the paper's): the
training data's previous frames (same episode, t - gap clamped to its start, the same
augmentation), the policy's memory of the previous call, the model's use of the change,
its registry entry and a tiny training whose run reloads."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from microhook.data.augment import AugmentedFrames, AugmentSpec
from microhook.data.dataset import DatasetConfig, EpisodeDataset, NormStats
from microhook.policy.configuration_microhook import PRESETS, PolicyConfig
from microhook.policy.inference import Policy
from microhook.policy.methods import BY_NAME, registered
from microhook.policy.modeling_microhook import build_model
from microhook.train.trainer import LossModule, SplitData, SplitFrames, previous_rows

GAP = 2
SMALL = PolicyConfig(dim=32, heads=4, feedforward=64, latent_dim=8, dropout=0.0, local_size=3)
TEMPORAL = SMALL.replace(previous_frame_gap=GAP)
CHANNELS, GRID = 6, (6, 6)


def _targets(frames_per_episode: list[int]) -> dict[str, np.ndarray]:
    """Targets of consecutive episodes with these frame counts, in EpisodeDataset order."""
    episode = np.concatenate([np.full(n, e) for e, n in enumerate(frames_per_episode)])
    frame = np.concatenate([np.arange(n) for n in frames_per_episode])
    n = len(frame)
    return {
        "actions": np.zeros((n, 10, 3), np.float32),
        "action_mask": np.ones((n, 10), bool),
        "progress": np.zeros(n, np.float32),
        "stage": np.zeros(n, np.int64),
        "episode": episode,
        "frame": frame,
    }


STATS = NormStats((0.0,) * 3, (1.0,) * 3, 0.0, 1.0, 10, 300.0, ())


def test_previous_rows_stay_in_the_episode_and_clamp_at_its_start():
    rows = previous_rows(_targets([4, 3]), GAP)
    # episode 0 is rows 0-3, episode 1 rows 4-6: its first two frames read its frame 0
    np.testing.assert_array_equal(rows, [0, 0, 0, 1, 4, 4, 4])
    np.testing.assert_array_equal(previous_rows(_targets([4, 3]), 1), [0, 0, 1, 2, 4, 4, 5])
    shuffled = {k: v[::-1].copy() for k, v in _targets([4, 3]).items()}
    with pytest.raises(ValueError, match="'episode' and 'frame'"):
        previous_rows(shuffled, GAP)
    with pytest.raises(ValueError, match="field 'episode' missing"):
        previous_rows({"frame": np.arange(3)}, GAP)


def test_the_demonstrations_previous_rows_are_frame_t_minus_the_gap(demos):
    targets = EpisodeDataset(demos, "train", DatasetConfig(val_episodes=1)).targets()
    rows = previous_rows(targets, GAP)
    episode, frame = targets["episode"], targets["frame"]
    assert len(np.unique(episode)) == 2
    np.testing.assert_array_equal(episode[rows], episode)
    np.testing.assert_array_equal(frame[rows], np.maximum(frame - GAP, 0))


def _coded(n: int, offset: float) -> np.ndarray:
    """(n, 1, 1, 1) features whose value is ``offset`` + the row."""
    return (offset + np.arange(n, dtype=np.float32)).reshape(n, 1, 1, 1)


def test_a_split_gives_each_copy_its_previous_frames_features():
    targets = _targets([4, 3])
    n = len(targets["frame"])
    clean, augmented, paired = _coded(n, 0), _coded(n, 100), _coded(n, 200)
    split = SplitData(targets, STATS, [clean, augmented], previous_gap=GAP, previous=[paired])
    rows, copies = np.array([6, 3, 1, 5]), np.array([0, 1, 0, 1])
    batch = split.batch(rows, copies)  # sorted by row: 1 (clean), 3 (aug), 5 (aug), 6 (clean)
    assert batch.features.flatten().tolist() == [1, 103, 105, 6]
    # clean rows read their own copy's frame t - 2 (row 1 clamps to row 0, row 6 is
    # frame 2 of episode 1: row 4); augmented rows read the paired array's row t
    assert batch.previous_features.flatten().tolist() == [0, 203, 205, 4]
    plain = SplitData(targets, STATS, [clean, augmented]).batch(rows, copies)
    assert plain.previous_features is None and plain.previous_images is None
    with pytest.raises(ValueError, match="previous: expected the previous frames of each of"):
        SplitData(targets, STATS, [clean, augmented], previous_gap=GAP)


class _Frames:
    """A frames source of constant images whose pixels are ``offset`` + the frame."""

    def __init__(self, n: int, offset: int) -> None:
        self.n, self.offset = n, offset

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> np.ndarray:
        return np.full((4, 4, 3), self.offset + i, dtype=np.uint8)


class _MeanBackbone(nn.Module):
    """A stand-in backbone: (B, 3, H, W) uint8 -> the mean colour on a 6x6 grid, twice."""

    learnable = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = nn.functional.adaptive_avg_pool2d(x.float(), GRID)
        return torch.cat([pooled, pooled], dim=1)


def test_without_the_cache_the_backbone_sees_both_frames_of_a_row():
    targets = _targets([4, 3])
    clean = SplitFrames([_Frames(4, 0), _Frames(3, 10)])
    augmented = SplitFrames([_Frames(4, 100), _Frames(3, 110)])
    paired = SplitFrames([_Frames(4, 200), _Frames(3, 210)])
    split = SplitData(
        targets, STATS, frames=[clean, augmented], previous_gap=GAP, previous=[paired]
    )
    batch = split.batch(np.array([3, 6]), np.array([1, 0]))
    assert batch.features is None and batch.previous_features is None
    assert batch.images[:, 0, 0, 0].tolist() == [103, 12]
    assert batch.previous_images[:, 0, 0, 0].tolist() == [203, 10]

    seen = {}

    class Spy(nn.Module):
        def forward(self, inputs):
            seen.update(inputs)
            return torch.zeros(()), {}

    LossModule(Spy(), _MeanBackbone())(batch)
    assert seen["features"][:, 0, 0, 0].tolist() == [103, 12]
    assert seen["previous_features"][:, 0, 0, 0].tolist() == [203, 10]


class _Textured:
    """Random images under one content hash (so one set of transforms), each frame i
    showing image max(i - ``shift``, 0)."""

    images = np.random.default_rng(0).integers(0, 256, (5, 16, 16, 3), dtype=np.uint8)

    def __init__(self, shift: int = 0) -> None:
        self.shift = shift

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.images[max(i - self.shift, 0)]

    def content_hash(self) -> str:
        return "0" * 16


def test_the_paired_copy_is_the_earlier_frame_under_the_frames_transform():
    spec = AugmentSpec()
    paired = AugmentedFrames(_Textured(), spec, copy=1, seed=3, previous_gap=GAP)
    copy = AugmentedFrames(_Textured(), spec, copy=1, seed=3)
    copy_of_shifted = AugmentedFrames(_Textured(shift=GAP), spec, copy=1, seed=3)
    for i in range(len(paired)):
        np.testing.assert_array_equal(paired[i], copy_of_shifted[i])
    # frame t's transform, not frame t - gap's: the pair differs by the scene alone
    assert not np.array_equal(paired[4], copy[2])
    assert "previous_gap" not in copy.key_extra()  # the copies' cache keys are unchanged
    assert paired.key_extra() == {**copy.key_extra(), "previous_gap": GAP}


def _models() -> tuple[nn.Module, nn.Module]:
    """MicroHookACT and MicroHookACT-T with the same weights, the latter's projection of
    the change (the second half of its input channels) random."""
    torch.manual_seed(0)
    plain = build_model(SMALL, CHANNELS, GRID).eval()
    temporal = build_model(TEMPORAL, CHANNELS, GRID).eval()
    state = plain.state_dict()
    weight = temporal.state_dict()["visual.proj.weight"].clone()
    weight[:, :CHANNELS] = state["visual.proj.weight"]
    temporal.load_state_dict({**state, "visual.proj.weight": weight})
    return plain, temporal


def test_the_previous_frame_changes_the_chunk_and_a_still_scene_is_microhookact():
    plain, temporal = _models()
    assert temporal.visual.proj.in_channels == 2 * CHANNELS
    features = torch.randn(2, CHANNELS, *GRID)
    with torch.no_grad():
        alone = plain.predict_action_chunk(features)
        still = temporal.predict_action_chunk(features, previous=features)
        moved = temporal.predict_action_chunk(
            features, previous=features + torch.randn_like(features)
        )
    for name in ("chunk", "attention", "centroid", "progress", "w_local"):
        torch.testing.assert_close(getattr(still, name), getattr(alone, name))
    assert not torch.allclose(moved.chunk, still.chunk, atol=1e-4)
    with pytest.raises(ValueError, match="previous: expected the feature map of the frame 2"):
        temporal.predict_action_chunk(features)


def test_the_training_loss_reads_the_batchs_previous_features():
    plain, temporal = _models()
    features = torch.randn(3, CHANNELS, *GRID)
    batch = {
        "features": features,
        "actions": torch.randn(3, 10, 3),
        "mask": torch.ones(3, 10, dtype=torch.bool),
        "progress": torch.randn(3),
        "stage": torch.zeros(3, dtype=torch.int64),
    }
    losses = []
    for model, extra in ((plain, {}), (temporal, {"previous_features": features})):
        torch.manual_seed(1)  # the same CVAE draw
        losses.append(model(batch | extra)[0])
    torch.testing.assert_close(losses[0], losses[1])
    torch.manual_seed(1)
    moved = temporal(batch | {"previous_features": features.flip(0)})[0]
    assert not torch.isclose(moved, losses[1])


def test_hlf_refuses_a_previous_frame():
    with pytest.raises(ValueError, match="'previous_frame_gap': expected 0 for HLF"):
        build_model(TEMPORAL.replace(method="hlf"), CHANNELS, GRID)


def _policy(executed_steps: int) -> tuple[Policy, list[tuple[list[float], list[float]]]]:
    """A policy on the stand-in backbone whose model records (features, previous) per call."""
    config = TEMPORAL.replace(chunk=10)
    model = build_model(config, 2 * 3, GRID)
    policy = Policy(config, _MeanBackbone(), model, STATS, executed_steps)
    calls: list[tuple[list[float], list[float]]] = []
    predict = model.predict_action_chunk

    def recording(features, stage=None, *, previous=None, local_features=None):
        calls.append((features[:, 0, 0, 0].tolist(), previous[:, 0, 0, 0].tolist()))
        return predict(features, stage, previous=previous, local_features=local_features)

    model.predict_action_chunk = recording
    return policy, calls


def _frame(value: int) -> dict[str, np.ndarray]:
    return {"image": np.full((12, 12, 3), value, dtype=np.uint8)}


def test_the_policy_reads_the_previous_decisions_frame_and_reset_forgets_it():
    policy, calls = _policy(executed_steps=GAP)
    policy.reset()
    for cycle in range(6):  # called at cycles 0, 2, 4
        policy.select_action(_frame(cycle))
    assert calls == [([0], [0]), ([2], [0]), ([4], [2])]
    policy.reset()
    policy.select_action(_frame(9))
    assert calls[-1] == ([9], [9])  # a new rollout's first call: its own frame


def test_each_rollout_keeps_its_own_previous_frame():
    policy, calls = _policy(executed_steps=GAP)
    policy.reset(0)
    policy.reset(1)
    policy.predict_action_chunks([_frame(10), _frame(20)], [0, 1])
    policy.predict_action_chunks([_frame(11), _frame(21)], [0, 1])
    policy.reset(0)
    policy.predict_action_chunks([_frame(12), _frame(22)], [0, 1])
    assert calls == [([10, 20], [10, 20]), ([11, 21], [10, 20]), ([12, 22], [12, 21])]
    policy.release(1)  # an ended rollout's kept features go
    assert list(policy.history) == [0] and 1 not in policy.stages


def test_a_policy_called_every_cycle_reads_the_frame_the_gap_back():
    policy, calls = _policy(executed_steps=1)
    policy.reset()
    for cycle in range(4):
        policy.select_action(_frame(cycle))
    assert calls == [([0], [0]), ([1], [0]), ([2], [0]), ([3], [1])]
    with pytest.raises(ValueError, match=r"executed_steps: expected a divisor of .* \(2\)"):
        _policy(executed_steps=3)


def test_the_registry_lists_it_beyond_the_paper():
    spec = registered("microhookact_t")
    assert (spec.reproduce, spec.paper_row, spec.model) == ("never", None, "microhookact")
    assert "not in the paper" in spec.label
    for name, preset in PRESETS.items():
        config = spec.config(name)
        assert config.previous_frame_gap == preset.executed_steps == 2
        assert config == BY_NAME["microhookact"].config(name).replace(previous_frame_gap=2)


def test_an_older_config_reads_no_previous_frame():
    saved = json.loads(SMALL.to_json())
    del saved["previous_frame_gap"]
    assert PolicyConfig.from_json(json.dumps(saved)).previous_frame_gap == 0


def test_train_method_microhookact_t_on_a_tiny_dataset(demos, tmp_path):
    from microhook.cli import main

    run = tmp_path / "run"
    tiny = ["dim=32", "feedforward=64", "epochs=1", "batch_size=16", "input_size=112"]
    argv = ["train", "--method", "microhookact_t", "--data", str(demos), "--out", str(run)]
    assert main([*argv, "--val-episodes", "1", *[a for p in tiny for a in ("--set", p)]]) == 0
    saved = PolicyConfig.load(run / "config.json")
    assert saved == registered("microhookact_t").config("cpu").replace(
        dim=32, feedforward=64, epochs=1, batch_size=16, input_size=112
    )
    assert np.isfinite(json.loads((run / "history.json").read_text())[0]["val_loss"])
    policy = Policy.load(run)
    assert policy.model.visual.proj.in_channels == 2 * policy.backbone.out_channels
    image = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1)).frame(5)
    policy.reset()
    steps = [policy.select_action({"image": image}) for _ in range(2 * saved.executed_steps)]
    assert np.isfinite(steps).all() and len(policy.history[0]) == 1


def test_bench_flops_counts_the_wider_projection_and_two_frames_per_uncached_sample():
    from microhook.policy.flops import bench_flops

    counted = {
        method: bench_flops(presets="cpu", method=method, input_size="70", batch="2")["presets"][0]
        for method in ("microhookact", "microhookact_t")
    }
    plain, temporal = (counted[m]["flops"] for m in ("microhookact", "microhookact_t"))
    width, (h, w) = counted["microhookact"]["backbone"]["width"], (5, 5)
    dim = PRESETS["cpu"].dim
    # the change's channels add one multiply-add per channel, D and cell to the 1x1 projection
    extra = 2 * width * dim * h * w
    assert temporal["head_per_policy_call"] - plain["head_per_policy_call"] == extra
    assert temporal["backbone_forward_per_frame"] == plain["backbone_forward_per_frame"]
    assert temporal["policy_call"] == plain["policy_call"] + extra  # one frame per call
    backbone = temporal["backbone_forward_per_frame"]
    assert temporal["train_per_sample_uncached"] == temporal["head_train_per_sample"] + 2 * backbone


@pytest.mark.slow
def test_training_without_the_cache_runs_the_backbone_on_both_frames(demos, tmp_path):
    from microhook.train.trainer import train

    config = registered("microhookact_t").config("cpu")
    config = config.replace(dim=32, feedforward=64, epochs=1, batch_size=16, input_size=56)
    result = train(
        config, demos, tmp_path / "run", progress=False, val_episodes=1, use_feature_cache=False
    )
    assert np.isfinite([result.final["train_loss"], result.final["val_loss"]]).all()
