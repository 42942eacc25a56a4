"""Dataset over an episode directory: episode split, samples, normalisation statistics."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from microhook.data.dataset import (
    DatasetConfig,
    EpisodeDataset,
    NormStats,
    compute_norm_stats,
    split_episodes,
)
from microhook.data.episode import Episode, EpisodeError, write_episode
from microhook.data.targets import action_chunks, progress_labels, stage_labels
from microhook.sim.geometry import rotation_camera_from_robot

R_CR = rotation_camera_from_robot(np.pi / 6)


def approach(
    seed: int, t: int, size: int = 16, success: bool = True, threads: bool = True
) -> Episode:
    """An episode descending 100 um per cycle along R's Z, threading for its last 3 cycles."""
    rng = np.random.default_rng(seed)
    z = 100.0 * np.arange(t)
    pos = np.stack([np.full(t, float(seed)), np.zeros(t), z], axis=1)
    thr = (np.arange(t) >= t - 3).astype(np.uint8) if threads else np.zeros(t, np.uint8)
    return Episode(
        images=rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
        position_R=pos,
        threading=thr,
        command=np.diff(pos, axis=0, append=pos[-1:]),
        command_frame=thr.copy(),
        R_CR=R_CR,
        um_per_px=2.3,
        control_period_s=0.15,
        setup="standard",
        seed=seed,
        needle="demo",
        source="teleop",
        success=success,
        outcome="success" if success else "timeout",
    )


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Seven episodes, ep_3 failed: train = ep_0, ep_1, ep_2, ep_4; val = ep_5, ep_6."""
    d = tmp_path_factory.mktemp("episodes")
    for i, t in enumerate([8, 9, 10, 6, 7, 8, 9]):
        write_episode(d / f"ep_{i}.h5", approach(i, t, success=i != 3))
    return d


CONFIG = DatasetConfig(val_episodes=2, chunk=4)


def test_split_by_episode_name_without_failed(root: Path) -> None:
    train, val = split_episodes(root, CONFIG)
    assert [p.name for p in train] == ["ep_0.h5", "ep_1.h5", "ep_2.h5", "ep_4.h5"]
    assert [p.name for p in val] == ["ep_5.h5", "ep_6.h5"]
    kept = split_episodes(root, dataclasses.replace(CONFIG, skip_failed=False))
    assert [p.name for p in kept[0]][-2:] == ["ep_3.h5", "ep_4.h5"]


def test_default_split_holds_out_five(tmp_path: Path) -> None:
    for i in range(7):
        write_episode(tmp_path / f"ep_{i:02d}.h5", approach(i, 5))
    train, val = split_episodes(tmp_path)
    assert len(train) == 2 and [p.name for p in val] == [f"ep_{i:02d}.h5" for i in range(2, 7)]


def test_too_few_episodes(tmp_path: Path) -> None:
    for i in range(5):
        write_episode(tmp_path / f"ep_{i}.h5", approach(i, 5))
    with pytest.raises(ValueError, match="need more than val_episodes = 5"):
        EpisodeDataset(tmp_path)


def test_samples(root: Path) -> None:
    ds = EpisodeDataset(root, "train", CONFIG)
    assert len(ds) == 8 + 9 + 10 + 7
    ep = approach(2, 10)
    chunks, mask = action_chunks(ep.position_R, R_CR, 4)
    progress = progress_labels(ep.position_R, ep.threading)
    stages = stage_labels(ep.position_R, ep.threading)
    for t in range(10):
        s = ds[8 + 9 + t]
        assert int(s["episode"]) == 2 and int(s["frame"]) == t
        assert s["image"].dtype == torch.uint8 and s["image"].shape == (3, 16, 16)
        np.testing.assert_array_equal(s["image"].permute(1, 2, 0).numpy(), ep.images[t])
        assert s["actions"].dtype == torch.float32 and s["actions"].shape == (4, 3)
        np.testing.assert_array_equal(s["actions"].numpy(), chunks[t])
        np.testing.assert_array_equal(s["action_mask"].numpy(), mask[t])
        assert s["progress"].dtype == torch.float32 and float(s["progress"]) == progress[t]
        assert int(s["threading"]) == ep.threading[t] and int(s["stage"]) == stages[t]
    assert [int(ds[8 + 9 + t]["stage"]) for t in range(10)] == [0, 0, 0, 1, 1, 1, 1, 2, 2, 2]
    ds.close()


def test_targets_count_frames_from_each_episodes_switch(root: Path) -> None:
    ds = EpisodeDataset(root, "train", CONFIG)
    targets = ds.targets()
    for e in range(len(ds.episodes)):
        rows = targets["episode"] == e
        t_thr = int(np.flatnonzero(targets["threading"][rows] == 1)[0])
        np.testing.assert_array_equal(targets["from_switch"][rows], targets["frame"][rows] - t_thr)
    assert (targets["from_switch"] == 0).sum() == len(ds.episodes)
    ds.close()


def test_val_split_and_dataloader_workers(root: Path) -> None:
    ds = EpisodeDataset(root, "val", CONFIG)
    assert [p.name for p in ds.episodes] == ["ep_5.h5", "ep_6.h5"] and len(ds) == 17
    batches = list(DataLoader(ds, batch_size=5, num_workers=2))
    frames = torch.cat([b["frame"] for b in batches])
    assert frames.tolist() == list(range(8)) + list(range(9))
    assert batches[0]["image"].shape == (5, 3, 16, 16)
    assert batches[0]["actions"].shape == (5, 4, 3)


def test_the_all_split_holds_every_usable_episode(root: Path) -> None:
    everything = EpisodeDataset(root, "all", CONFIG)
    train, val = EpisodeDataset(root, "train", CONFIG), EpisodeDataset(root, "val", CONFIG)
    assert everything.episodes == train.episodes + val.episodes
    assert len(everything) == len(train) + len(val)
    with pytest.raises(ValueError, match="norm stats come from the training split"):
        compute_norm_stats(everything)
    with pytest.raises(ValueError, match="expected 'train', 'val' or 'all'"):
        EpisodeDataset(root, "test", CONFIG)


def test_norm_stats_use_valid_training_entries_only(root: Path, tmp_path: Path) -> None:
    ds = EpisodeDataset(root, "train", CONFIG)
    stats = compute_norm_stats(ds)
    valid, progress = [], []
    for i, t in [(0, 8), (1, 9), (2, 10), (4, 7)]:
        ep = approach(i, t)
        chunks, mask = action_chunks(ep.position_R, R_CR, 4)
        valid.append(chunks[mask])
        progress.append(progress_labels(ep.position_R, ep.threading))
    a, p = np.concatenate(valid).astype(np.float64), np.concatenate(progress).astype(np.float64)
    np.testing.assert_allclose(stats.action_mean, a.mean(axis=0), rtol=1e-6, atol=1e-9)
    # X never moves within an episode: its std is floored, not zero.
    np.testing.assert_allclose(stats.action_std, np.maximum(a.std(axis=0), 1e-6), rtol=1e-6)
    np.testing.assert_allclose([stats.progress_mean, stats.progress_std], [p.mean(), p.std()])
    assert stats.episodes == ("ep_0.h5", "ep_1.h5", "ep_2.h5", "ep_4.h5") and stats.chunk == 4

    path = tmp_path / "norm.json"
    stats.save(path)
    assert NormStats.load(path) == stats
    assert [q.name for q in tmp_path.iterdir()] == ["norm.json"]

    x = torch.randn(2, 4, 3, dtype=torch.float64)
    torch.testing.assert_close(stats.denormalize_actions(stats.normalize_actions(x)), x)
    y = np.asarray(a[:5], dtype=np.float32)
    np.testing.assert_allclose(stats.denormalize_actions(stats.normalize_actions(y)), y, rtol=1e-5)
    assert stats.normalize_actions(y).dtype == np.float32
    z = stats.normalize_progress(torch.tensor(p, dtype=torch.float32))
    assert abs(float(z.mean())) < 1e-4 and abs(float(z.std(correction=0)) - 1) < 1e-4
    with pytest.raises(ValueError, match="training split"):
        compute_norm_stats(EpisodeDataset(root, "val", CONFIG))


@pytest.mark.parametrize(
    "edit",
    [
        {"version": 3},
        {"action_compand_um": -1.0},
        {"action_std": [1.0, 0.0, 1.0]},
        {"action_mean": [1.0, 2.0]},
        {"progress_mean": None},
        {"chunk": 0},
        {"extra": 1},
    ],
)
def test_norm_stats_load_rejects_malformed(tmp_path: Path, edit: dict) -> None:
    stats = NormStats((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), -1.0, 1.0, 10, 300.0, ("a.h5",))
    stats.save(tmp_path / "n.json")
    raw = json.loads((tmp_path / "n.json").read_text())
    (tmp_path / "n.json").write_text(json.dumps({**raw, **edit}))
    with pytest.raises(ValueError, match=str(tmp_path / "n.json")):
        NormStats.load(tmp_path / "n.json")


def test_successful_episode_that_never_threads(tmp_path: Path) -> None:
    write_episode(tmp_path / "a.h5", approach(0, 5, threads=False))
    write_episode(tmp_path / "b.h5", approach(1, 5))
    with pytest.raises(EpisodeError, match="never reached threading") as info:
        EpisodeDataset(tmp_path, config=DatasetConfig(val_episodes=1))
    assert info.value.field == "threading" and "a.h5" in str(info.value)


def test_episodes_of_a_split_share_an_image_size(tmp_path: Path) -> None:
    write_episode(tmp_path / "a.h5", approach(0, 5, size=16))
    write_episode(tmp_path / "b.h5", approach(1, 5, size=24))
    with pytest.raises(ValueError, match="image size"):
        EpisodeDataset(tmp_path, config=DatasetConfig(val_episodes=0))


def test_companded_norm_stats_round_trip_and_weigh_errors_relative_to_the_move(
    root: Path, tmp_path: Path
) -> None:
    ds = EpisodeDataset(root, "train", CONFIG)
    stats = compute_norm_stats(ds, action_compand_um=5.0)
    a = ds.valid_actions().astype(np.float64)
    companded = np.sign(a) * 5.0 * np.log1p(np.abs(a) / 5.0)
    np.testing.assert_allclose(stats.action_mean, companded.mean(axis=0), rtol=1e-6, atol=1e-9)
    x = torch.tensor([[-900.0, -12.0, 0.0], [3.0, 40.0, 1000.0]], dtype=torch.float64)
    torch.testing.assert_close(stats.denormalize_actions(stats.normalize_actions(x)), x)
    y = np.array([[-900.0, -12.0, 0.5]], dtype=np.float32)
    np.testing.assert_allclose(stats.denormalize_actions(stats.normalize_actions(y)), y, rtol=1e-5)
    # A 5 um miss of a 10 um move costs more than a 100 um miss of a 1000 um move.
    small = stats.normalize_actions(np.array([[0.0, 0.0, 15.0]])) - stats.normalize_actions(
        np.array([[0.0, 0.0, 10.0]])
    )
    large = stats.normalize_actions(np.array([[0.0, 0.0, 1100.0]])) - stats.normalize_actions(
        np.array([[0.0, 0.0, 1000.0]])
    )
    assert abs(small[0, 2]) > 2 * abs(large[0, 2])
    stats.save(tmp_path / "n.json")
    assert NormStats.load(tmp_path / "n.json") == stats
    with pytest.raises(ValueError, match="action_compand_um"):
        compute_norm_stats(ds, action_compand_um=-1.0)


def test_version_1_norm_stats_load_as_linear(tmp_path: Path) -> None:
    stats = NormStats((0.0, 1.0, 2.0), (1.0, 2.0, 3.0), -1.0, 1.0, 10, 300.0, ("a.h5",))
    stats.save(tmp_path / "n.json")
    raw = json.loads((tmp_path / "n.json").read_text())
    del raw["action_compand_um"]
    (tmp_path / "n.json").write_text(json.dumps({**raw, "version": 1}))
    assert NormStats.load(tmp_path / "n.json") == stats
