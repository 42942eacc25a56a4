"""Training of MicroHookACT and the baselines on demonstration episodes.

One file to read top to bottom: build the frozen backbone, compute (or read from the
cache) its features for every training frame and every augmented copy, hold them in
memory as one tensor, normalise the targets with statistics of the training split,
then AdamW on eq. 9 with a validation loss on the held-out episodes after every epoch.
A learnable backbone (or ``use_feature_cache=False``) runs on every step's frames
instead. Devices and bf16 come from :mod:`microhook.devices`; data-parallel training
under ``torchrun`` from :mod:`microhook.train.distributed`. With ``local_source:
"roi"`` the crops of the full-resolution frames at the locator's attention peaks
(``policy.roi``) are a second cached feature array, computed after the global one. A
run directory holds::

    config.json         the PolicyConfig (checked on load)
    norm_stats.json     action/progress normalisation of the training split
    last/  best/        model.safetensors (+ backbone.safetensors when it trains) +
                        state.pt (optimizer, epoch, history; with
                        ema_decay, the weight average is model.safetensors and the
                        plain weights live in state.pt for resuming)
    history.json        per-epoch losses, samples/s, wall time
    tb/                 TensorBoard logs
    locator/            local_source "roi": the locator's config and weights (policy.roi)

Resume is exact: each epoch's sample order, copy choice and dropout come from seeds
derived from (seed, epoch), and the optimizer state is saved, so resuming after epoch e
gives the same epoch e+1 as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel
from tqdm import tqdm

from microhook.data.augment import AugmentedFrames, AugmentSpec
from microhook.data.dataset import DatasetConfig, EpisodeDataset, NormStats, compute_norm_stats
from microhook.data.episode import FrameReader
from microhook.data.feature_cache import ConcatenatedFeatures, FeatureCache
from microhook.devices import Precision, autocast, resolve_device, resolve_precision
from microhook.files import atomic_directory, write_text_atomic
from microhook.policy.backbones import Backbone, backbone_for
from microhook.policy.backbones.base import file_sha256
from microhook.policy.base import PolicyModel
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.modeling_microhook import build_model
from microhook.policy.roi import RoiCropper, check_roi_config, roi_backbone_for, training_cropper
from microhook.train import distributed
from microhook.workers import context as workers_context
from microhook.workers import pool as worker_pool

BACKBONE_WEIGHTS = "backbone.safetensors"
"""A learnable backbone's trained weights, beside model.safetensors in a checkpoint."""


class EpisodeFrames:
    """The images of one episode file as a feature-cache frames source (picklable: the
    file is opened on first access in each process)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._reader: FrameReader | None = None

    def _frames(self) -> FrameReader:
        if self._reader is None:
            self._reader = FrameReader(self.path)
        return self._reader

    def __len__(self) -> int:
        return len(self._frames())

    def content_hash(self) -> str:
        return file_sha256(self.path)

    def __getitem__(self, index: int) -> np.ndarray:
        return self._frames()[index]

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_reader": None}


Source = tuple[Any, dict[str, Any]]
"""A frames source and its cache key extra."""
FeatureArray = np.ndarray | ConcatenatedFeatures


def feature_sources(
    train_set: EpisodeDataset,
    val_set: EpisodeDataset,
    copies: int,
    seed: int,
    previous_gap: int = 0,
    colour_filter: float = 0.0,
) -> list[list[Source]]:
    """Per episode, the sources of the clean training frames, of each of their ``copies``
    augmented copies, and of the clean validation frames, in that order: one list per
    feature array that training reads. With a ``previous_gap`` (a model that reads an
    earlier frame), then one list per augmented copy of its paired previous frames:
    frame t - gap under frame t's transform, so that the change between the two is the
    scene's, not the augmentation's (the clean copies' previous frames are their own
    rows)."""
    clean = [EpisodeFrames(path) for path in train_set.episodes]
    spec = AugmentSpec(colour_filter=colour_filter)
    arrays: list[list[Source]] = [[(frames, {"augment": None}) for frames in clean]]
    for c in range(1, copies + 1):
        augmented = [AugmentedFrames(frames, spec, c, seed) for frames in clean]
        arrays.append([(frames, frames.key_extra()) for frames in augmented])
    arrays.append([(EpisodeFrames(path), {"augment": None}) for path in val_set.episodes])
    if previous_gap:
        for c in range(1, copies + 1):
            paired = [AugmentedFrames(f, spec, c, seed, previous_gap) for f in clean]
            arrays.append([(frames, frames.key_extra()) for frames in paired])
    return arrays


_FEATURE_WORKER: dict[str, Any] = {}


def _init_feature_worker(
    config: PolicyConfig,
    cache: FeatureCache,
    done: Any,
    build: Callable[[PolicyConfig], Backbone] = backbone_for,
) -> None:
    torch.set_num_threads(1)
    _FEATURE_WORKER.update(backbone=build(config), cache=cache, done=done)


def _count_done(frames: int) -> None:
    with _FEATURE_WORKER["done"].get_lock():
        _FEATURE_WORKER["done"].value += frames


def _compute_source(job: Source) -> None:
    frames, extra = job
    _FEATURE_WORKER["cache"].get_or_compute(
        _FEATURE_WORKER["backbone"], frames, extra, progress=False, on_batch=_count_done
    )


def cached_features(
    config: PolicyConfig,
    backbone: Backbone,
    arrays: list[list[Source]],
    cache: FeatureCache,
    progress: bool = True,
    build: Callable[[PolicyConfig], Backbone] = backbone_for,
    desc: str = "features",
) -> list[ConcatenatedFeatures]:
    """Features of every list of sources (see :func:`feature_sources`), each list read as
    one array of its sources' memory-mapped entries; missing entries are computed once.
    ``backbone`` is ``build(config)`` (the workers build their own; the ROI crops':
    ``policy.roi.roi_backbone_for``); ``desc`` names the progress bar.

    On a CPU, missing sources are computed in parallel by single-threaded worker
    processes (one per core): a ViT on two cores runs faster as two one-thread
    processes than as one two-thread process, and the augmentation of one source
    overlaps the other's backbone.
    """
    jobs = [job for sources in arrays for job in sources]
    missing = [job for job in jobs if cache.open(cache.key(backbone, *job)) is None]
    workers = min(len(missing), os.cpu_count() or 1)
    total = sum(len(f) for f, _ in missing)
    with tqdm(total=total, unit="frame", desc=desc, disable=not progress) as bar:
        if workers > 1 and backbone.mean_px.device.type == "cpu":
            done = workers_context().Value("q", 0)
            initargs = (config, cache, done, build)
            with worker_pool(workers, _init_feature_worker, initargs) as pool:
                result = pool.map_async(_compute_source, missing, chunksize=1)
                while not result.ready():
                    result.wait(1.0)
                    bar.update(done.value - bar.n)
                result.get()  # re-raises a worker's error here
        else:
            for frames, extra in missing:
                cache.get_or_compute(backbone, frames, extra, progress=False, on_batch=bar.update)
    stacked = [
        ConcatenatedFeatures(
            [cache.get_or_compute(backbone, f, extra, progress=False) for f, extra in sources]
        )
        for sources in arrays
    ]
    for frames, _ in jobs:
        while hasattr(frames, "base"):  # an augmented copy or ROI crops of an episode
            frames = frames.base
        if isinstance(frames, EpisodeFrames):
            frames.close()
    return stacked


def roi_cached_features(
    config: PolicyConfig,
    cropper: RoiCropper,
    arrays: list[list[Source]],
    features: list[ConcatenatedFeatures],
    cache: FeatureCache,
    progress: bool = True,
) -> list[ConcatenatedFeatures]:
    """The ROI crops' features for every list of sources, given their cached global
    ``features``: the locator places each frame's crop, then the crops are cached as
    sources of their own (keyed by the locator, the crop size and every crop's place)."""
    crops = cropper.crop_sources(arrays, features, progress)
    return cached_features(
        config, cropper.backbone, crops, cache, progress, roi_backbone_for, "ROI features"
    )


@dataclass
class Batch:
    """One step's samples; ``features`` is None while ``images`` still have to go
    through the backbone (a learnable backbone, or training without the cache)."""

    actions: torch.Tensor
    mask: torch.Tensor
    progress: torch.Tensor
    stage: torch.Tensor
    features: torch.Tensor | None = None
    images: torch.Tensor | None = None
    local_features: torch.Tensor | None = None
    """The ROI crops' cached features (``local_source: "roi"``)."""
    previous_features: torch.Tensor | None = None
    """The previous frames' features (a model with a ``previous_frame_gap``), or None
    while ``previous_images`` still have to go through the backbone (or none is read)."""
    previous_images: torch.Tensor | None = None

    def to(self, device: torch.device) -> Batch:
        # Pinned host memory copies asynchronously to a GPU; on a CPU .to() is a no-op.
        def move(tensor: torch.Tensor | None) -> torch.Tensor | None:
            if tensor is None or tensor.device == device:
                return tensor
            return tensor.pin_memory().to(device, non_blocking=True)

        return Batch(
            actions=move(self.actions),  # type: ignore[arg-type]
            mask=move(self.mask),  # type: ignore[arg-type]
            progress=move(self.progress),  # type: ignore[arg-type]
            stage=move(self.stage),  # type: ignore[arg-type]
            features=move(self.features),
            images=move(self.images),
            local_features=move(self.local_features),
            previous_features=move(self.previous_features),
            previous_images=move(self.previous_images),
        )


class SplitFrames:
    """The frames of one copy of a split (clean, or augmented copy c), read by row: the
    input of training without the feature cache."""

    def __init__(self, sources: list[Any]) -> None:
        self.sources = sources
        self.offsets = np.cumsum([0] + [len(s) for s in sources])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def read(self, rows: np.ndarray) -> np.ndarray:
        """uint8 (len(rows), H, W, 3) frames (an augmented copy augments here)."""
        part = np.searchsorted(self.offsets, rows, side="right") - 1
        return np.stack(
            [self.sources[p][int(r - self.offsets[p])] for p, r in zip(part, rows, strict=True)]
        )

    def close(self) -> None:
        for source in self.sources:
            frames = getattr(source, "base", source)
            if isinstance(frames, EpisodeFrames):
                frames.close()


def stack_features(arrays: list[FeatureArray]) -> torch.Tensor:
    """Every copy's features as ONE tensor (copies * N, C, h, w), in the cache's dtype:
    a batch is then one gather from memory, not a read per episode file and copy."""
    parts = [p for a in arrays for p in (a.parts if isinstance(a, ConcatenatedFeatures) else [a])]
    total = sum(len(p) for p in parts)
    dtype = torch.from_numpy(np.zeros(0, dtype=parts[0].dtype)).dtype
    out = torch.empty((total, *parts[0].shape[1:]), dtype=dtype)
    view = out.numpy()
    offset = 0
    for part in parts:
        view[offset : offset + len(part)] = part
        offset += len(part)
    return out


def previous_rows(targets: dict[str, np.ndarray], gap: int) -> np.ndarray:
    """For every row of a split's targets, the row of frame t - ``gap`` of the same
    episode, clamped to its first frame (rows run through each episode's frames in
    order, as ``EpisodeDataset.targets`` gives them)."""
    for name in ("episode", "frame"):
        if name not in targets:
            raise ValueError(
                f"targets: field {name!r} missing (a model with a previous_frame_gap needs "
                "each row's episode and frame, as EpisodeDataset.targets gives them)"
            )
    episode, frame = targets["episode"], targets["frame"]
    rows = np.arange(len(frame)) - np.minimum(frame, gap)
    in_order = np.array_equal(episode[rows], episode) and np.array_equal(
        frame[rows], np.maximum(frame - gap, 0)
    )
    if not in_order:
        raise ValueError(
            "targets: fields 'episode' and 'frame': expected each episode's frames in "
            "order from 0, as EpisodeDataset.targets gives them"
        )
    return rows


class SplitData:
    """One split as tensors: the normalised targets (normalised once, not per batch) and
    the inputs, either every copy's cached features as one tensor or the frames the
    backbone reads at each step.

    With a ``previous_gap`` (a model that reads an earlier frame) each row comes with its
    previous frame's input too: copy 0's (clean) is its own row of frame t - gap of the
    same episode (``previous_rows``), augmented copy c's is row t of ``previous[c - 1]``,
    the previous frames under the transforms of copy c (``feature_sources``)."""

    def __init__(
        self,
        targets: dict[str, np.ndarray],
        stats: NormStats,
        features: list[FeatureArray] | None = None,
        frames: list[SplitFrames] | None = None,
        local_features: list[FeatureArray] | None = None,
        previous_gap: int = 0,
        previous: list[FeatureArray] | list[SplitFrames] | None = None,
    ) -> None:
        if (features is None) == (frames is None):
            raise ValueError("a split needs either its features or its frames")
        self.actions = torch.from_numpy(stats.normalize_actions(targets["actions"]))
        self.mask = torch.from_numpy(targets["action_mask"])
        self.progress = torch.from_numpy(targets["progress"])
        self.stage = torch.from_numpy(targets["stage"])
        self.n = len(self.progress)
        self.local_features = stack_features(local_features) if local_features else None
        self.copies = len(features) if features is not None else len(frames or [])
        paired = list(previous or [])
        if previous_gap and len(paired) != self.copies - 1:
            raise ValueError(
                f"previous: expected the previous frames of each of the {self.copies - 1} "
                f"augmented copies, got {len(paired)}"
            )
        self.previous_rows = previous_rows(targets, previous_gap) if previous_gap else None
        # Augmented copy c's previous frames are stored as copy self.copies + c - 1.
        self.features = stack_features([*features, *paired]) if features is not None else None
        self.frames = [*frames, *paired] if frames is not None else None

    def __len__(self) -> int:
        return self.n

    def batch(self, rows: np.ndarray, copies: np.ndarray) -> Batch:
        """Rows (each from its copy), sorted by row as the trainer has always batched."""
        order = np.argsort(rows)
        rows, copies = rows[order], copies[order]
        index = torch.from_numpy(rows)
        features, images = self._inputs(rows, copies)
        local = previous_features = previous_images = None
        if self.local_features is not None:
            local = self.local_features[torch.from_numpy(copies * self.n + rows)].float()
        if self.previous_rows is not None:
            augmented = copies > 0
            previous_features, previous_images = self._inputs(
                np.where(augmented, rows, self.previous_rows[rows]),
                np.where(augmented, self.copies + copies - 1, 0),
            )
        return Batch(
            actions=self.actions[index],
            mask=self.mask[index],
            progress=self.progress[index],
            stage=self.stage[index],
            features=features,
            images=images,
            local_features=local,
            previous_features=previous_features,
            previous_images=previous_images,
        )

    def _inputs(
        self, rows: np.ndarray, copies: np.ndarray
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(features, None) of the rows, each from its copy, or (None, frames)."""
        if self.features is not None:
            return self.features[torch.from_numpy(copies * self.n + rows)].float(), None
        assert self.frames is not None
        first = self.frames[0].read(rows[:1])
        frames = np.empty((len(rows), *first.shape[1:]), dtype=np.uint8)
        for c in np.unique(copies):
            pick = copies == c
            frames[pick] = self.frames[c].read(rows[pick])
        return None, torch.from_numpy(frames).permute(0, 3, 1, 2)

    def close(self) -> None:
        for frames in self.frames or []:
            frames.close()


class LossModule(torch.nn.Module):
    """The model's eq. 9 loss as a module's forward, the one place the trainer calls the
    model: DistributedDataParallel synchronises gradients through ``forward``, and a
    backbone that runs in the step (learnable, or no cache) is part of it, as is the
    ROI crop pass (``roi``) then."""

    def __init__(
        self,
        model: torch.nn.Module,
        backbone: Backbone | None = None,
        roi: RoiCropper | None = None,
    ) -> None:
        super().__init__()
        self.model = model
        self.backbone = backbone
        self.roi = roi

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        features, local = batch.features, batch.local_features
        previous = batch.previous_features
        if features is None:
            assert self.backbone is not None and batch.images is not None
            images = batch.images
            if batch.previous_images is not None:  # one backbone pass for both frames
                images = torch.cat([images, batch.previous_images])
            with torch.set_grad_enabled(self.backbone.learnable and torch.is_grad_enabled()):
                features = self.backbone(images)
            if batch.previous_images is not None:
                features, previous = features.split(len(batch.images))
            if self.roi is not None:
                with torch.no_grad():
                    local = self.roi(batch.images, features)
        inputs = {
            "features": features,
            "actions": batch.actions,
            "mask": batch.mask,
            "progress": batch.progress,
            "stage": batch.stage,
        }
        if local is not None:
            inputs["local_features"] = local
        if previous is not None:
            inputs["previous_features"] = previous
        return self.model(inputs)


def epoch_order(
    n: int, emphasised: np.ndarray, repeats: int, rng: np.random.Generator
) -> np.ndarray:
    """One epoch's sample order: a shuffle of the ``n`` rows plus ``repeats`` more copies
    of the ``emphasised`` rows, cut back to ``n`` rows so that an epoch costs the same
    whatever the emphasis. ``repeats`` 0 is the plain permutation."""
    if repeats < 0:
        raise ValueError(f"switch_repeats: expected >= 0, got {repeats}")
    if repeats == 0 or emphasised.size == 0:
        return rng.permutation(n)
    pool = np.concatenate([np.arange(n), np.repeat(emphasised, repeats)])
    return rng.permutation(pool)[:n]


def _save_checkpoint(
    directory: Path,
    model: torch.nn.Module,
    state: dict[str, Any],
    backbone: torch.nn.Module | None = None,
) -> None:
    """Write model (+ a learnable backbone) + training state into ``directory``
    atomically (temp dir, rename)."""
    with atomic_directory(directory, replace=True) as tmp:
        weights = {k: v.contiguous() for k, v in model.state_dict().items()}
        save_file(weights, tmp / "model.safetensors")
        if backbone is not None:
            weights = {k: v.contiguous() for k, v in backbone.state_dict().items()}
            save_file(weights, tmp / BACKBONE_WEIGHTS)
        torch.save(state, tmp / "state.pt")


@dataclass
class TrainResult:
    run: Path
    history: list[dict[str, float]]
    feature_seconds: float
    train_seconds: float
    step_losses: list[float] = dataclasses.field(default_factory=list)
    """The loss of every training step of this call (not of epochs resumed from)."""
    run_by_this_process: bool = True
    """False on torchrun ranks other than 0 (their history is empty)."""

    @property
    def final(self) -> dict[str, float]:
        return self.history[-1] if self.history else {}


def evaluate_loss(
    model: PolicyModel,
    features: FeatureArray,
    targets: dict[str, np.ndarray],
    stats: NormStats,
    batch_size: int,
    rows: np.ndarray | None = None,
) -> dict[str, float]:
    """Mean loss parts over a split of cached ``features``, or over its ``rows`` only
    (model in eval mode, fixed seed, on the CPU); an empty selection gives an empty
    dict."""
    split = SplitData(targets, stats, [features], previous_gap=model.config.previous_frame_gap)
    return split_loss(LossModule(model), split, batch_size, rows)


def split_loss(
    net: LossModule,
    split: SplitData,
    batch_size: int,
    rows: np.ndarray | None = None,
    device: torch.device | None = None,
    precision: Precision = "fp32",
) -> dict[str, float]:
    """Mean loss parts of ``net`` over ``split`` (clean copy) or its ``rows``, on
    ``device`` (default: the CPU)."""
    device = device or torch.device("cpu")
    net.eval()
    torch.manual_seed(0)
    selected = np.arange(len(split)) if rows is None else np.asarray(rows)
    totals: dict[str, float] = {}
    count = 0
    with torch.no_grad(), autocast(device, precision):
        for start in range(0, len(selected), batch_size):
            batch = selected[start : start + batch_size]
            _, parts = net(split.batch(batch, np.zeros_like(batch)).to(device))
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + value * len(batch)
            count += len(batch)
    return {key: value / count for key, value in totals.items()}


def weight_average(model: torch.nn.Module, decay: float) -> AveragedModel:
    """An exponential moving average of ``model``'s weights with ``decay`` per update,
    warmed up as min(decay, (1+n)/(10+n)) after n updates so that the random
    initialisation is forgotten within the first epoch."""

    def blend(
        averages: list[torch.Tensor], currents: list[torch.Tensor], updates: torch.Tensor
    ) -> None:
        n = float(updates)
        # One fused update of every tensor, not one small kernel per parameter.
        torch._foreach_lerp_(averages, currents, 1.0 - min(decay, (1.0 + n) / (10.0 + n)))

    return AveragedModel(model, multi_avg_fn=blend)


# Fields that may differ between a run and the run it fine-tunes: the schedule, not the model.
_SCHEDULE_FIELDS = {
    "lr",
    "weight_decay",
    "batch_size",
    "epochs",
    "augment_copies",
    "grad_clip",
    "switch_repeats",
    "switch_window",
    "ema_decay",
    "seed",
}


def _differing_fields(saved: PolicyConfig, config: PolicyConfig, allowed: set[str]) -> list[str]:
    """The fields outside ``allowed`` whose values differ between the two configs."""
    return [
        f.name
        for f in dataclasses.fields(config)
        if f.name not in allowed and getattr(saved, f.name) != getattr(config, f.name)
    ]


def _check_resumable(saved: PolicyConfig, config: PolicyConfig, config_path: Path) -> None:
    """A run resumes with its own config; only ``epochs`` may grow, which extends it
    exactly (the learning rate is constant, so epoch N+1 is the same either way)."""
    differing = _differing_fields(saved, config, {"epochs"})
    if differing:
        name = differing[0]
        raise ValueError(
            f"{config_path}: the run was started with another config: field '{name}' is "
            f"{getattr(saved, name)!r} there, {getattr(config, name)!r} here; train into a "
            "new directory (only a larger 'epochs' can continue a run)"
        )
    done = _completed_epochs(config_path.parent)
    if config.epochs < done:
        raise ValueError(
            f"{config_path}: field 'epochs': expected at least {done} (the epochs this run "
            f"has completed), got {config.epochs}"
        )


def _completed_epochs(run: Path) -> int:
    history = run / "history.json"
    return len(json.loads(history.read_text())) if history.is_file() else 0


def _initial_weights(
    init_from: Path, config: PolicyConfig
) -> tuple[dict[str, Any], str, dict[str, Any] | None]:
    """The best weights of the run ``init_from``, their SHA-256 and (for a learnable
    backbone) the backbone's weights, after checking that its config builds the same
    model as ``config``."""
    saved = PolicyConfig.load(init_from / "config.json")
    differing = _differing_fields(saved, config, _SCHEDULE_FIELDS)
    if differing:
        name = differing[0]
        raise ValueError(
            f"{init_from / 'config.json'}: field '{name}': expected {getattr(config, name)!r} "
            f"(the config being trained), got {getattr(saved, name)!r}; only "
            f"{sorted(_SCHEDULE_FIELDS)} may differ when fine-tuning"
        )
    weights = init_from / "best" / "model.safetensors"
    if not weights.is_file():
        raise FileNotFoundError(f"{weights}: no checkpoint to fine-tune from")
    backbone = None
    if config.learnable_backbone:
        backbone_file = init_from / "best" / BACKBONE_WEIGHTS
        if not backbone_file.is_file():
            raise FileNotFoundError(f"{backbone_file}: no trained backbone to fine-tune from")
        backbone = load_file(backbone_file)
    return load_file(weights), "sha256:" + file_sha256(weights), backbone


def training_splits(
    config: PolicyConfig, data: Path, val_episodes: int
) -> tuple[EpisodeDataset, EpisodeDataset]:
    """The (train, val) splits of ``data`` that ``train`` uses for ``config``: the last
    ``val_episodes`` usable episodes by file name are the validation split."""
    dataset_config = DatasetConfig(chunk=config.chunk, rho=config.rho_um, val_episodes=val_episodes)
    return (
        EpisodeDataset(data, "train", dataset_config),
        EpisodeDataset(data, "val", dataset_config),
    )


def prepare_features(
    config: PolicyConfig,
    data: Path,
    *,
    cache: FeatureCache | None = None,
    progress: bool = True,
    val_episodes: int = 5,
    device: str = "auto",
) -> float:
    """Fill the feature cache with everything ``train`` will read for ``config`` on
    ``data`` (so several trainings on one backbone can then run side by side); returns
    the seconds spent (a few, for hashing the episodes, when all is cached already)."""
    train_set, val_set = training_splits(config, data, val_episodes)
    start = time.perf_counter()
    sources = feature_sources(
        train_set,
        val_set,
        config.augment_copies,
        config.seed,
        config.previous_frame_gap,
        config.augment_colour_filter,
    )
    backbone = backbone_for(config).to(resolve_device(device))
    cache = cache or FeatureCache()
    features = cached_features(config, backbone, sources, cache, progress)
    if config.local_source == "roi":
        cropper = training_cropper(config, backbone)
        roi_cached_features(
            config, cropper.to(backbone.mean_px.device), sources, features, cache, progress
        )
    train_set.close()
    val_set.close()
    return time.perf_counter() - start


def _rng_state(device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None]:
    cuda = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    return torch.get_rng_state(), cuda


def _set_rng_state(state: tuple[torch.Tensor, torch.Tensor | None], device: torch.device) -> None:
    torch.set_rng_state(state[0])
    if state[1] is not None:
        torch.cuda.set_rng_state(state[1], device)


def train(
    config: PolicyConfig,
    data: Path,
    run: Path,
    *,
    resume: bool = False,
    cache: FeatureCache | None = None,
    progress: bool = True,
    max_epochs: int | None = None,
    val_episodes: int = 5,
    bar_position: int | None = None,
    init_from: Path | None = None,
    device: str = "auto",
    precision: str = "auto",
    micro_batches: int = 1,
    use_feature_cache: bool = True,
) -> TrainResult:
    """Train ``config`` on the episodes in ``data`` into the run directory ``run``.

    ``max_epochs`` stops early (for tests and interrupted runs); ``bar_position`` places
    the progress bar when several trainings share a terminal; ``resume`` continues
    from ``run/last`` with the saved config, which must equal ``config``. The last
    ``val_episodes`` episodes by file name are the validation split (the paper: 5).
    ``init_from`` fine-tunes a trained run (a round of ``microhook correct``): its best
    weights and its normalisation start the training, with a fresh optimizer, and
    ``run/init_from.json`` records where they came from.

    ``device`` and ``precision`` are resolved by :mod:`microhook.devices`. A learnable
    backbone, or ``use_feature_cache=False``, runs the backbone on every step's frames
    (augmented copies augmented as they are read) instead of reading cached features.
    ``micro_batches`` splits each step's batch into that many shards whose gradients
    are averaged (gradient accumulation); under ``torchrun`` every rank trains its own
    shards and DDP averages them (:mod:`microhook.train.distributed`): only rank 0
    logs, validates and writes the run directory.
    """
    run = Path(run)
    for name in ("switch_repeats", "switch_window"):
        if getattr(config, name) < 0:
            raise ValueError(f"config field '{name}': expected >= 0, got {getattr(config, name)}")
    if not 0.0 <= config.ema_decay < 1.0:
        raise ValueError(f"config field 'ema_decay': expected in [0, 1), got {config.ema_decay}")
    if config.local_source == "roi":
        check_roi_config(config)
    if micro_batches < 1:
        raise ValueError(f"micro_batches: expected >= 1, got {micro_batches}")
    if val_episodes < 1:
        # The best checkpoint is chosen on the validation loss, and the report plots it.
        raise ValueError(f"val_episodes (--val-episodes): expected at least 1, got {val_episodes}")
    target = resolve_device(device)
    ranks = distributed.from_environment(target)
    target = distributed.rank_device(target, ranks)
    numerics = resolve_precision(precision, target)
    shards = ranks.world * micro_batches
    if config.batch_size < shards:
        raise ValueError(
            f"config field 'batch_size': expected at least {shards} (ranks x micro_batches), "
            f"got {config.batch_size}"
        )
    config_path = run / "config.json"
    if resume:
        _check_resumable(PolicyConfig.load(config_path), config, config_path)
    if ranks.is_main:
        run.mkdir(parents=True, exist_ok=True)
        write_text_atomic(config_path, config.to_json())
    cache = cache or FeatureCache()
    torch.manual_seed(config.seed)

    train_set, val_set = training_splits(config, data, val_episodes)
    initial = _initial_weights(Path(init_from), config) if init_from is not None else None
    if initial is not None:
        stats = NormStats.load(Path(init_from) / "norm_stats.json")
    else:
        stats = compute_norm_stats(train_set, config.action_compand_um)
    if ranks.is_main:
        if initial is not None:
            record = {"run": str(init_from), "checkpoint": "best", "weights": initial[1]}
            write_text_atomic(run / "init_from.json", json.dumps(record, indent=2))
        stats.save(run / "norm_stats.json")
    train_targets, val_targets = train_set.targets(), val_set.targets()

    backbone = backbone_for(config).to(target)
    in_step = backbone.learnable or not use_feature_cache
    if ranks.is_main:
        write_text_atomic(run / "backbone.json", json.dumps(backbone.describe(), indent=2))
    roi = None
    if config.local_source == "roi":
        # A resumed run keeps the locator it copied; a new one copies it now (rank 0).
        roi = training_cropper(config, backbone, run, resume, ranks.is_main).to(target)
    start = time.perf_counter()
    gap = config.previous_frame_gap
    sources = feature_sources(
        train_set, val_set, config.augment_copies, config.seed, gap, config.augment_colour_filter
    )
    local: list[ConcatenatedFeatures] | None = None
    if in_step:
        inputs: list[Any] = [SplitFrames([f for f, _ in s]) for s in sources]
    else:
        # Rank 0 fills the cache; the others then only open its entries.
        if ranks.is_main:
            inputs = cached_features(config, backbone, sources, cache, progress)
            if roi is not None:
                local = roi_cached_features(config, roi, sources, inputs, cache, progress)
        ranks.barrier()
        if not ranks.is_main:
            inputs = cached_features(config, backbone, sources, cache, False)
            if roi is not None:
                local = roi_cached_features(config, roi, sources, inputs, cache, False)
    # inputs: clean, augmented copies, val, then (with a gap) the copies' previous frames;
    # local (ROI crops, cached only): clean, augmented copies, val
    kind, train_copies = ("frames" if in_step else "features"), 1 + config.augment_copies
    train_local = val_local = None
    if local is not None:
        train_local, val_local = local[:train_copies], local[train_copies : train_copies + 1]
    train_data = SplitData(
        train_targets,
        stats,
        local_features=train_local,
        previous_gap=gap,
        previous=inputs[train_copies + 1 :],
        **{kind: inputs[:train_copies]},
    )
    val_data = SplitData(
        val_targets,
        stats,
        local_features=val_local,
        previous_gap=gap,
        **{kind: [inputs[train_copies]]},
    )
    feature_seconds = time.perf_counter() - start
    train_set.close()
    val_set.close()

    model = build_model(config, backbone.out_channels, backbone.grid_size()).to(target)
    trained_backbone = backbone if backbone.learnable else None
    parameters = list(model.parameters())
    if trained_backbone is not None:
        parameters += list(trained_backbone.parameters())
    # The fused kernel updates every tensor in one pass (CPU and CUDA; MPS: foreach).
    fused = {"fused": True} if target.type in ("cpu", "cuda") else {"foreach": True}
    optimizer = torch.optim.AdamW(
        parameters, lr=config.lr, weight_decay=config.weight_decay, **fused
    )
    history: list[dict[str, float]] = []
    first_epoch = 0
    best = float("inf")
    if initial is not None:
        model.load_state_dict(initial[0])
        if trained_backbone is not None:
            trained_backbone.load_state_dict(initial[2])
    average = weight_average(model, config.ema_decay) if config.ema_decay > 0 else None
    backbone_average = (
        weight_average(trained_backbone, config.ema_decay)
        if average is not None and trained_backbone is not None
        else None
    )
    if resume and (run / "last").exists():
        state = torch.load(run / "last" / "state.pt", weights_only=False, map_location=target)
        if average is None:
            model.load_state_dict(load_file(run / "last" / "model.safetensors"))
            if trained_backbone is not None:
                trained_backbone.load_state_dict(load_file(run / "last" / BACKBONE_WEIGHTS))
        else:
            model.load_state_dict(state["training_weights"])
            average.load_state_dict(state["average"])
            if trained_backbone is not None and backbone_average is not None:
                trained_backbone.load_state_dict(state["training_backbone"])
                backbone_average.load_state_dict(state["backbone_average"])
        optimizer.load_state_dict(state["optimizer"])
        history, first_epoch, best = state["history"], state["epoch"] + 1, state["best"]
    validated = LossModule(
        model if average is None else average.module,
        backbone if backbone_average is None else backbone_average.module,
        roi,
    )
    net: torch.nn.Module = LossModule(model, backbone, roi)
    if ranks.distributed:
        net = DistributedDataParallel(
            net,
            device_ids=[target.index] if target.type == "cuda" else None,
            # HLF's stage policies see no sample in a batch without their stage.
            find_unused_parameters=config.method == "hlf",
        )

    writer = None
    if ranks.is_main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run / "tb"))
    n = len(train_data)
    near_switch, val_near_switch = (
        np.flatnonzero(np.abs(t["from_switch"]) <= config.switch_window)
        for t in (train_targets, val_targets)
    )
    steps_per_epoch = (n + config.batch_size - 1) // config.batch_size
    mine = range(ranks.rank * micro_batches, (ranks.rank + 1) * micro_batches)
    last_epoch = config.epochs if max_epochs is None else min(config.epochs, max_epochs)
    step_losses: list[float] = []
    train_start = time.perf_counter()
    for epoch in range(first_epoch, last_epoch):
        epoch_start = time.perf_counter()
        net.train()
        rng = np.random.default_rng([config.seed, epoch])
        order = epoch_order(n, near_switch, config.switch_repeats, rng)
        copies = rng.integers(0, train_data.copies, size=n)
        # Each shard draws its dropout and CVAE noise from its own stream.
        streams = {}
        for shard in mine:
            torch.manual_seed(distributed.shard_seed(config.seed, epoch, shard))
            streams[shard] = _rng_state(target)
        sums: dict[str, float] = {}
        steps = 0
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"{run.name} epoch {epoch + 1}/{config.epochs}",
            position=bar_position,
            unit="step",
            disable=not (progress and ranks.is_main),
        )
        for step in bar:
            rows = order[step * config.batch_size : (step + 1) * config.batch_size]
            if len(rows) < shards:
                continue  # a last step too small to give every shard a sample
            parts = _train_step(
                net,
                train_data,
                distributed.shard_rows(rows, shards),
                copies,
                mine,
                streams,
                target,
                numerics,
            )
            torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
            optimizer.step()
            if average is not None:
                average.update_parameters(model)
            if backbone_average is not None and trained_backbone is not None:
                backbone_average.update_parameters(trained_backbone)
            parts = distributed.average_parts(parts, ranks, target)
            for key, value in parts.items():
                sums[key] = sums.get(key, 0.0) + value
            steps += 1
            step_losses.append(parts["loss"])
            rate = (step + 1) * config.batch_size / (time.perf_counter() - epoch_start)
            bar.set_postfix(loss=f"{parts['loss']:.3f}", samples_s=f"{rate:.0f}")
            if writer is not None:
                writer.add_scalar("train/step_loss", parts["loss"], epoch * steps_per_epoch + step)
        steps_seconds = time.perf_counter() - epoch_start
        if not ranks.is_main:
            ranks.barrier()  # rank 0 validates and writes the checkpoints
            continue
        train_parts = {f"train_{k}": v / max(steps, 1) for k, v in sums.items()}
        val_parts = {
            f"val_{k}": v
            for k, v in split_loss(
                validated, val_data, config.batch_size, None, target, numerics
            ).items()
        }
        # The few frames around t_thr decide the switch to threading closed-loop
        # (docs/policy.md), and the loss over all frames hardly sees them.
        near = split_loss(validated, val_data, config.batch_size, val_near_switch, target, numerics)
        val_parts.update({f"val_switch_{k}": v for k, v in near.items()})
        seconds = time.perf_counter() - epoch_start
        record = {
            "epoch": epoch + 1,
            **train_parts,
            **val_parts,
            "epoch_seconds": seconds,
            "samples_per_s": n / seconds,
            "step_samples_per_s": n / steps_seconds,
        }
        history.append(record)
        assert writer is not None
        for key, value in record.items():
            writer.add_scalar(f"epoch/{key}", value, epoch + 1)
        state = {
            "optimizer": optimizer.state_dict(),
            "epoch": epoch,
            "history": history,
            "best": min(best, record["val_loss"]),
        }
        if average is not None:
            state["training_weights"] = model.state_dict()
            state["average"] = average.state_dict()
        if backbone_average is not None and trained_backbone is not None:
            state["training_backbone"] = trained_backbone.state_dict()
            state["backbone_average"] = backbone_average.state_dict()
        saved_backbone = validated.backbone if trained_backbone is not None else None
        if record["val_loss"] < best:
            best = record["val_loss"]
            _save_checkpoint(run / "best", validated.model, state, saved_backbone)
        _save_checkpoint(run / "last", validated.model, state, saved_backbone)
        write_text_atomic(run / "history.json", json.dumps(history, indent=2))
        ranks.barrier()
    if writer is not None:
        writer.close()
    train_data.close()
    val_data.close()
    if ranks.distributed:
        ranks.barrier()
    return TrainResult(
        run,
        history,
        feature_seconds,
        time.perf_counter() - train_start,
        step_losses,
        ranks.is_main,
    )


def _train_step(
    net: torch.nn.Module,
    data: SplitData,
    shard_rows: list[np.ndarray],
    copies: np.ndarray,
    mine: range,
    streams: dict[int, tuple[torch.Tensor, torch.Tensor | None]],
    device: torch.device,
    precision: Precision,
) -> dict[str, float]:
    """Forward and backward of this process's shards of one step (gradients averaged
    over its shards here and over the ranks by DDP); returns the mean loss parts."""
    net.zero_grad(set_to_none=True)
    sums: dict[str, float] = {}
    for i, shard in enumerate(mine):
        rows = shard_rows[shard]
        batch = data.batch(rows, copies[rows]).to(device)
        last = i == len(mine) - 1
        # DDP's all-reduce once per step, after the last shard's backward.
        sync = net.no_sync() if isinstance(net, DistributedDataParallel) and not last else None
        if len(mine) > 1:
            _set_rng_state(streams[shard], device)
        with contextlib.ExitStack() as stack:
            if sync is not None:
                stack.enter_context(sync)
            with autocast(device, precision):
                loss, parts = net(batch)
            (loss / len(mine) if len(mine) > 1 else loss).backward()
        if len(mine) > 1:
            streams[shard] = _rng_state(device)
        for key, value in parts.items():
            sums[key] = sums.get(key, 0.0) + value / len(mine)
    return sums
