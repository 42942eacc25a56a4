"""LeRobot v3.0 export and import: the layout LeRobot reads, lossless round trips, and
errors that name the file and the missing feature."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from microhook.cli import main
from microhook.data import lerobot
from microhook.data.episode import (
    Episode,
    GroundTruth,
    episode_paths,
    read_episode,
    write_episode,
)
from microhook.data.lerobot import VIDEO_KEY, LeRobotError, export_lerobot, import_lerobot
from microhook.sim.geometry import rotation_camera_from_robot

VIDEO = f"videos/{VIDEO_KEY}/chunk-000/file-000.mp4"


def make_episode(seed: int, t: int = 7, gt: bool = True, threads: bool = True) -> Episode:
    """A tiny episode: non-integer positions, {C} moves, then {R} moves once threading."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 15, (t, 3)), axis=0) + 1000.0
    thr = (np.arange(t) >= 4).astype(np.uint8) if threads else np.zeros(t, np.uint8)
    truth = None
    if gt:
        lo = rng.uniform(-5, 20, (t, 2))
        box = np.concatenate([lo, lo + rng.uniform(0, 8, (t, 2))], axis=1).astype(np.float32)
        truth = GroundTruth(
            tip_box=box,
            loop_box=box[::-1].copy(),
            tip_R=pos + 0.25,
            loop_R=np.tile([10.5, -20.0, 900.0], (t, 1)),
            tip_defocus_um=rng.normal(0, 100, t).astype(np.float32),
            loop_defocus_um=np.zeros(t, np.float32),
            contact=thr.copy(),
            loop_pose=json.dumps({"center_R": [10.5, -20.0, 900.0]}),
        )
    return Episode(
        images=rng.integers(0, 256, (t, 16, 24, 3), dtype=np.uint8),
        position_R=pos,
        threading=thr,
        command=rng.normal(0, 10, (t, 3)),
        command_frame=thr.copy(),
        R_CR=rotation_camera_from_robot(np.pi / 6),
        um_per_px=2.3,
        control_period_s=0.15,
        setup="standard",
        seed=seed,
        needle="demo",
        source="sim-expert",
        success=bool(seed % 2 == 0),
        outcome="success" if seed % 2 == 0 else "timeout",
        setup_config=json.dumps({"name": "standard"}) if seed == 0 else None,
        needle_config=json.dumps({"tip_length_um": 300.0}),
        gt=truth,
    )


def write_episodes(directory: Path, episodes: list[Episode]) -> Path:
    directory.mkdir()
    for i, ep in enumerate(episodes):
        write_episode(directory / f"episode_{i:04d}.h5", ep)
    return directory


def assert_same(a: Episode, b: Episode) -> None:
    """Every field equal, dtypes included."""
    for f in dataclasses.fields(Episode):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "gt":
            assert (x is None) == (y is None)
            if x is not None:
                for g in dataclasses.fields(GroundTruth):
                    u, v = getattr(x, g.name), getattr(y, g.name)
                    if isinstance(u, np.ndarray):
                        assert u.dtype == v.dtype, g.name
                    np.testing.assert_array_equal(u, v, err_msg=g.name)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert type(x) is type(y) and x == y, f.name


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("lerobot")
    episodes = write_episodes(base / "episodes", [make_episode(0), make_episode(1, t=9)])
    export_lerobot(episodes, base / "dataset")
    return episodes, base / "dataset"


def test_export_then_import_gives_back_every_field(exported, tmp_path):
    episodes, dataset = exported
    paths = import_lerobot(dataset, tmp_path / "back")
    originals = episode_paths(episodes)
    assert [p.name for p in paths] == [p.name for p in originals]
    for original, back in zip(originals, paths, strict=True):
        assert_same(read_episode(original), read_episode(back))  # images: exactly equal pixels
    assert sorted(p.name for p in tmp_path.iterdir()) == ["back"]


def test_the_layout_is_lerobot_v3(exported):
    _, dataset = exported
    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 7 and info["microhook"]["control_period_s"] == 0.15
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 16, 1)
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    assert (info["chunks_size"], info["data_files_size_in_mb"]) == (1000, 100)
    video = info["features"][VIDEO_KEY]
    assert video["dtype"] == "video" and video["shape"] == [16, 24, 3]
    assert video["info"]["video.codec"] == "h264" and video["info"]["video.fps"] == 7
    assert info["features"]["observation.state"] == {
        "dtype": "float32",
        "shape": [3],
        "names": ["x_R_um", "y_R_um", "z_R_um"],
    }
    assert (dataset / VIDEO).is_file()

    # The frame table holds exactly the non-video features (LeRobot casts it to them).
    data = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    assert set(data.column_names) == set(info["features"]) - {VIDEO_KEY}
    np.testing.assert_array_equal(data["index"].to_numpy(), np.arange(16))
    np.testing.assert_array_equal(data["frame_index"].to_numpy()[7:], np.arange(9))
    np.testing.assert_allclose(data["timestamp"].to_numpy()[7:], np.arange(9) / 7, atol=1e-6)
    state_type = data.schema.field("observation.state").type
    assert pa.types.is_fixed_size_list(state_type) and state_type.list_size == 3
    assert state_type.value_type == pa.float32()

    rows = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in rows] == [0, 1]
    second = rows[1]
    assert second["tasks"] == [lerobot.TASK] and second["length"] == 9
    assert (second["dataset_from_index"], second["dataset_to_index"]) == (7, 16)
    assert (second["data/chunk_index"], second["data/file_index"]) == (0, 0)
    assert second[f"videos/{VIDEO_KEY}/from_timestamp"] == pytest.approx(1.0)
    assert second[f"videos/{VIDEO_KEY}/to_timestamp"] == pytest.approx(16 / 7)
    assert np.asarray(second["microhook/R_CR"]).shape == (3, 3)
    assert second["stats/observation.state/count"] == [9]
    assert np.asarray(second[f"stats/{VIDEO_KEY}/mean"]).shape == (3, 1, 1)

    stats = json.loads((dataset / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])
    for s in stats.values():
        assert set(s) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    state = np.concatenate([read_episode(p).position_R for p in episode_paths(exported[0])])
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-6)
    assert stats["observation.state"]["count"] == [16]
    assert 0 <= np.min(stats[VIDEO_KEY]["min"]) <= np.max(stats[VIDEO_KEY]["max"]) <= 1

    # LeRobot reads tasks with pandas and looks a task up by the index.
    tasks = pd.read_parquet(dataset / "meta/tasks.parquet")
    assert list(tasks.index) == [lerobot.TASK] and list(tasks["task_index"]) == [0]


def test_action_is_the_move_in_the_camera_frame(exported):
    episodes, dataset = exported
    ep = read_episode(episode_paths(episodes)[0], images=False)
    data = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    first = data.filter(pc.equal(data["episode_index"], 0))
    action = np.stack(first["action"].to_numpy(zero_copy_only=False))
    expected = np.where(ep.command_frame[:, None] == 1, ep.command @ ep.R_CR.T, ep.command)
    assert (ep.command_frame == 1).any() and (ep.command_frame == 0).any()
    np.testing.assert_allclose(action, expected, rtol=1e-6, atol=1e-5)
    progress = first["progress"].to_numpy()
    assert progress[4] == 0 and progress[0] < 0 < progress[-1]


def test_files_roll_over_at_the_size_limits(tmp_path):
    eps = [make_episode(seed, t=5 + seed) for seed in range(3)]
    episodes = write_episodes(tmp_path / "episodes", eps)
    dataset = tmp_path / "dataset"
    export_lerobot(episodes, dataset, data_file_mb=1e-6, video_file_mb=1e-6)
    rows = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r[f"videos/{VIDEO_KEY}/file_index"] for r in rows] == [0, 1, 2]
    assert [r["data/file_index"] for r in rows] == [0, 1, 2]
    assert all(r[f"videos/{VIDEO_KEY}/from_timestamp"] == 0 for r in rows)
    assert (dataset / f"videos/{VIDEO_KEY}/chunk-000/file-002.mp4").is_file()
    for original, back in zip(eps, import_lerobot(dataset, tmp_path / "back"), strict=True):
        assert_same(original, read_episode(back))


def test_episodes_without_ground_truth_or_threading_come_back_too(tmp_path):
    eps = [make_episode(0, gt=False, threads=False), make_episode(1, gt=False)]
    episodes = write_episodes(tmp_path / "episodes", eps)
    dataset = tmp_path / "dataset"
    info = export_lerobot(episodes, dataset)
    assert not any(k.startswith("microhook.gt.") for k in info["features"])
    data = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    assert np.isnan(data["progress"].to_numpy()[:7]).all()  # eq. 6 needs t_thr
    stats = json.loads((dataset / "meta/stats.json").read_text())
    assert stats["progress"]["count"] == [7]  # over the frames that have a label
    rows = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert rows[0]["stats/progress/mean"] is None and rows[1]["stats/progress/count"] == [7]
    for original, back in zip(eps, import_lerobot(dataset, tmp_path / "back"), strict=True):
        assert_same(original, read_episode(back))


def test_export_refuses_what_one_dataset_cannot_hold(tmp_path):
    episodes = write_episodes(tmp_path / "episodes", [make_episode(0), make_episode(1, gt=False)])
    with pytest.raises(LeRobotError, match=r"episode_0001\.h5: 'has_ground_truth'") as err:
        export_lerobot(episodes, tmp_path / "dataset")
    assert err.value.path.endswith("episode_0001.h5")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes"]
    with pytest.raises(FileNotFoundError, match="no episode files"):
        export_lerobot(tmp_path / "dataset", tmp_path / "out")


def test_an_interrupted_export_leaves_no_dataset(tmp_path, monkeypatch):
    episodes = write_episodes(tmp_path / "episodes", [make_episode(0), make_episode(1)])
    calls = []
    add = lerobot._Video.add

    def killed(self, images):  # killed while encoding the second episode
        calls.append(len(images))
        add(self, images[:2])
        if len(calls) == 2:
            raise KeyboardInterrupt
        add(self, images[2:])

    monkeypatch.setattr(lerobot._Video, "add", killed)
    with pytest.raises(KeyboardInterrupt):
        export_lerobot(episodes, tmp_path / "dataset")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes"]


def strip_microhook(dataset: Path, info_block: dict) -> None:
    """Make ``dataset`` look like a foreign LeRobot recording: no microhook columns."""
    info_path = dataset / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"] = {k: v for k, v in info["features"].items() if not k.startswith("microhook")}
    info["microhook"] = info_block
    info_path.write_text(json.dumps(info))
    for path, prefix in (
        (dataset / "data/chunk-000/file-000.parquet", "microhook."),
        (dataset / "meta/episodes/chunk-000/file-000.parquet", "microhook/"),
    ):
        table = pq.read_table(path)
        pq.write_table(table.drop([c for c in table.column_names if c.startswith(prefix)]), path)


def test_a_dataset_without_microhook_extras_imports_with_the_documented_defaults(tmp_path):
    eps = [make_episode(0), make_episode(1)]
    dataset = tmp_path / "dataset"
    export_lerobot(write_episodes(tmp_path / "episodes", eps), dataset)
    r_cr = eps[0].R_CR.tolist()
    strip_microhook(dataset, {"R_CR": r_cr, "um_per_px": 1.5})
    paths = import_lerobot(dataset, tmp_path / "back")
    assert [p.name for p in paths] == ["episode_0000.h5", "episode_0001.h5"]
    for i, (original, path) in enumerate(zip(eps, paths, strict=True)):
        back = read_episode(path)
        np.testing.assert_array_equal(back.images, original.images)
        np.testing.assert_allclose(back.position_R, original.position_R, rtol=1e-6)
        cmd_c = np.where(
            original.command_frame[:, None] == 1,
            original.command @ original.R_CR.T,
            original.command,
        )
        np.testing.assert_allclose(back.command, cmd_c, rtol=1e-5, atol=1e-5)
        assert (back.command_frame == 0).all()  # the action is in {C}
        np.testing.assert_array_equal(back.threading, original.threading)
        np.testing.assert_array_equal(back.R_CR, original.R_CR)
        assert (back.um_per_px, back.control_period_s) == (1.5, 1 / 7)  # no period: 1 / fps
        assert (back.setup, back.seed, back.needle, back.source) == (
            "microhook",
            i,
            "unknown",
            "teleop",
        )
        assert (back.success, back.outcome, back.gt, back.setup_config) == (
            True,
            "success",
            None,
            None,
        )


def test_a_dataset_without_a_needed_feature_is_refused_by_file_and_feature(exported, tmp_path):
    _, source = exported

    def copy(name: str) -> Path:
        import shutil

        return Path(shutil.copytree(source, tmp_path / name))

    no_flag = copy("no_flag")
    info = json.loads((no_flag / "meta/info.json").read_text())
    del info["features"]["threading"]
    (no_flag / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotError, match=r"info\.json: 'threading': expected a feature") as err:
        import_lerobot(no_flag, tmp_path / "out")
    assert err.value.field == "threading"
    assert err.value.path == str(no_flag / "meta/info.json")

    no_column = copy("no_column")
    data_path = no_column / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(data_path).drop(["observation.state"]), data_path)
    with pytest.raises(LeRobotError, match=r"file-000\.parquet: 'observation\.state': expected a"):
        import_lerobot(no_column, tmp_path / "out")

    no_calibration = copy("no_calibration")
    strip_microhook(no_calibration, {"um_per_px": 2.3})
    with pytest.raises(LeRobotError, match=r"info\.json: 'microhook\.R_CR'"):
        import_lerobot(no_calibration, tmp_path / "out")

    no_video = copy("no_video")
    (no_video / VIDEO).unlink()
    with pytest.raises(LeRobotError, match=rf"file-000\.mp4: '{VIDEO_KEY}': expected a video"):
        import_lerobot(no_video, tmp_path / "out")

    old = copy("old")
    info = json.loads((old / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (old / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotError, match=r"'codebase_version': expected 'v3.0', got 'v2.1'"):
        import_lerobot(old, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_commands(exported, tmp_path, capsys):
    episodes, _ = exported
    dataset, back = tmp_path / "dataset", tmp_path / "back"
    assert main(["export", "lerobot", str(episodes), "--out", str(dataset)]) == 0
    assert main(["import", "lerobot", str(dataset), "--out", str(back)]) == 0
    out = capsys.readouterr().out
    assert "2 episodes (16 frames)" in out and str(back) in out
    assert [p.name for p in episode_paths(back)] == ["episode_0000.h5", "episode_0001.h5"]
    assert main(["import", "lerobot", str(dataset), "--out", str(back)]) == 2
    assert "not an empty directory" in capsys.readouterr().err
    assert main(["import", "lerobot", str(tmp_path / "absent"), "--out", str(tmp_path / "x")]) == 2
    assert "info.json: '<file>': expected a file" in capsys.readouterr().err
