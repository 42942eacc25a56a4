"""Open-loop screening of a trained run on its validation episodes: the switch to
threading, the in-plane response and the correction of the offset to the loop,
teacher-forced on the demonstrations' own frames; and the demonstrations' own press
timing in fine alignment (``press_timing``).

This module owns the screen: finding a run's validation episodes (the trainer's split,
checked against the training episodes the run's ``norm_stats.json`` lists), running the
policy model on every one of their frames (features from the feature cache, the
backbone where it has none, and a trained backbone always; a ROI run's crops as its
training cached them; a run with a ``previous_frame_gap`` also reads each frame's
previous frame, as training pairs them), the metrics, the JSON summary and its table.
``microhook diagnose open-loop`` (``evaluate/diagnose.py``) is its command;
``docs/evaluation.md`` ("Open-loop screening") says how to read it.

Definitions (frames are control cycles, 150 ms apart):

* The demonstration's switch t_thr is its first frame with the threading flag b_t = 1
  (the frame whose command is the first threading move; ``data.targets``).
* A **thread step** is a move whose component along R's Z is less than half a thread
  step from the thread step s (``|d_Rz - s| < s/2``) and whose component along R's Y is
  under an eighth of it (``|d_Ry| < s/8``); s is the median R's Z move of the
  demonstrations' threading frames (the scripted expert's ``thread_step_um``, 8 um, on
  its demonstrations). Threading moves along R's Z alone (R's X corrections aside).
  With the camera tilted 30 deg, a move with ``|d_Ry| < 1`` um has ``d_Rz`` within
  0.6 um of 1.15 times its C's Z step: under 3 um for fine alignment (C's Z steps of 0
  or 2 um), over 16.7 um for the approach (15 um and more). The scripted expert's moves
  as the stage makes them (whole um in {R}) fall at least 1 um outside the bounds.
* The policy's **action switch** is the first frame whose predicted chunk's first step
  is a thread step; its **progress switch** (MicroHookACT and its variant without
  adaptation) the first frame whose predicted progress is at or above 0 (eq. 6: 0 at
  t_thr), and HLF's **stage switch** the first frame whose stage is threading (the
  selector's stage carried along the episode, as in a rollout). The last two are the
  switches a rollout records (``rollout.threading_flag``).
* The lag is the policy's switch minus t_thr, in cycles: an episode switches **early**
  below 0, **on time** from 0 to ``LATE_CYCLES``, **late** beyond, or **never**.
* The **response** compares, over the frames of one stage label (``data.targets.Stage``:
  the coarse moves and approach, fine alignment, threading), the move a closed-loop
  call executes (the chunk's cumulative step ``executed_steps``) with the
  demonstration's: the gain is the
  least-squares slope of the policy's move on the demonstration's, each axis about its
  own mean (for x and y together: one slope for both axes), the correlation Pearson's
  (pooled the same way) and the error the root mean square of the move's difference
  (um; for x and y, of its in-plane length). Its mean ratio is the policy's mean move
  projected on the demonstration's mean move, over that move's length squared: 1 when on
  average it moves as far, 0 when it stays put (a policy that hovers far above the loop
  has a coarse C-Z mean ratio near 0, whatever its gain).
* The **correction** asks whether the in-plane moves of fine alignment close the
  needle's in-plane offset from the loop, ``R_CR (loop_R - tip_R)`` in C's x and y (the
  episode's true positions), on the frames whose chunk of k moves is all fine alignment
  (the threading moves along R's Z have a component along C's y). Its gain is the
  least-squares slope of a move on the offset (both axes pooled, each about its own
  mean): the fraction of the offset that the move removes, for the executed move and
  for the whole chunk, of the policy and of the demonstration on the same frames. The
  response compares the policy with the demonstration's realised moves, whose slips and
  press timing no image predicts, so a policy that copies the demonstrator's intent has
  a response gain under 1; the correction compares both with what the image shows, so
  such a policy has the demonstration's correction gain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from microhook.data.dataset import DatasetConfig, EpisodeDataset, NormStats, split_episodes
from microhook.data.episode import read_episode
from microhook.data.feature_cache import FeatureCache
from microhook.data.targets import Stage
from microhook.devices import Precision, autocast
from microhook.policy.base import PolicyModel
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.inference import Policy
from microhook.train.trainer import (
    SplitFrames,
    cached_features,
    feature_sources,
    previous_rows,
    roi_cached_features,
    training_splits,
)

LATE_CYCLES = 2
"""A switch later than this many cycles after the demonstration's is late."""
PROGRESS_AT_SWITCH = 0.0
"""Eq. 6's progress at t_thr: negative before, positive while threading."""
RESPONSE_STAGES = {"coarse": Stage.COARSE, "fine": Stage.FINE, "threading": Stage.THREADING}
"""The stage labels the response is measured on, by their name in the summary."""
AXES = {"xy": (0, 1), "x": (0,), "y": (1,), "z": (2,)}
"""Components of {C} compared by the response, by their name in the summary."""


@dataclass(frozen=True)
class Demonstrations:
    """The validation episodes, their training targets in sample order and each one's
    R_CR."""

    names: list[str]
    targets: dict[str, np.ndarray]
    """``EpisodeDataset.targets()``: per frame, ``actions`` (k, 3) in {C} (um),
    ``action_mask``, ``progress``, ``threading``, ``stage``, ``episode``, ``frame``."""
    R_CR: list[np.ndarray]
    offsets_C: list[np.ndarray | None]
    """Per episode, (T, 3): each frame's offset from the needle tip to the loop in {C}
    (um), ``R_CR (loop_R - tip_R)`` from its simulator ground truth (None: a recording
    without one, such as the rig's)."""

    @classmethod
    def from_split(cls, split: EpisodeDataset) -> Demonstrations:
        episodes = [read_episode(path, images=False) for path in split.episodes]
        return cls(
            names=[path.name for path in split.episodes],
            targets=split.targets(),
            R_CR=[ep.R_CR for ep in episodes],
            offsets_C=[
                None if ep.gt is None else (ep.gt.loop_R - ep.gt.tip_R) @ ep.R_CR.T
                for ep in episodes
            ],
        )

    def offsets(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 3) offsets from the tip to the loop in {C} (um) of sample rows, all
        of episodes with ground truth."""
        t = self.targets
        by_episode = [self.offsets_C[e] for e in t["episode"][rows]]
        if any(offsets is None for offsets in by_episode):
            raise ValueError("rows: expected rows of episodes with simulator ground truth")
        return np.array(
            [offsets[f] for offsets, f in zip(by_episode, t["frame"][rows], strict=True)]
        ).reshape(len(rows), 3)

    def rows(self, episode: int) -> np.ndarray:
        """The sample rows of episode ``episode``, in frame order."""
        return np.flatnonzero(self.targets["episode"] == episode)

    def fine_chunks(self, rows: np.ndarray) -> np.ndarray:
        """The rows of ``rows`` whose whole chunk is fine alignment: threading moves go
        along R's Z, which has a component along C's y (the camera is tilted)."""
        t = self.targets
        last = t["actions"].shape[1] - 1
        ahead = np.minimum(rows + last, len(t["frame"]) - 1)
        whole = (
            (t["stage"][rows] == Stage.FINE)
            & (t["stage"][ahead] == Stage.FINE)
            & (t["episode"][ahead] == t["episode"][rows])
            & (t["frame"][ahead] == t["frame"][rows] + last)
        )
        return rows[whole]

    def with_ground_truth(self, rows: np.ndarray) -> np.ndarray:
        """The rows of ``rows`` whose episode has simulator ground truth."""
        known = np.array([offsets is not None for offsets in self.offsets_C])
        return rows[known[self.targets["episode"][rows]]]


@dataclass
class Predictions:
    """The policy's output on every frame, in the demonstrations' sample order."""

    chunks: np.ndarray
    """(N, k, 3) cumulative moves in {C} (um)."""
    progress: np.ndarray | None = None
    """(N,) predicted progress (methods that predict it)."""
    stage: np.ndarray | None = None
    """(N,) int stage (HLF)."""


class Features(Protocol):
    """Feature maps by sample row: ``features[rows]`` is (len(rows), C, h, w)."""

    def __len__(self) -> int: ...

    def __getitem__(self, rows: np.ndarray) -> np.ndarray | torch.Tensor: ...


class BackboneFeatures:
    """Features of a split's frames through a backbone, computed as they are read (a
    trained backbone, whose features no cache holds)."""

    def __init__(self, frames: SplitFrames, policy: Policy) -> None:
        self.frames = frames
        self.policy = policy

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, rows: np.ndarray) -> torch.Tensor:
        images = torch.from_numpy(self.frames.read(np.asarray(rows))).permute(0, 3, 1, 2)
        with torch.inference_mode(), autocast(self.policy.device, self.policy.precision):
            return self.policy.backbone(images.to(self.policy.device))


@torch.inference_mode()
def predict(
    model: PolicyModel,
    stats: NormStats,
    features: Features,
    episode: np.ndarray,
    device: torch.device,
    precision: Precision = "fp32",
    batch_size: int = 64,
    local_features: Features | None = None,
    previous: np.ndarray | None = None,
) -> Predictions:
    """The model's chunks (denormalised to um) and progress on every row of ``features``
    (with ``local_features``, the same rows' ROI crop maps of a ``local_source: "roi"``
    run; with ``previous``, each row's previous frame's row of ``features``, read by a
    model with a ``previous_frame_gap``: ``train.trainer.previous_rows``).

    A model with stages (HLF) is run twice: once for the selector's choice on each frame,
    then with each frame's stage the latest chosen so far in its ``episode``, the stage a
    rollout through these frames would carry."""

    def run(stage: np.ndarray | None) -> tuple[list[np.ndarray], dict[str, list[np.ndarray]]]:
        chunks: list[np.ndarray] = []
        extra: dict[str, list[np.ndarray]] = {"progress": [], "stage": []}
        for start in range(0, len(features), batch_size):
            rows = np.arange(start, min(start + batch_size, len(features)))
            x = torch.as_tensor(features[rows]).to(device).float()
            given = None if stage is None else torch.from_numpy(stage[rows]).to(device)
            local = earlier = None
            if local_features is not None:
                local = torch.as_tensor(local_features[rows]).to(device).float()
            if previous is not None:
                earlier = torch.as_tensor(features[previous[rows]]).to(device).float()
            with autocast(device, precision):
                out = model.predict_action_chunk(x, given, previous=earlier, local_features=local)
            chunks.append(out.chunk.float().cpu().numpy().astype(np.float64))
            for name in extra:
                value = getattr(out, name)
                if value is not None:
                    extra[name].append(value.float().cpu().numpy())
        return chunks, extra

    chunks, extra = run(None)
    if extra["stage"]:
        chosen = np.concatenate(extra["stage"]).astype(np.int64)
        carried = chosen.copy()
        for e in np.unique(episode):
            rows = np.flatnonzero(episode == e)
            carried[rows] = np.maximum.accumulate(chosen[rows])
        chunks, extra = run(carried)
    return Predictions(
        chunks=stats.denormalize_actions(np.concatenate(chunks)),
        progress=np.concatenate(extra["progress"]) if extra["progress"] else None,
        stage=np.concatenate(extra["stage"]).astype(np.int64) if extra["stage"] else None,
    )


def thread_steps(steps_C: np.ndarray, R_CR: np.ndarray, thread_step_um: float) -> np.ndarray:
    """Which (N, 3) moves in {C} are thread steps (module docstring), (N,) bool."""
    steps_R = np.asarray(steps_C, dtype=np.float64) @ np.asarray(R_CR)  # v_R = R_CR^T v_C
    along_z = np.abs(steps_R[:, 2] - thread_step_um) < thread_step_um / 2
    return along_z & (np.abs(steps_R[:, 1]) < thread_step_um / 8)


def demonstrated_thread_step(demos: Demonstrations) -> float:
    """The median move along R's Z of the demonstrations' threading frames (um)."""
    t = demos.targets
    moves = []
    for e, R_CR in enumerate(demos.R_CR):
        rows = demos.rows(e)
        rows = rows[(t["stage"][rows] == Stage.THREADING) & t["action_mask"][rows, 0]]
        moves.append((t["actions"][rows, 0] @ R_CR)[:, 2])
    along_z = np.concatenate(moves)
    if along_z.size == 0:
        raise ValueError(
            f"validation episodes {demos.names}: field 'threading': no threading frame with "
            "a next move, so the thread step is unknown"
        )
    return float(np.median(along_z))


def _first(flags: np.ndarray) -> int | None:
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else None


def switch_record(frame: int | None, demonstrated: int) -> dict[str, Any]:
    """A policy switch at ``frame`` (None: never) against the demonstration's."""
    if frame is None:
        return {"frame": None, "lag": None, "verdict": "never"}
    lag = frame - demonstrated
    verdict = "early" if lag < 0 else "late" if lag > LATE_CYCLES else "on_time"
    return {"frame": frame, "lag": lag, "verdict": verdict}


def response(predicted: np.ndarray, demonstrated: np.ndarray) -> dict[str, Any]:
    """Gain, correlation and RMS error (um) of (N, axes) predicted moves against the
    demonstrated ones, each axis about its own mean, and the ratio of their mean moves
    (module docstring); None where undefined."""
    n = len(predicted)
    if n == 0:
        return {"frames": 0, "gain": None, "correlation": None, "rms_um": None, "mean_ratio": None}
    p = predicted - predicted.mean(axis=0)
    d = demonstrated - demonstrated.mean(axis=0)
    covariance, p_var, d_var = float((p * d).sum()), float((p * p).sum()), float((d * d).sum())
    tiny = 1e-12 * n
    gain = covariance / d_var if d_var > tiny else None
    correlation = covariance / math.sqrt(p_var * d_var) if min(p_var, d_var) > tiny else None
    rms = math.sqrt(float(((predicted - demonstrated) ** 2).sum(axis=1).mean()))
    mean_p, mean_d = predicted.mean(axis=0), demonstrated.mean(axis=0)
    length = float(mean_d @ mean_d)
    mean_ratio = float(mean_p @ mean_d) / length if length > 1e-12 else None
    return {
        "frames": n,
        "gain": gain,
        "correlation": correlation,
        "rms_um": rms,
        "mean_ratio": mean_ratio,
    }


def _stage_response(
    demos: Demonstrations, predictions: Predictions, rows: np.ndarray, executed_steps: int
) -> dict[str, dict[str, Any]]:
    t = demos.targets
    step = executed_steps - 1
    by_stage = {}
    for name, stage in RESPONSE_STAGES.items():
        picked = rows[(t["stage"][rows] == stage) & t["action_mask"][rows, step]]
        predicted = predictions.chunks[picked, step]
        demonstrated = t["actions"][picked, step].astype(np.float64)
        by_stage[name] = {
            axis: response(predicted[:, list(cols)], demonstrated[:, list(cols)])
            for axis, cols in AXES.items()
        }
    return by_stage


def slope(moves: np.ndarray, offsets: np.ndarray) -> float | None:
    """Least-squares slope of (N, axes) moves on offsets, axes pooled, each about its own
    mean; None when the offsets do not vary (or there are none)."""
    if len(offsets) == 0:
        return None
    m = moves - moves.mean(axis=0)
    o = offsets - offsets.mean(axis=0)
    spread = float((o * o).sum())
    return float((m * o).sum()) / spread if spread > 1e-12 * max(len(o), 1) else None


def _correction(
    demos: Demonstrations, predictions: Predictions, rows: np.ndarray, executed_steps: int
) -> dict[str, Any]:
    """The correction of fine alignment's in-plane offset (module docstring)."""
    t = demos.targets
    last = predictions.chunks.shape[1] - 1
    picked = demos.with_ground_truth(demos.fine_chunks(rows))
    offsets = demos.offsets(picked)[:, :2]
    result: dict[str, Any] = {"frames": len(picked)}
    for name, step in (("executed", executed_steps - 1), ("chunk", last)):
        result[name] = {
            "policy": slope(predictions.chunks[picked, step, :2], offsets),
            "demonstration": slope(t["actions"][picked, step, :2].astype(np.float64), offsets),
        }
    return result


PRESS_TIMING_BINS_UM = ((0.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, 16.0), (16.0, math.inf))
"""In-plane offsets (um) by which ``press_timing`` groups the frames."""
PRESS_TIMING_STEPS = (1, 2, 4, 10)
"""Steps of the chunk at which ``press_timing`` reads the move."""


def press_timing(demos: Demonstrations) -> dict[str, Any]:
    """How soon the demonstrations move towards the loop in fine alignment, by offset.

    Over the frames whose whole chunk is fine alignment (of episodes with ground truth):
    the component towards the loop of the cumulative move after each of
    ``PRESS_TIMING_STEPS`` steps, per bin of the in-plane offset: the share of frames
    that moved more than 0.5 um towards it, and the move's median and mean, the optima
    of an L1 and of an L2 loss on frames that look alike.
    """
    t = demos.targets
    rows = demos.with_ground_truth(demos.fine_chunks(np.arange(len(t["frame"]))))
    offsets = demos.offsets(rows)[:, :2]
    size = np.linalg.norm(offsets, axis=1)
    table = []
    for low, high in PRESS_TIMING_BINS_UM:
        picked = (size >= low) & (size < high)
        for step in PRESS_TIMING_STEPS:
            if step > t["actions"].shape[1] or not picked.any():
                continue
            moves = t["actions"][rows[picked], step - 1, :2].astype(np.float64)
            towards = (moves * offsets[picked]).sum(axis=1) / size[picked]
            table.append(
                {
                    "offset_um": [low, None if math.isinf(high) else high],
                    "frames": int(picked.sum()),
                    "steps": step,
                    "moved_share": float(np.mean(towards > 0.5)),
                    "median_um": float(np.median(towards)),
                    "mean_um": float(towards.mean()),
                }
            )
    return {"episodes": len(demos.names), "frames": len(rows), "table": table}


def format_press_timing(report: dict[str, Any]) -> str:
    """``press_timing``'s table as plain text."""
    lines = [
        f"fine alignment's move towards the loop, {report['episodes']} episodes, "
        f"{report['frames']} frames whose chunk is all fine alignment",
        f"  {'offset um':<11}{'frames':>7}{'steps':>6}{'moved':>7}{'median':>8}{'mean':>7}",
    ]
    for r in report["table"]:
        low, high = r["offset_um"]
        span = f"{low:g}-{high:g}" if high is not None else f">= {low:g}"
        lines.append(
            f"  {span:<11}{r['frames']:>7}{r['steps']:>6}{100 * r['moved_share']:>6.0f}%"
            f"{r['median_um']:>8.2f}{r['mean_um']:>7.2f}"
        )
    return "\n".join(lines)


def _switch_sources(
    predictions: Predictions, R_CR: np.ndarray, rows: np.ndarray, thread_step_um: float
) -> dict[str, np.ndarray]:
    """Per frame of ``rows``, whether each of the policy's switch signals says threading."""
    sources = {"action": thread_steps(predictions.chunks[rows, 0], R_CR, thread_step_um)}
    if predictions.progress is not None:
        sources["progress"] = predictions.progress[rows] >= PROGRESS_AT_SWITCH
    if predictions.stage is not None:
        sources["stage"] = predictions.stage[rows] == Stage.THREADING
    return sources


def screen(demos: Demonstrations, predictions: Predictions, executed_steps: int) -> dict[str, Any]:
    """Per-episode and aggregated switch timing and response (module docstring)."""
    if len(predictions.chunks) != len(demos.targets["frame"]):
        raise ValueError(
            f"predictions: expected {len(demos.targets['frame'])} rows (one per frame), "
            f"got {len(predictions.chunks)}"
        )
    if not 1 <= executed_steps <= predictions.chunks.shape[1]:
        raise ValueError(
            f"executed_steps: expected 1 to the chunk ({predictions.chunks.shape[1]}), "
            f"got {executed_steps}"
        )
    step = demonstrated_thread_step(demos)
    episodes = []
    for e, (name, R_CR) in enumerate(zip(demos.names, demos.R_CR, strict=True)):
        rows = demos.rows(e)
        demonstrated = _first(demos.targets["threading"][rows] == 1)
        assert demonstrated is not None  # the dataset refuses episodes that never thread
        sources = _switch_sources(predictions, R_CR, rows, step)
        threads = sources["action"]
        # The demonstration's last frame has no next move to compare with.
        moving = demos.targets["action_mask"][rows, 0]
        after = threads[demonstrated:][moving[demonstrated:]]
        episodes.append(
            {
                "episode": name,
                "frames": len(rows),
                "demonstration_switch": demonstrated,
                "switch": {
                    source: switch_record(_first(flags), demonstrated)
                    for source, flags in sources.items()
                },
                "thread_steps_before_switch": int(threads[:demonstrated].sum()),
                "thread_step_fraction_after_switch": float(after.mean()) if after.size else None,
                "response": _stage_response(demos, predictions, rows, executed_steps),
                "correction": _correction(demos, predictions, rows, executed_steps),
            }
        )
    every_row = np.arange(len(predictions.chunks))
    return {
        "thread_step_um": step,
        "executed_steps": executed_steps,
        "late_cycles": LATE_CYCLES,
        "episodes": episodes,
        "summary": {
            "switch": _switch_summary(episodes),
            "response": _response_summary(
                _stage_response(demos, predictions, every_row, executed_steps), episodes
            ),
            "correction": _correction(demos, predictions, every_row, executed_steps),
        },
    }


def _median(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None


def _switch_summary(episodes: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    summary = {}
    for source in episodes[0]["switch"]:
        records = [episode["switch"][source] for episode in episodes]
        verdicts = [r["verdict"] for r in records]
        summary[source] = {
            "episodes": len(records),
            "median_lag": _median([r["lag"] for r in records]),
            **{v: verdicts.count(v) for v in ("early", "on_time", "late", "never")},
        }
    return summary


def _response_summary(
    pooled: dict[str, dict[str, dict[str, Any]]], episodes: list[dict[str, Any]]
) -> dict[str, dict[str, dict[str, Any]]]:
    """All frames pooled, and the median of the episodes' own values."""
    for stage, axes in pooled.items():
        for axis, values in axes.items():
            values["episode_median"] = {
                key: _median([e["response"][stage][axis][key] for e in episodes])
                for key in ("gain", "correlation", "rms_um", "mean_ratio")
            }
    return pooled


def data_directory(run: Path, data: Path | None) -> Path:
    """``data``, or for a run of ``microhook reproduce`` (``OUT/runs/NAME``) the episodes
    it trained on (``OUT/data/NAME`` for a round of corrections, else ``OUT/demos``)."""
    if data is not None:
        if not Path(data).is_dir():
            raise FileNotFoundError(f"{data}: no such directory of episodes (--data)")
        return Path(data)
    if run.resolve().parent.name == "runs":
        out = run.resolve().parent.parent
        for candidate in (out / "data" / run.name, out / "demos"):
            if candidate.is_dir():
                return candidate
    raise ValueError(
        f"{run}: a training run does not record its data directory, and this one is not "
        "in the layout of `microhook reproduce` (OUT/runs/NAME beside OUT/demos); pass "
        "--data DEMOS_DIR"
    )


def validation_split(
    run: Path, config: PolicyConfig, stats: NormStats, data: Path, val_episodes: int | None
) -> tuple[EpisodeDataset, int]:
    """The run's validation split of ``data`` (the trainer's ``training_splits``) and its
    size. Without ``val_episodes`` the size is what the run's ``norm_stats.json`` leaves:
    the usable episodes beyond the training episodes it lists. Either way the training
    split must be the episodes it lists, or ``data`` is not what the run trained on."""
    stats_path = run / "norm_stats.json"
    fine_tuned = (run / "init_from.json").is_file()
    if val_episodes is None:
        if fine_tuned:
            raise ValueError(
                f"{stats_path}: field 'episodes' lists the training episodes of the run this "
                f"one fine-tunes ({run / 'init_from.json'}), so it does not say which are "
                "this run's validation episodes; pass --val-episodes N (as given to train)"
            )
        usable, _ = split_episodes(data, DatasetConfig(val_episodes=0))
        val_episodes = len(usable) - len(stats.episodes)
        if val_episodes < 1:
            raise ValueError(
                f"{stats_path}: field 'episodes': the run trained on {len(stats.episodes)} "
                f"episodes and {data} has {len(usable)} usable ones, so no validation "
                "episode is left to screen on; expected the directory the run trained on "
                "(--data)"
            )
    elif val_episodes < 1:
        raise ValueError(f"--val-episodes: expected at least 1, got {val_episodes}")
    train_set, val_set = training_splits(config, data, val_episodes)
    trained = [path.name for path in train_set.episodes]
    train_set.close()
    if not fine_tuned and trained != list(stats.episodes):
        first = next(
            (i for i, (a, b) in enumerate(zip(trained, stats.episodes, strict=False)) if a != b),
            min(len(trained), len(stats.episodes)),
        )
        here = trained[first] if first < len(trained) else "nothing"
        there = stats.episodes[first] if first < len(stats.episodes) else "nothing"
        raise ValueError(
            f"{stats_path}: field 'episodes': expected the training split of {data} with "
            f"{val_episodes} validation episodes ({len(trained)} episodes), got "
            f"{len(stats.episodes)}; training episode {first + 1} is {there!r} there and "
            f"{here!r} here: the run was trained on other episodes or another --val-episodes"
        )
    return val_set, val_episodes


def teacher_forced(
    run: Path,
    data: Path | None = None,
    *,
    checkpoint: str = "best",
    val_episodes: int | None = None,
    held_out: Path | None = None,
    device: str = "auto",
    precision: str = "auto",
    cache: FeatureCache | None = None,
    progress: bool = False,
) -> tuple[Demonstrations, Predictions, dict[str, Any]]:
    """``run``'s ``checkpoint`` on every frame of its validation episodes of ``data`` (see
    :func:`data_directory`, :func:`validation_split`), or of every usable episode in
    ``held_out`` (episodes the run never saw, such as the scripted expert's takes on
    another setup): the episodes, the predictions and a record of what was run."""
    run = Path(run)
    if not (run / "config.json").is_file():
        raise FileNotFoundError(f"{run}: not a training run (no {run / 'config.json'})")
    policy = Policy.load(run, checkpoint, device=device, precision=precision)
    config = policy.config
    if held_out is not None:
        if data is not None or val_episodes is not None:
            raise ValueError(
                "--held-out screens every episode of its directory: give it without --data "
                "and --val-episodes"
            )
        if not Path(held_out).is_dir():
            raise FileNotFoundError(f"{held_out}: no such directory of episodes (--held-out)")
        data = Path(held_out)
        val_set = EpisodeDataset(data, "all", DatasetConfig(chunk=config.chunk, rho=config.rho_um))
        val_count = len(val_set.episodes)
    else:
        data = data_directory(run, data)
        val_set, val_count = validation_split(run, config, policy.stats, data, val_episodes)
    demos = Demonstrations.from_split(val_set)
    sources = feature_sources(val_set, val_set, 0, config.seed)[-1]
    features: Features
    local: Features | None = None
    if config.learnable_backbone:
        features = BackboneFeatures(SplitFrames([f for f, _ in sources]), policy)
        origin: dict[str, Any] = {"from": "trained backbone", "episodes_cached": 0}
    else:
        cache = cache or FeatureCache()
        hits = sum(cache.open(cache.key(policy.backbone, *job)) is not None for job in sources)
        cached = cached_features(config, policy.backbone, [sources], cache, progress)
        features = cached[0]
        origin = {"from": "feature cache", "episodes_cached": hits}
        if policy.roi is not None:
            # A frozen backbone only (check_roi_config): the crops are cached like training's.
            local = roi_cached_features(config, policy.roi, [sources], cached, cache, progress)[0]
            origin["local_features"] = "ROI crops, feature cache"
    gap = config.previous_frame_gap
    earlier = None
    if gap:
        # Training's pairing on clean frames: frame t - gap of the episode, clamped to 0.
        earlier = previous_rows(demos.targets, gap)
        origin["previous_frame"] = f"frame t - {gap} of the episode (its first frame at most)"
    predictions = predict(
        policy.model,
        policy.stats,
        features,
        demos.targets["episode"],
        policy.device,
        policy.precision,
        local_features=local,
        previous=earlier,
    )
    if isinstance(features, BackboneFeatures):
        features.frames.close()
    val_set.close()
    record = {
        "run": str(run),
        "checkpoint": checkpoint,
        "method": config.method,
        "data": str(data),
        "held_out": held_out is not None,
        "val_episodes": val_count,
        "executed_steps": config.executed_steps,
        "features": origin,
    }
    return demos, predictions, record


def open_loop(run: Path, data: Path | None = None, **options: Any) -> dict[str, Any]:
    """The open-loop screen of a run (the options of :func:`teacher_forced`)."""
    demos, predictions, record = teacher_forced(run, data, **options)
    return {**record, **screen(demos, predictions, record["executed_steps"])}


def _number(value: float | None, digits: int = 2, sign: bool = False) -> str:
    if value is None:
        return "-"
    return f"{value:+.{digits}f}" if sign else f"{value:.{digits}f}"


def format_table(report: dict[str, Any]) -> str:
    """The summary as a short plain-text table."""
    count = report["val_episodes"]
    lines = [
        f"open-loop screen of {report['run']} ({report['method']}, {report['checkpoint']}) "
        f"on {count} {'held-out' if report.get('held_out') else 'validation'} "
        f"episode{'s' if count > 1 else ''} of {report['data']}",
        f"switch to threading: lag = policy - demonstration (cycles; late: > "
        f"{report['late_cycles']}); thread step {report['thread_step_um']:.1f} um",
        f"  {'from':<10}{'median lag':>11}{'early':>7}{'on time':>9}{'late':>6}{'never':>7}",
    ]
    for source, s in report["summary"]["switch"].items():
        lines.append(
            f"  {source:<10}{_number(s['median_lag'], 1, sign=True):>11}{s['early']:>7}"
            f"{s['on_time']:>9}{s['late']:>6}{s['never']:>7}"
        )
    for episode in report["episodes"]:
        lags = "  ".join(
            f"{source} {_number(r['lag'], 0, sign=True) if r['lag'] is not None else 'never'}"
            for source, r in episode["switch"].items()
        )
        lines.append(f"    {episode['episode']}: t_thr {episode['demonstration_switch']}, {lags}")
    lines += [
        f"response: the executed move ({report['executed_steps']} steps) against the "
        "demonstration's, all frames of the stage",
        f"  {'stage':<11}{'axes':<6}{'gain':>7}{'corr':>7}{'rms um':>8}{'mean':>7}{'frames':>8}",
    ]
    for stage, axes in report["summary"]["response"].items():
        for axis in ("xy", "z"):
            r = axes[axis]
            lines.append(
                f"  {stage:<11}{axis:<6}{_number(r['gain']):>7}{_number(r['correlation']):>7}"
                f"{_number(r['rms_um']):>8}{_number(r['mean_ratio']):>7}{r['frames']:>8}"
            )
    correction = report["summary"]["correction"]
    lines += [
        "correction: slope of fine alignment's in-plane move on the offset to the loop "
        f"(1: closes it), {correction['frames']} frames",
        f"  {'move':<10}{'policy':>8}{'demonstration':>15}",
    ]
    for move in ("executed", "chunk"):
        c = correction[move]
        lines.append(f"  {move:<10}{_number(c['policy']):>8}{_number(c['demonstration']):>15}")
    return "\n".join(lines)
