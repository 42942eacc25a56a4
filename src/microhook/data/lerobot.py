"""Episodes to and from LeRobot datasets (format v3.0), so LeRobot's tools and policies can
train on MicroHook demonstrations and MicroHook can train on LeRobot recordings.

The v3.0 layout, as LeRobot 0.4 writes and reads it (``lerobot.datasets``):

- ``meta/info.json``: ``codebase_version`` ("v3.0"), ``robot_type``, ``total_episodes``,
  ``total_frames``, ``total_tasks``, ``chunks_size`` (files per chunk directory, 1000),
  ``data_files_size_in_mb`` (100) and ``video_files_size_in_mb`` (200), the sizes at which
  a new file is started, ``fps``, ``splits`` ({"train": "0:N"}), the templates
  ``data_path`` = ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`` and
  ``video_path`` = ``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4``,
  and ``features``: key -> {dtype, shape, names}; a camera has dtype "video", shape
  (H, W, 3), names ["height", "width", "channels"] and an ``info`` dict of ``video.*``
  entries probed from its first file. ``fps`` is an integer throughout LeRobot (typed
  ``int``; the v2.1 -> v3.0 converter casts it with ``int()``; its video tools build time
  bases as ``1 / int(fps)``).
- ``data/``: one row per frame, many episodes per Parquet file. Every non-video feature is
  a column (shape (1,) a scalar, (n,) a fixed-size list); LeRobot casts each file to the
  features of info.json, so the columns must match them exactly. The standard columns are
  ``timestamp`` (float32, s, ``frame_index / fps``), ``frame_index`` (within the episode),
  ``episode_index``, ``index`` (over the dataset) and ``task_index`` (int64).
- ``videos/<key>/``: the camera's frames, episodes concatenated in one MP4 per file; an
  episode's frame at ``timestamp`` t is the one at ``from_timestamp + t`` in its file,
  found within a tolerance of 1e-4 s.
- ``meta/episodes/chunk-000/file-000.parquet``: one row per episode, in episode order:
  ``episode_index``, ``tasks`` (list of strings), ``length``, ``data/chunk_index``,
  ``data/file_index``, ``dataset_from_index``, ``dataset_to_index`` (its rows in
  ``index``), ``videos/<key>/chunk_index``, ``.../file_index``, ``.../from_timestamp``,
  ``.../to_timestamp``, ``meta/episodes/chunk_index``, ``meta/episodes/file_index`` and
  per-episode statistics ``stats/<feature>/<stat>``; LeRobot keeps any other column.
- ``meta/tasks.parquet``: a pandas frame indexed by the task string, column ``task_index``.
- ``meta/stats.json``: per feature ``min``, ``max``, ``mean``, ``std``, ``count`` and the
  quantiles ``q01``, ``q10``, ``q50``, ``q90``, ``q99``; per channel (shape (3, 1, 1)) on
  [0, 1] for a camera.

MicroHook's mapping (``docs/lerobot.md`` has the tables): the microscope ROI is the video
``observation.images.microscope``, encoded losslessly (H.264 in RGB, ``libx264rgb`` at
qp 0) so that pixels come back exactly; ``observation.state`` is P_t in {R} and
``action`` the cycle's move in {C} (float32, um); ``threading`` and ``progress`` (eq. 6,
NaN in an episode that never threads) are extra columns; ``microhook.*`` columns keep
what float32 and {C} would lose (``position_R``, ``command`` and ``command_frame`` in
full) and the ground truth; per-episode ``microhook/*`` columns keep the calibration and
the attributes. The control period 0.15 s is not an integer rate: ``fps`` is
``round(1 / control_period_s)`` (7) and LeRobot's clock is nominal, while the true period
sits in ``info.json``'s ``microhook`` block and comes back on import.
"""

from __future__ import annotations

import dataclasses
import json
from fractions import Fraction
from pathlib import Path
from typing import Any, NoReturn

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from microhook.data.episode import (
    COMMAND_FRAME_CAMERA,
    COMMAND_FRAME_ROBOT,
    Episode,
    GroundTruth,
    PathLike,
    episode_paths,
    read_episode,
    read_episode_meta,
    validate_episode,
    write_episode,
)
from microhook.data.targets import RHO_UM, progress_labels
from microhook.files import atomic_directory, write_json_atomic

CODEBASE_VERSION = "v3.0"
"""LeRobot dataset format written and read."""
EXPORT_VERSION = 1
"""Version of MicroHook's mapping, ``info.json``'s ``microhook.export_version``."""
VIDEO_KEY = "observation.images.microscope"
TASK = "Hook the needle through the micro-loop."
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TOLERANCE_S = 1e-4
"""Largest distance between a frame's timestamp and its video frame (LeRobot's default)."""
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
VIDEO_OPTIONS = {"qp": "0", "g": "2", "preset": "veryfast"}
"""libx264rgb at qp 0 is lossless; a keyframe every 2 frames, as LeRobot encodes, keeps
random access cheap; ``veryfast`` is as small as ``medium`` on microscope frames."""

_STANDARD = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
# Per-frame columns besides the standard ones: key -> (dtype, width, names).
_COLUMNS: dict[str, tuple[str, int, list[str] | None]] = {
    "observation.state": ("float32", 3, ["x_R_um", "y_R_um", "z_R_um"]),
    "action": ("float32", 3, ["x_C_um", "y_C_um", "z_C_um"]),
    "threading": ("uint8", 1, None),
    "progress": ("float32", 1, None),
    "microhook.position_R": ("float64", 3, ["x_R_um", "y_R_um", "z_R_um"]),
    "microhook.command": ("float64", 3, None),
    "microhook.command_frame": ("uint8", 1, None),
}
REQUIRED = (VIDEO_KEY, "observation.state", "action", "threading")
"""Features an imported dataset must have."""
_GT_NAMES = tuple(f.name for f in dataclasses.fields(GroundTruth) if f.name != "loop_pose")
_GT_PREFIX = "microhook.gt."
# Per-episode attributes kept as ``microhook/<name>`` columns, and their defaults on
# import of a dataset that lacks them (see docs/lerobot.md).
_ATTRS = ("setup", "seed", "needle", "source", "success", "outcome")
_OPTIONAL_ATTRS = ("setup_config", "needle_config")


class LeRobotError(ValueError):
    """A LeRobot dataset lacks what MicroHook needs, or cannot be exported to.

    ``path`` names the file, ``field`` the feature or key.
    """

    def __init__(self, message: str, path: str = "", field: str = "") -> None:
        super().__init__(message)
        self.path = path
        self.field = field


def _fail(path: Path | str, field: str, expected: str, got: str) -> NoReturn:
    raise LeRobotError(f"{path}: '{field}': expected {expected}, got {got}", str(path), field)


# ----------------------------------------------------------------------------- statistics


def _stats(values: np.ndarray) -> dict[str, Any] | None:
    """LeRobot's statistics of (N, D) values over the rows without NaN; None if none."""
    v = values.reshape(len(values), -1).astype(np.float64)
    v = v[np.isfinite(v).all(axis=1)]
    if not len(v):
        return None
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
    out |= {f"q{round(q * 100):02d}": np.quantile(v, q, axis=0) for q in QUANTILES}
    return {k: a.tolist() for k, a in out.items()} | {"count": [len(v)]}


def _image_stats(hist: np.ndarray, n_frames: int) -> dict[str, Any]:
    """Per-channel statistics on [0, 1], shape (3, 1, 1), from (3, 256) pixel counts."""
    levels = np.arange(256) / 255.0
    total = hist.sum(axis=1)
    mean = hist @ levels / total
    std = np.sqrt(np.maximum(hist @ levels**2 / total - mean**2, 0.0))
    cdf = np.cumsum(hist, axis=1) / total[:, None]
    out = {
        "min": levels[np.argmax(hist > 0, axis=1)],
        "max": levels[255 - np.argmax(hist[:, ::-1] > 0, axis=1)],
        "mean": mean,
        "std": std,
    }
    # Exact quantiles of 8-bit data: the smallest level whose CDF reaches q.
    out |= {f"q{round(q * 100):02d}": levels[np.argmax(cdf >= q, axis=1)] for q in QUANTILES}
    return {k: a.reshape(3, 1, 1).tolist() for k, a in out.items()} | {"count": [n_frames]}


def _histogram(images: np.ndarray) -> np.ndarray:
    return np.stack([np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)])


# ----------------------------------------------------------------------------- export


def _frame_values(ep: Episode) -> dict[str, np.ndarray]:
    """An episode's per-frame values by column (standard columns excluded)."""
    cmd_c = ep.command.copy()
    robot = ep.command_frame == COMMAND_FRAME_ROBOT
    cmd_c[robot] = ep.command[robot] @ ep.R_CR.T  # v_C = R_CR v_R
    if ep.threading.any():
        progress = progress_labels(ep.position_R, ep.threading, RHO_UM)
    else:  # eq. 6 needs t_thr
        progress = np.full(ep.n_frames, np.nan, np.float32)
    values = {
        "observation.state": ep.position_R,
        "action": cmd_c,
        "threading": ep.threading,
        "progress": progress,
        "microhook.position_R": ep.position_R,
        "microhook.command": ep.command,
        "microhook.command_frame": ep.command_frame,
    }
    if ep.gt is not None:
        values |= {_GT_PREFIX + name: getattr(ep.gt, name) for name in _GT_NAMES}
    return values


def _arrow(values: np.ndarray, dtype: str, width: int) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(values, dtype=dtype).ravel())
    return flat if width == 1 else pa.FixedSizeListArray.from_arrays(flat, width)


def _feature(dtype: str, width: int, names: list[str] | None = None) -> dict[str, Any]:
    return {"dtype": dtype, "shape": [width], "names": names}


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


class _Video:
    """One MP4 file being written: frames appended in order, pts = frame number."""

    def __init__(self, path: Path, fps: int, height: int, width: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.n_frames = 0
        self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream("libx264rgb", rate=fps, options=VIDEO_OPTIONS)
        self._stream.width, self._stream.height, self._stream.pix_fmt = width, height, "rgb24"
        self._stream.time_base = Fraction(1, fps)

    def add(self, images: np.ndarray) -> None:
        for image in images:
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = self.n_frames
            self.n_frames += 1
            self._container.mux(self._stream.encode(frame))

    def close(self) -> None:
        self._container.mux(self._stream.encode())
        self._container.close()


def _video_info(path: Path, fps: int) -> dict[str, Any]:
    """The ``info`` of a video feature, probed from a file as LeRobot does."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec_context.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        }


def _check_exportable(paths: list[Path]) -> tuple[float, tuple[int, int], bool]:
    """One control period, image size and ground-truth presence for all episodes.

    A LeRobot dataset has one fps and one camera shape, and its columns exist in every row.
    """
    metas = [read_episode_meta(p) for p in paths]
    first = metas[0]
    for m in metas[1:]:
        for name, value in (
            ("control_period_s", first.control_period_s),
            ("image_shape", first.image_shape),
            ("has_ground_truth", first.has_ground_truth),
        ):
            if getattr(m, name) != value:
                _fail(
                    m.path,
                    name,
                    f"{value} as in {first.path} (one dataset, one value)",
                    repr(getattr(m, name)),
                )
    return first.control_period_s, first.image_shape, first.has_ground_truth


class _Writer:
    """Appends episodes to the data and video files of a dataset being built in ``root``,
    gathering the episode rows and the statistics."""

    def __init__(
        self, root: Path, fps: int, features: dict[str, Any], data_mb: float, video_mb: float
    ) -> None:
        self.root, self.fps, self.data_mb, self.video_mb = root, fps, data_mb, video_mb
        self.shape = features[VIDEO_KEY]["shape"]
        self.specs = {
            k: (ft["dtype"], ft["shape"][0]) for k, ft in features.items() if k != VIDEO_KEY
        }
        self.values: dict[str, list[np.ndarray]] = {k: [] for k in self.specs}
        self.hist = np.zeros((3, 256), np.int64)
        self.episodes: list[dict[str, Any]] = []
        self.n_frames = 0
        self.data_at, self.tables, self.tables_mb = (0, 0), [], 0.0
        self.video_at, self.video = (0, 0), None

    def add(self, path: Path, ep: Episode) -> None:
        assert ep.images is not None  # read with images
        index, n, start = len(self.episodes), ep.n_frames, self.n_frames
        frame_index = np.arange(n)
        values = _frame_values(ep) | {
            "timestamp": frame_index / self.fps,
            "frame_index": frame_index,
            "episode_index": np.full(n, index),
            "index": start + frame_index,
            "task_index": np.zeros(n, np.int64),
        }
        if self.video is None:
            at = {"chunk_index": self.video_at[0], "file_index": self.video_at[1]}
            video_path = self.root / VIDEO_PATH.format(video_key=VIDEO_KEY, **at)
            self.video = _Video(video_path, self.fps, *self.shape[:2])
        video_start = self.video.n_frames
        self.video.add(ep.images)
        hist = _histogram(ep.images)
        self.hist += hist
        stats = {VIDEO_KEY: _image_stats(hist, n)}
        for k in self.specs:
            column = np.asarray(values[k], dtype=self.specs[k][0]).reshape(n, -1)
            self.values[k].append(column)  # statistics of the values as stored
            if (s := _stats(column)) is not None:
                stats[k] = s
        self.episodes.append(
            {
                "episode_index": index,
                "tasks": [TASK],
                "length": n,
                "data/chunk_index": self.data_at[0],
                "data/file_index": self.data_at[1],
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                f"videos/{VIDEO_KEY}/chunk_index": self.video_at[0],
                f"videos/{VIDEO_KEY}/file_index": self.video_at[1],
                f"videos/{VIDEO_KEY}/from_timestamp": video_start / self.fps,
                f"videos/{VIDEO_KEY}/to_timestamp": (video_start + n) / self.fps,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                **{f"stats/{k}/{stat}": v for k, st in stats.items() for stat, v in st.items()},
                "microhook/file": path.name,
                "microhook/R_CR": ep.R_CR.tolist(),
                "microhook/um_per_px": ep.um_per_px,
                "microhook/control_period_s": ep.control_period_s,
                **{f"microhook/{name}": getattr(ep, name) for name in _ATTRS + _OPTIONAL_ATTRS},
                "microhook/gt_loop_pose": None if ep.gt is None else ep.gt.loop_pose,
            }
        )
        self.n_frames += n
        table = pa.table({k: _arrow(values[k], *spec) for k, spec in self.specs.items()})
        self.tables.append(table)
        self.tables_mb += table.nbytes / 2**20
        if self.tables_mb >= self.data_mb:
            self._write_data()
        if self.video.path.stat().st_size / 2**20 >= self.video_mb:
            self.video.close()
            self.video_at, self.video = _next_file(*self.video_at), None

    def _write_data(self) -> None:
        at = {"chunk_index": self.data_at[0], "file_index": self.data_at[1]}
        path = self.root / DATA_PATH.format(**at)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(self.tables), path, compression="snappy")
        self.data_at, self.tables, self.tables_mb = _next_file(*self.data_at), [], 0.0

    def close(self) -> dict[str, Any]:
        """Write the last files and ``meta/episodes``; return the dataset's statistics."""
        if self.tables:
            self._write_data()
        if self.video is not None:
            self.video.close()
        path = self.root / EPISODES_PATH
        path.parent.mkdir(parents=True)
        pq.write_table(_table(self.episodes), path)
        stats = {VIDEO_KEY: _image_stats(self.hist, self.n_frames)}
        for k, parts in self.values.items():
            if (s := _stats(np.concatenate(parts))) is not None:
                stats[k] = s
        return stats


def export_lerobot(
    episodes_dir: PathLike,
    out: PathLike,
    *,
    data_file_mb: float = DATA_FILE_MB,
    video_file_mb: float = VIDEO_FILE_MB,
) -> dict[str, Any]:
    """Write the episodes of ``episodes_dir`` as a LeRobot v3.0 dataset in ``out``.

    Each episode is read, and so validated, as it is written; the dataset is built in a
    hidden temporary directory and renamed to ``out`` at the end, so a failed or killed
    export leaves no partial dataset. ``out`` must not exist or be empty. A new Parquet
    (MP4) file is started once one reaches ``data_file_mb`` (``video_file_mb``). Returns
    the content of info.json.
    """
    paths = episode_paths(episodes_dir)
    if not paths:
        raise FileNotFoundError(f"{episodes_dir}: no episode files (*.h5)")
    period, (height, width), has_gt = _check_exportable(paths)
    fps = max(1, round(1.0 / period))
    columns = dict(_COLUMNS)
    if has_gt:  # the ground truth's dtypes and widths, as the episode format has them
        gt = read_episode(paths[0], images=False).gt
        for name in _GT_NAMES:
            a = getattr(gt, name)
            columns[_GT_PREFIX + name] = (str(a.dtype), 1 if a.ndim == 1 else a.shape[1], None)
    features = {
        VIDEO_KEY: {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
        },
        **{k: _feature(*spec) for k, spec in columns.items()},
        **{k: _feature(dtype, 1) for k, dtype in _STANDARD.items()},
    }
    with atomic_directory(Path(out)) as root:
        writer = _Writer(root, fps, features, data_file_mb, video_file_mb)
        for path in paths:
            writer.add(path, read_episode(path))
        stats = writer.close()
        first_video = VIDEO_PATH.format(video_key=VIDEO_KEY, chunk_index=0, file_index=0)
        features[VIDEO_KEY]["info"] = _video_info(root / first_video, fps)
        _write_tasks(root / "meta" / "tasks.parquet", [TASK])
        write_json_atomic(root / "meta" / "stats.json", stats)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "microhook",
            "total_episodes": len(paths),
            "total_frames": writer.n_frames,
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": data_file_mb,
            "video_files_size_in_mb": video_file_mb,
            "fps": fps,
            "splits": {"train": f"0:{len(paths)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
            "microhook": {
                "export_version": EXPORT_VERSION,
                "control_period_s": period,
                "progress_rho_um": RHO_UM,
            },
        }
        write_json_atomic(root / "meta" / "info.json", info)
    return info


def _table(records: list[dict[str, Any]]) -> pa.Table:
    """Rows to a table with the union of their keys (null where a row lacks one), unlike
    ``pa.Table.from_pylist``, which takes the keys of the first row only."""
    keys = list(dict.fromkeys(k for r in records for k in r))
    return pa.table({k: [r.get(k) for r in records] for k in keys})


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes a frame indexed by task (LeRobot reads it
    with ``pd.read_parquet`` and looks tasks up by index), without needing pandas here."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": tasks})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
    }
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(table, path)


# ----------------------------------------------------------------------------- import


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        _fail(path, "<file>", "a file", "none")
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        _fail(path, "<file>", "a JSON object", f"unreadable ({err})")
    if not isinstance(value, dict):
        _fail(path, "<file>", "a JSON object", type(value).__name__)
    return value


def _read_parquet(path: Path) -> pa.Table:
    if not path.is_file():
        _fail(path, "<file>", "a Parquet file", "none")
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        _fail(path, "<file>", "a readable Parquet file", f"{type(err).__name__}: {err}")


def _load_info(root: Path) -> dict[str, Any]:
    """info.json, checked for the version and the features MicroHook needs."""
    path = root / "meta" / "info.json"
    info = _read_json(path)
    if info.get("codebase_version") != CODEBASE_VERSION:
        _fail(path, "codebase_version", repr(CODEBASE_VERSION), repr(info.get("codebase_version")))
    for key in ("fps", "features", "data_path", "video_path"):
        if key not in info:
            _fail(path, key, "a key", "none")
    features = info["features"]
    wanted = {VIDEO_KEY: "video of shape [H, W, 3]"} | {
        k: f"feature of shape [{_COLUMNS[k][1]}]" for k in REQUIRED[1:]
    }
    for key, expected in wanted.items():
        ft = features.get(key)
        if not isinstance(ft, dict):
            _fail(path, key, f"a {expected}", "no such feature")
        shape = list(ft.get("shape", []))
        if key == VIDEO_KEY:
            if ft.get("dtype") != "video" or len(shape) != 3 or shape[2] != 3:
                _fail(path, key, f"a {expected}", f"dtype {ft.get('dtype')}, shape {shape}")
        elif shape != [_COLUMNS[key][1]]:
            _fail(path, key, f"a {expected}", f"shape {shape}")
    return info


def _inside(root: Path, relative: str) -> Path:
    path = root / relative
    if not path.resolve().is_relative_to(root.resolve()):
        _fail(root / "meta" / "info.json", relative, "a path inside the dataset", relative)
    return path


def _column(table: pa.Table, key: str, width: int, path: Path) -> np.ndarray:
    """Column ``key`` as (n,) values (width 1) or (n, width), without nulls."""
    if key not in table.column_names:
        _fail(path, key, "a column", "none")
    col = table[key].combine_chunks()
    if col.null_count:
        _fail(path, key, "no null values", f"{col.null_count}")
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if (lengths != width).any():
            _fail(
                path, key, f"lists of {width} values", f"a list of {lengths[lengths != width][0]}"
            )
        return col.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    if width != 1:
        _fail(path, key, f"lists of {width} values", str(col.type))
    return col.to_numpy(zero_copy_only=False)


def _flag(values: np.ndarray, path: Path, key: str) -> np.ndarray:
    bad = (values != 0) & (values != 1)
    if bad.any():
        _fail(path, key, "values 0 or 1", f"{values[bad][0]}")
    return values.astype(np.uint8)


def _read_frames(path: Path, times: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """The video frames at ``times`` (s, in the file), each within TOLERANCE_S."""
    if not path.is_file():
        _fail(path, VIDEO_KEY, "a video file", "none")
    out = np.zeros((len(times), *shape), np.uint8)
    found = np.zeros(len(times), bool)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            start = max(float(times.min()) - TOLERANCE_S, 0.0)
            container.seek(int(start / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is None:
                    continue
                if frame.time > times.max() + TOLERANCE_S:
                    break
                k = int(np.argmin(np.abs(times - frame.time)))
                if abs(times[k] - frame.time) < TOLERANCE_S:
                    image = frame.to_ndarray(format="rgb24")
                    if image.shape != shape:
                        _fail(path, VIDEO_KEY, f"frames of shape {shape}", f"{image.shape}")
                    out[k], found[k] = image, True
    except (av.FFmpegError, IndexError) as err:
        _fail(path, VIDEO_KEY, "a readable video stream", f"{type(err).__name__}: {err}")
    if not found.all():
        t = float(times[np.argmin(found)])
        _fail(path, VIDEO_KEY, f"a frame within {TOLERANCE_S} s of {t:.6f} s", "none")
    return out


def _episode_rows(root: Path) -> tuple[list[dict[str, Any]], Path]:
    """The episodes' metadata rows, in episode order, and the (first) file they came from."""
    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        _fail(
            root / EPISODES_PATH, "<file>", "episode metadata (meta/episodes/*/*.parquet)", "none"
        )
    rows = [row for p in paths for row in _read_parquet(p).to_pylist()]
    for key in (
        "episode_index",
        "length",
        "data/chunk_index",
        "data/file_index",
        f"videos/{VIDEO_KEY}/chunk_index",
        f"videos/{VIDEO_KEY}/file_index",
        f"videos/{VIDEO_KEY}/from_timestamp",
    ):
        if any(row.get(key) is None for row in rows):
            _fail(paths[0], key, "a column with a value for every episode", "none")
    rows.sort(key=lambda r: r["episode_index"])
    if [r["episode_index"] for r in rows] != list(range(len(rows))):
        _fail(paths[0], "episode_index", f"0 .. {len(rows) - 1}", "gaps or repeats")
    return rows, paths[0]


def _ground_truth(
    frames: pa.Table, info: dict[str, Any], row: dict[str, Any], paths: dict[str, Path]
) -> GroundTruth:
    """The ``microhook.gt.*`` columns and the episode's loop pose; all or nothing."""
    arrays = {}
    for name in _GT_NAMES:
        key = _GT_PREFIX + name
        ft = info["features"].get(key)
        if not isinstance(ft, dict):
            _fail(paths["info"], key, "a feature", "none")
        arrays[name] = _column(frames, key, ft["shape"][0], paths["data"]).astype(ft["dtype"])
    pose = row.get("microhook/gt_loop_pose")
    if not isinstance(pose, str):
        _fail(paths["episodes"], "microhook/gt_loop_pose", "a JSON string per episode", repr(pose))
    return GroundTruth(**arrays, loop_pose=pose)


def _episode(
    root: Path, info: dict[str, Any], row: dict[str, Any], rows_path: Path, data: dict
) -> Episode:
    """One episode from its metadata row; ``data`` caches the Parquet files read."""
    info_path = root / "meta" / "info.json"
    block = info.get("microhook") or {}
    index, n = row["episode_index"], row["length"]
    where = f"{root}: episode {index}"
    data_path = _inside(
        root,
        info["data_path"].format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
        ),
    )
    if data_path not in data:
        data[data_path] = _read_parquet(data_path)
    table = data[data_path]
    _column(table, "episode_index", 1, data_path)
    frames = table.filter(pc.equal(table["episode_index"], index)).sort_by("frame_index")
    if not np.array_equal(_column(frames, "frame_index", 1, data_path), np.arange(n)):
        _fail(data_path, "frame_index", f"0 .. {n - 1} for episode {index}", "other frames")
    has = set(frames.column_names)

    def col(key: str, width: int) -> np.ndarray:
        return _column(frames, key, width, data_path)

    state = col("observation.state", 3).astype(np.float64)
    position = col("microhook.position_R", 3) if "microhook.position_R" in has else state
    if "microhook.command" in has:
        command = col("microhook.command", 3)
        command_frame = _flag(
            col("microhook.command_frame", 1), data_path, "microhook.command_frame"
        )
    else:  # the action is the move in {C}
        command = col("action", 3).astype(np.float64)
        command_frame = np.full(n, COMMAND_FRAME_CAMERA, np.uint8)

    gt = None
    if any(_GT_PREFIX + name in has for name in _GT_NAMES):
        paths = {"info": info_path, "data": data_path, "episodes": rows_path}
        gt = _ground_truth(frames, info, row, paths)

    def calibration(name: str, default: Any = None) -> Any:
        value = row.get(f"microhook/{name}")
        value = block.get(name, default) if value is None else value
        if value is None:
            _fail(
                info_path,
                f"microhook.{name}",
                f"{name} in info.json's microhook block or the episodes' microhook/{name} column",
                "none",
            )
        return value

    defaults = {
        "setup": info.get("robot_type") or "lerobot",
        "seed": index,
        "needle": "unknown",
        "source": "teleop",
        "success": True,
        "outcome": "success",
    }
    attrs = {
        name: row[f"microhook/{name}"] if row.get(f"microhook/{name}") is not None else default
        for name, default in defaults.items()
    }
    height, width, _ = info["features"][VIDEO_KEY]["shape"]
    video_path = _inside(
        root,
        info["video_path"].format(
            video_key=VIDEO_KEY,
            chunk_index=row[f"videos/{VIDEO_KEY}/chunk_index"],
            file_index=row[f"videos/{VIDEO_KEY}/file_index"],
        ),
    )
    times = row[f"videos/{VIDEO_KEY}/from_timestamp"] + col("timestamp", 1).astype(np.float64)
    ep = Episode(
        images=_read_frames(video_path, times, (height, width, 3)),
        position_R=position,
        threading=_flag(col("threading", 1), data_path, "threading"),
        command=command,
        command_frame=command_frame,
        R_CR=np.asarray(calibration("R_CR"), dtype=np.float64),
        um_per_px=float(calibration("um_per_px")),
        control_period_s=float(calibration("control_period_s", 1.0 / info["fps"])),
        setup_config=row.get("microhook/setup_config"),
        needle_config=row.get("microhook/needle_config"),
        gt=gt,
        **attrs,
    )
    validate_episode(ep, where)
    return ep


def import_lerobot(dataset_dir: PathLike, out: PathLike) -> list[Path]:
    """Write the episodes of the LeRobot v3.0 dataset ``dataset_dir`` as HDF5 files in ``out``.

    The dataset needs the features in :data:`REQUIRED` and the calibration (``R_CR``,
    ``um_per_px``); a missing one raises :class:`LeRobotError` naming the file and the
    feature. What MicroHook's export adds (``microhook.*`` columns and metadata) makes the
    episodes come back exactly; without it documented defaults apply (docs/lerobot.md).
    ``out`` must not exist or be empty; it appears only once every episode is written.
    Returns the episode paths.
    """
    root = Path(dataset_dir)
    info = _load_info(root)
    rows, rows_path = _episode_rows(root)
    names = [r.get("microhook/file") or f"episode_{r['episode_index']:04d}.h5" for r in rows]
    for name in names:
        if name != Path(name).name or not name.endswith(".h5") or name.startswith("."):
            _fail(rows_path, "microhook/file", "a plain file name ending in .h5", repr(name))
    if len(set(names)) != len(names):
        _fail(rows_path, "microhook/file", "distinct file names", "repeats")
    data: dict[Path, pa.Table] = {}
    with atomic_directory(Path(out)) as tmp:
        for row, name in zip(rows, names, strict=True):
            write_episode(tmp / name, _episode(root, info, row, rows_path, data))
    return [Path(out) / name for name in names]
