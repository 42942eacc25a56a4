"""``microhook bench train`` and ``microhook bench policy``: the policy budgets, measured.

``train`` times the steady-state training step (samples/s) against the step it
replaced, or (``--option mode=full``) runs the real training of a preset on a directory
of episodes with a fresh (empty) feature cache, feature extraction included.
``policy`` times one closed-loop policy call (backbone + head on one 384x384 frame).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.lib.format import open_memmap
from torch.optim.swa_utils import AveragedModel

from microhook.data.dataset import NormStats
from microhook.data.feature_cache import ConcatenatedFeatures
from microhook.devices import describe, resolve_device, resolve_precision, synchronize
from microhook.policy.methods import registered


def bench_train(
    repeats: int = 20,
    mode: str = "step",
    data: str = "out/demos",
    preset_name: str = "cpu",
    method: str = "microhookact",
    epochs: str | None = None,
    samples: str = "1024",
    device: str = "auto",
    precision: str = "auto",
) -> dict[str, Any]:
    """``mode=step`` (default): samples/s of the steady-state training step at the
    preset's shapes, the trainer's step against the step it replaced (measured in the
    same run, interleaved; CPU only). ``mode=full``: the wall time of a whole
    ``microhook train`` on ``data`` from an empty feature cache."""
    if mode == "step":
        return bench_train_step(int(repeats), preset_name, method, int(samples), device, precision)
    if mode != "full":
        raise ValueError(f"mode: expected 'step' or 'full', got {mode!r}")
    from microhook.data.feature_cache import FeatureCache
    from microhook.train.trainer import train

    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    config = registered(method).config(preset_name)
    if epochs is not None:
        config = config.replace(epochs=int(epochs))
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        result = train(
            config,
            Path(data),
            Path(tmp) / "run",
            cache=FeatureCache(Path(tmp) / "cache"),
            progress=False,
            device=device,
            precision=precision,
        )
        total = time.perf_counter() - start
    final = result.final
    return {
        "benchmark": "train",
        "mode": "full",
        "preset": preset_name,
        "method": method,
        "data": data,
        "threads": threads,
        "epochs": config.epochs,
        "feature_seconds": result.feature_seconds,
        "train_seconds": result.train_seconds,
        "total_seconds": total,
        "samples_per_s_median": statistics.median(h["samples_per_s"] for h in result.history),
        "step_samples_per_s_median": statistics.median(
            h["step_samples_per_s"] for h in result.history
        ),
        "final_train_loss": final.get("train_loss"),
        "final_val_loss": final.get("val_loss"),
    }


def _previous_step(
    model: torch.nn.Module,
    average: AveragedModel,
    optimizer: torch.optim.Optimizer,
    features: list[ConcatenatedFeatures],
    targets: dict[str, np.ndarray],
    stats: NormStats,
    rows: np.ndarray,
    copies: np.ndarray,
    grad_clip: float,
) -> None:
    """The training step as the trainer ran it before (kept here only to measure the
    speed-up against): a gather per episode file from the memory maps, float16 to
    float32 in NumPy, the actions normalised per batch, AdamW and the weight average one
    tensor at a time."""
    order = np.argsort(rows)
    rows, copies = rows[order], copies[order]
    feats = np.empty((len(rows), *features[0].shape[1:]), dtype=np.float32)
    for c in np.unique(copies):
        pick = copies == c
        feats[pick] = features[c][rows[pick]]
    loss, _ = model(
        {
            "features": torch.from_numpy(feats),
            "actions": torch.from_numpy(stats.normalize_actions(targets["actions"][rows])),
            "mask": torch.from_numpy(targets["action_mask"][rows]),
            "progress": torch.from_numpy(targets["progress"][rows]),
            "stage": torch.from_numpy(targets["stage"][rows]),
        }
    )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    average.update_parameters(model)


def bench_train_step(
    repeats: int = 20,
    preset_name: str = "cpu",
    method: str = "microhookact",
    samples: int = 1024,
    device: str = "auto",
    precision: str = "auto",
) -> dict[str, Any]:
    """Median seconds of one training step (batch assembly, forward, backward, clip,
    AdamW, weight average) on ``samples`` synthetic rows of features of the preset's
    shape, one clean and ``augment_copies`` copies, stored like the feature cache (one
    float16 file per 100-row "episode", memory-mapped). The previous step runs on the
    same rows, interleaved with the trainer's, on the CPU; on another device only the
    trainer's step is timed."""
    from microhook.policy.backbones import USER_WEIGHTS, backbone_for
    from microhook.policy.modeling_microhook import build_model
    from microhook.train import trainer

    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    target = resolve_device(device)
    numerics = resolve_precision(precision, target)
    config = registered(method).config(preset_name)
    if config.previous_frame_gap:
        # Its rows pair with frames of the same episode, which the synthetic rows lack.
        raise ValueError(
            f"bench train: method {method!r} reads a previous frame (config field "
            f"'previous_frame_gap' = {config.previous_frame_gap}), which the synthetic step "
            "does not build; expected a single-frame method, or --option mode=full"
        )
    if config.backbone in USER_WEIGHTS and config.backbone_weights is None:
        config = config.replace(random_backbone=True)
    backbone = backbone_for(config)
    channels, grid = backbone.out_channels, backbone.grid_size()
    copies_n = 1 + config.augment_copies
    rng = np.random.default_rng(0)
    targets = {
        "actions": rng.normal(0, 50, (samples, config.chunk, 3)).astype(np.float32),
        "action_mask": np.ones((samples, config.chunk), dtype=bool),
        "progress": rng.normal(0, 1, samples).astype(np.float32),
        "stage": rng.integers(0, 3, samples),
    }
    stats = NormStats((0.0,) * 3, (50.0,) * 3, 0.0, 1.0, config.chunk, config.rho_um, ())
    compare = target.type == "cpu"
    with tempfile.TemporaryDirectory() as tmp:
        arrays = []
        for c in range(copies_n):
            parts = []
            for e, start in enumerate(range(0, samples, 100)):
                count = min(100, samples - start)
                path = Path(tmp) / f"copy{c}_episode{e}.npy"
                part = open_memmap(path, "w+", np.float16, (count, channels, *grid))
                part[:] = rng.normal(0, 1, part.shape).astype(np.float16)
                part.flush()
                parts.append(np.load(path, mmap_mode="r"))
            arrays.append(ConcatenatedFeatures(parts))
        data = trainer.SplitData(targets, stats, features=arrays)

        torch.manual_seed(config.seed)
        model = build_model(config, channels, grid).to(target).train()
        average = trainer.weight_average(model, config.ema_decay)
        fused = {"fused": True} if target.type in ("cpu", "cuda") else {"foreach": True}
        optimizer = torch.optim.AdamW(
            model.parameters(), lr=config.lr, weight_decay=config.weight_decay, **fused
        )
        net = trainer.LossModule(model)
        streams = {0: trainer._rng_state(target)}
        if compare:
            torch.manual_seed(config.seed)
            old_model = build_model(config, channels, grid).train()
            old_average = AveragedModel(old_model, avg_fn=_lerp_average(config.ema_decay))
            old_optimizer = torch.optim.AdamW(
                old_model.parameters(), lr=config.lr, weight_decay=config.weight_decay
            )
        step_rng = np.random.default_rng(1)
        new_times: list[float] = []
        old_times: list[float] = []
        for i in range(repeats + 2):  # two warm-up steps of each
            rows = step_rng.choice(samples, config.batch_size, replace=False)
            copies = step_rng.integers(0, copies_n, samples)
            t0 = time.perf_counter()
            trainer._train_step(net, data, [rows], copies, range(1), streams, target, numerics)
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            average.update_parameters(model)
            synchronize(target)
            t1 = time.perf_counter()
            if compare:
                _previous_step(
                    old_model,
                    old_average,
                    old_optimizer,
                    arrays,
                    targets,
                    stats,
                    rows,
                    copies,
                    config.grad_clip,
                )
            t2 = time.perf_counter()
            if i >= 2:
                new_times.append(t1 - t0)
                old_times.append(t2 - t1)
        data.close()
    new = statistics.median(new_times)
    result: dict[str, Any] = {
        "benchmark": "train",
        "mode": "step",
        "preset": preset_name,
        "method": method,
        "batch_size": config.batch_size,
        "feature_shape": [channels, *grid],
        "threads": threads,
        **describe(target, numerics),
        "repeats": repeats,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "step_seconds_median": new,
        "samples_per_s": config.batch_size / new,
    }
    if compare:
        old = statistics.median(old_times)
        ratios = [o / n for o, n in zip(old_times, new_times, strict=True)]
        result.update(
            previous_step_seconds_median=old,
            previous_samples_per_s=config.batch_size / old,
            speedup_of_medians=old / new,
            speedup_median_of_pairs=statistics.median(ratios),
        )
    return result


def _lerp_average(decay: float) -> Any:
    """The weight average's previous form: one lerp and copy per parameter."""

    def blend(average: torch.Tensor, current: torch.Tensor, updates: torch.Tensor) -> torch.Tensor:
        n = float(updates)
        return torch.lerp(average, current, 1.0 - min(decay, (1.0 + n) / (10.0 + n)))

    return blend


def bench_policy(
    repeats: int = 50,
    preset_name: str = "cpu",
    method: str = "microhookact",
    device: str = "auto",
    precision: str = "auto",
) -> dict[str, Any]:
    """Median latency of one policy call (backbone + head, batch 1) on this machine.

    Weights do not change the speed: the head is freshly initialised and backbones whose
    weights only the user has run with seeded random weights (recorded below).
    """
    from microhook.data.dataset import NormStats
    from microhook.policy.backbones import USER_WEIGHTS, backbone_for
    from microhook.policy.inference import Policy
    from microhook.policy.modeling_microhook import build_model

    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    config = registered(method).config(preset_name)
    if config.backbone in USER_WEIGHTS and config.backbone_weights is None:
        config = config.replace(random_backbone=True)
    backbone = backbone_for(config)
    model = build_model(config, backbone.out_channels, backbone.grid_size())
    stats = NormStats((0.0,) * 3, (1.0,) * 3, 0.0, 1.0, config.chunk, config.rho_um, ())
    policy = Policy(config, backbone, model, stats, device=device, precision=precision)
    image = np.random.default_rng(0).integers(0, 256, (384, 384, 3), dtype=np.uint8)
    for _ in range(3):
        policy.predict_action_chunk({"image": image})  # host arrays: each call is synchronised
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.predict_action_chunk({"image": image})
        times.append(time.perf_counter() - t0)
    return {
        "benchmark": "policy_call",
        "preset": preset_name,
        "method": method,
        "backbone": backbone.describe()["name"],
        "weights_id": backbone.weights_id,
        "grid": list(backbone.grid_size()),
        "threads": threads,
        **describe(policy.device, policy.precision),
        "repeats": repeats,
        "median_ms": 1000.0 * statistics.median(times),
        "p90_ms": 1000.0 * float(np.percentile(times, 90)),
    }
