"""Torch dataset of demonstration frames with their training targets, and normalisation.

The split is by episode, never by frame (neighbouring frames are nearly identical, so a
frame split would leak the validation set into training). Episode files in the root
directory are sorted by file name; after failed episodes are dropped, the last
``val_episodes`` form the validation split and the rest the training split (the paper:
65 recordings, 60 train + 5 val). Name files so that sorting is meaningful, e.g.
``episode_0000.h5``; adding new episodes with later names moves the validation split.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import torch
from torch.utils.data import Dataset

from microhook.data.episode import (
    EpisodeError,
    FrameReader,
    PathLike,
    episode_paths,
    read_episode,
    read_episode_meta,
)
from microhook.data.targets import (
    FINE_DISTANCE_RHO,
    RHO_UM,
    action_chunks,
    frames_from_switch,
    progress_labels,
    stage_labels,
)
from microhook.files import write_text_atomic

Split = Literal["train", "val", "all"]
"""``all``: every usable episode, for episodes held out from a training elsewhere."""
ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


@dataclass(frozen=True)
class DatasetConfig:
    """How episodes become training samples."""

    chunk: int = 10
    """Action chunk length k (eq. 8)."""
    val_episodes: int = 5
    """Number of episodes held out for validation (the last ones by file name)."""
    rho: float = RHO_UM
    """Progress scale of eq. 6 (um)."""
    fine_distance_rho: float = FINE_DISTANCE_RHO
    """Stage rule: fine alignment starts within this many rho of P_thr."""
    pattern: str = "*.h5"
    """Glob of episode files in the root directory."""
    skip_failed: bool = True
    """Leave out episodes whose ``success`` is False (they teach failures)."""


def split_episodes(
    root: PathLike, config: DatasetConfig = DatasetConfig()
) -> tuple[list[Path], list[Path]]:
    """(train, val) episode paths of ``root``: the last ``val_episodes`` by name are val.

    Reads only the attributes of each file. Raises ValueError if no training episode is
    left.
    """
    paths = episode_paths(root, config.pattern)
    if config.skip_failed:
        paths = [p for p in paths if read_episode_meta(p).success]
    if config.val_episodes < 0:
        raise ValueError(f"val_episodes: expected >= 0, got {config.val_episodes}")
    n_train = len(paths) - config.val_episodes
    if n_train < 1:
        raise ValueError(
            f"{root}: {len(paths)} usable episodes matching {config.pattern!r}; need more "
            f"than val_episodes = {config.val_episodes} to leave a training split"
        )
    return paths[:n_train], paths[n_train:]


@dataclass(frozen=True)
class _Targets:
    """One episode's per-frame targets, computed once at dataset construction."""

    chunks: np.ndarray
    mask: np.ndarray
    progress: np.ndarray
    threading: np.ndarray
    stage: np.ndarray
    from_switch: np.ndarray


def _targets(path: Path, config: DatasetConfig) -> _Targets:
    ep = read_episode(path, images=False)
    try:
        progress = progress_labels(ep.position_R, ep.threading, config.rho)
        stage = stage_labels(ep.position_R, ep.threading, config.rho, config.fine_distance_rho)
        from_switch = frames_from_switch(ep.threading)
    except ValueError as exc:
        raise EpisodeError(f"{path}: field 'threading': {exc}", str(path), "threading") from exc
    chunks, mask = action_chunks(ep.position_R, ep.R_CR, config.chunk)
    return _Targets(chunks, mask, progress, ep.threading.astype(np.int64), stage, from_switch)


class EpisodeDataset(Dataset[dict[str, torch.Tensor]]):
    """Frames of one split of an episode directory, each with its targets.

    A sample is a dict of tensors:

    - ``image``: (3, H, W) uint8, RGB, channels first (convert and normalise in the model);
    - ``actions``: (k, 3) float32, the eq. 8 chunk in {C} (um, not normalised);
    - ``action_mask``: (k,) bool, False for entries padded past the episode's end;
    - ``progress``: () float32, eq. 6 label (not normalised; eq. 7 uses it raw);
    - ``threading``: () int64, the flag b_t;
    - ``stage``: () int64, :class:`microhook.data.targets.Stage`;
    - ``episode``: () int64, index into :attr:`episodes`; ``frame``: () int64, t.

    Targets are computed at construction (images are not loaded); images are read one
    frame at a time through a read-only handle per file and per process, so the dataset
    works with DataLoader workers. All episodes of a split must share one image size.
    """

    def __init__(
        self, root: PathLike, split: Split = "train", config: DatasetConfig = DatasetConfig()
    ) -> None:
        if split not in ("train", "val", "all"):
            raise ValueError(f"split: expected 'train', 'val' or 'all', got {split!r}")
        self.root = Path(root)
        self.split = split
        self.config = config
        if split == "all":
            self.episodes: list[Path] = split_episodes(root, replace(config, val_episodes=0))[0]
        else:
            train, val = split_episodes(root, config)
            self.episodes = train if split == "train" else val
        self._targets = [_targets(p, config) for p in self.episodes]
        shapes = {read_episode_meta(p).image_shape for p in self.episodes}
        if len(shapes) > 1:
            raise ValueError(f"{root}: episodes of the {split} split differ in image size {shapes}")
        self._index = np.array(
            [(e, t) for e, tg in enumerate(self._targets) for t in range(len(tg.progress))],
            dtype=np.int64,
        ).reshape(-1, 2)
        self._readers: dict[int, FrameReader] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self._index)

    def _reader(self, e: int) -> FrameReader:
        if self._pid != os.getpid():  # a forked worker: never share the parent's handles
            self._readers, self._pid = {}, os.getpid()
        if e not in self._readers:
            self._readers[e] = FrameReader(self.episodes[e])
        return self._readers[e]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        e, t = (int(v) for v in self._index[i])
        tg = self._targets[e]
        image = torch.from_numpy(self._reader(e)[t]).permute(2, 0, 1).contiguous()
        return {
            "image": image,
            "actions": torch.from_numpy(tg.chunks[t]),
            "action_mask": torch.from_numpy(tg.mask[t]),
            "progress": torch.tensor(tg.progress[t]),
            "threading": torch.tensor(tg.threading[t]),
            "stage": torch.tensor(tg.stage[t]),
            "episode": torch.tensor(e),
            "frame": torch.tensor(t),
        }

    def frame(self, i: int) -> np.ndarray:
        """The (H, W, 3) uint8 image of sample ``i`` (no targets, no tensor)."""
        e, t = (int(v) for v in self._index[i])
        return self._reader(e)[t]

    def targets(self) -> dict[str, np.ndarray]:
        """Every sample's targets stacked in sample order (no images are read)."""
        rows = [(self._targets[e], t) for e, t in self._index]
        return {
            "actions": np.stack([tg.chunks[t] for tg, t in rows]).astype(np.float32),
            "action_mask": np.stack([tg.mask[t] for tg, t in rows]),
            "progress": np.array([tg.progress[t] for tg, t in rows], dtype=np.float32),
            "threading": np.array([tg.threading[t] for tg, t in rows], dtype=np.int64),
            "stage": np.array([tg.stage[t] for tg, t in rows], dtype=np.int64),
            "from_switch": np.array([tg.from_switch[t] for tg, t in rows], dtype=np.int64),
            "episode": self._index[:, 0].copy(),
            "frame": self._index[:, 1].copy(),
        }

    def valid_actions(self) -> np.ndarray:
        """All unpadded chunk entries of the split, (N, 3) float32 in {C} (um)."""
        return np.concatenate([tg.chunks[tg.mask] for tg in self._targets])

    def progress(self) -> np.ndarray:
        """Progress labels of every frame of the split, (len(self),) float32."""
        return np.concatenate([tg.progress for tg in self._targets])

    def close(self) -> None:
        """Close the open image files (they reopen on the next access)."""
        for reader in self._readers.values():
            reader.close()
        self._readers = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_readers"] = {}  # h5py handles do not pickle; workers reopen
        return state


def _affine(x: ArrayT, mean: Any, std: Any, inverse: bool) -> ArrayT:
    if isinstance(x, torch.Tensor):
        m = torch.as_tensor(mean, dtype=x.dtype, device=x.device)
        s = torch.as_tensor(std, dtype=x.dtype, device=x.device)
    else:
        m = np.asarray(mean, dtype=x.dtype)
        s = np.asarray(std, dtype=x.dtype)
    return x * s + m if inverse else (x - m) / s


def _compand(x: ArrayT, scale: float, inverse: bool) -> ArrayT:
    """Signed log companding, s log(1 + |x|/s), and its inverse; identity for s = 0."""
    if scale <= 0:
        return x
    lib: Any = torch if isinstance(x, torch.Tensor) else np
    magnitude = lib.abs(x) / scale
    return lib.sign(x) * scale * (lib.expm1(magnitude) if inverse else lib.log1p(magnitude))


@dataclass(frozen=True)
class NormStats:
    """Mean and standard deviation of the training targets, for the losses and inference.

    Action statistics are per {C} component over the valid (mask True) chunk entries of
    the training split; progress statistics over its frames. Standard deviations are
    floored at :attr:`MIN_STD`. Keep the file with the checkpoint: a policy's outputs are
    denormalised with the statistics it was trained with.

    With ``action_compand_um`` s > 0 every action component is first companded,
    x -> sign(x) s log(1 + |x|/s) (still in um below s), and the statistics are those of
    the companded values: with s = 5 um the L1 loss then weighs a 5 um miss of a 10 um
    fine-alignment move like a 335 um miss of a 1000 um approach move (linearly, like a
    5 um miss of it).
    Files of version 1 predate the field and are linear (s = 0).
    """

    action_mean: tuple[float, float, float]
    action_std: tuple[float, float, float]
    progress_mean: float
    progress_std: float
    chunk: int
    """Chunk length k the statistics were computed for."""
    rho: float
    """Progress scale rho of the labels (um)."""
    episodes: tuple[str, ...]
    """File names of the training episodes."""
    action_compand_um: float = 0.0
    """Companding scale s of the actions (um); 0: linear."""

    VERSION: ClassVar[int] = 2
    MIN_STD: ClassVar[float] = 1e-6

    def normalize_actions(self, actions: ArrayT) -> ArrayT:
        """(..., 3) actions in um -> companded, then zero mean, unit variance per component."""
        companded = _compand(actions, self.action_compand_um, inverse=False)
        return _affine(companded, self.action_mean, self.action_std, inverse=False)

    def denormalize_actions(self, actions: ArrayT) -> ArrayT:
        """Inverse of :meth:`normalize_actions`: back to um in {C}."""
        companded = _affine(actions, self.action_mean, self.action_std, inverse=True)
        return _compand(companded, self.action_compand_um, inverse=True)

    def normalize_progress(self, progress: ArrayT) -> ArrayT:
        """Progress labels -> zero mean, unit variance."""
        return _affine(progress, self.progress_mean, self.progress_std, inverse=False)

    def denormalize_progress(self, progress: ArrayT) -> ArrayT:
        """Inverse of :meth:`normalize_progress` (eq. 7 needs the raw progress)."""
        return _affine(progress, self.progress_mean, self.progress_std, inverse=True)

    def save(self, path: PathLike) -> None:
        """Write as JSON atomically (temporary file, fsync, rename)."""
        text = json.dumps({"version": self.VERSION, **asdict(self)}, indent=2) + "\n"
        write_text_atomic(Path(path), text)

    @classmethod
    def load(cls, path: PathLike) -> NormStats:
        """Read a file written by :meth:`save`; ValueError naming the field if malformed."""
        try:
            raw = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable JSON file: {exc}") from exc
        if not isinstance(raw, dict):
            raise ValueError(f"{path}: expected a JSON object, got {type(raw).__name__}")
        if raw.get("version") not in (1, cls.VERSION):
            raise ValueError(
                f"{path}: field 'version': expected 1 or {cls.VERSION}, got {raw.get('version')!r}"
            )
        if raw["version"] == 1:
            raw = {**raw, "action_compand_um": 0.0}
        names = {f.name for f in fields(cls)}
        if set(raw) - {"version"} != names:
            raise ValueError(f"{path}: expected fields {sorted(names)}, got {sorted(raw)}")

        def number(name: str, value: Any, positive: bool = False) -> float:
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or (positive and value <= 0):
                kind = "a finite number > 0" if positive else "a finite number"
                raise ValueError(f"{path}: field '{name}': expected {kind}, got {value!r}")
            return float(value)

        def triple(name: str, positive: bool = False) -> tuple[float, float, float]:
            value = raw[name]
            if not isinstance(value, list) or len(value) != 3:
                raise ValueError(f"{path}: field '{name}': expected 3 numbers, got {value!r}")
            a, b, c = (number(name, v, positive) for v in value)
            return a, b, c

        chunk = raw["chunk"]
        if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
            raise ValueError(f"{path}: field 'chunk': expected an int >= 1, got {chunk!r}")
        episodes = raw["episodes"]
        if not isinstance(episodes, list) or not all(isinstance(e, str) for e in episodes):
            raise ValueError(f"{path}: field 'episodes': expected a list of file names")
        compand = number("action_compand_um", raw["action_compand_um"])
        if compand < 0:
            raise ValueError(f"{path}: field 'action_compand_um': expected >= 0, got {compand}")
        return cls(
            action_mean=triple("action_mean"),
            action_std=triple("action_std", positive=True),
            progress_mean=number("progress_mean", raw["progress_mean"]),
            progress_std=number("progress_std", raw["progress_std"], positive=True),
            chunk=chunk,
            rho=number("rho", raw["rho"], positive=True),
            episodes=tuple(episodes),
            action_compand_um=compand,
        )


def compute_norm_stats(train: EpisodeDataset, action_compand_um: float = 0.0) -> NormStats:
    """Statistics of a training split (refuses a validation split: that would leak it);
    ``action_compand_um`` > 0 takes them over companded actions (see :class:`NormStats`)."""
    if train.split != "train":
        raise ValueError(f"norm stats come from the training split, got split {train.split!r}")
    if action_compand_um < 0:
        raise ValueError(f"action_compand_um: expected >= 0, got {action_compand_um}")
    actions = train.valid_actions().astype(np.float64)
    if len(actions) == 0:
        raise ValueError(f"{train.root}: the training split has no frame with a future action")
    actions = _compand(actions, action_compand_um, inverse=False)
    progress = train.progress().astype(np.float64)
    std = np.maximum(actions.std(axis=0), NormStats.MIN_STD)
    mean = actions.mean(axis=0)
    return NormStats(
        action_mean=(float(mean[0]), float(mean[1]), float(mean[2])),
        action_std=(float(std[0]), float(std[1]), float(std[2])),
        progress_mean=float(progress.mean()),
        progress_std=float(max(progress.std(), NormStats.MIN_STD)),
        chunk=train.config.chunk,
        rho=train.config.rho,
        episodes=tuple(p.name for p in train.episodes),
        action_compand_um=float(action_compand_um),
    )
