"""Time our ACT (MicroACT-3D) against LeRobot's ACT at equal shapes, in one process.

Run with the Python of a virtual environment that has LeRobot (0.4.4, torch 2.10) and
microhook installed (``pip install -e . --no-deps`` plus timm and h5py)::

    /tmp/lerobot-venv/bin/python tools/bench_act_vs_lerobot.py

Both policies: chunk 10, width 256, 8 heads, 3 encoder / 2 decoder layers, feed-forward
1024, dropout 0.1, the CVAE on (2 layers, latent 32), 2 steps executed per inference, one
camera at 384 px through a learnable torchvision ResNet-18 (layer4, 12x12 = 144 visual
tokens, BatchNorm statistics frozen) with random weights (timing only; no download).
Neither gets a robot-state token (ours has no state input; LeRobot's ``observation.state``
is not declared as a feature, so it adds no token).

Measured, alternating ours and theirs in every repeat (the order flips each repeat), the
policy calls first (both in eval mode, before any training step), then the training steps:

* training step, batch 32: from a batch as each library's training loop holds it (ours:
  uint8 frames, normalised in the backbone; LeRobot: float frames in [0, 1] through its
  preprocessor's mean/std normaliser) through forward, loss, backward, gradient clipping
  at 10 and an AdamW step over backbone and head;
* policy call: one uint8 384x384x3 frame to the denormalised action chunk (ours:
  ``Policy.act``; LeRobot: ``preprocess_observation``, the preprocessor, ``select_action``
  with an empty action queue, i.e. the call that runs the model, and the postprocessor).

Prints one JSON object: settings, medians (ms), the ratios ours/theirs, versions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from datetime import UTC, datetime
from typing import Any

import numpy as np
import torch

CHUNK = 10
DIM = 256
HEADS = 8
ENCODER_LAYERS = 3
DECODER_LAYERS = 2
FEEDFORWARD = 1024
CVAE_LAYERS = 2
LATENT = 32
EXECUTED = 2
DROPOUT = 0.1
FRAME = 384
ACTION_DIM = 3
LR = 1e-5
WEIGHT_DECAY = 1e-4
GRAD_CLIP = 10.0
CAMERA = "observation.images.cam"


def other_processes() -> list[str]:
    """The other processes with the most CPU time (``ps`` %CPU: the average over each
    process's lifetime, not the current load), as a record of contention."""
    try:
        out = subprocess.run(
            ["ps", "-eo", "pid,pcpu,args", "--sort=-pcpu", "--no-headers"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return []
    rows = []
    for line in out.splitlines():
        pid, cpu, args = line.split(None, 2)
        if float(cpu) >= 5.0 and int(pid) != os.getpid() and not args.startswith("ps "):
            rows.append(f"{cpu}% {args[:120]}")
    return rows[:8]


def wait_for_pytest(deadline_utc: str, poll_s: float) -> dict[str, Any]:
    """Wait while any pytest process runs, until ``deadline_utc`` (HH:MM, today)."""
    now = datetime.now(UTC)
    hour, minute = (int(x) for x in deadline_utc.split(":"))
    deadline = now.replace(hour=hour, minute=minute, second=0, microsecond=0)
    waited_s = 0.0
    while True:
        found = subprocess.run(["pgrep", "-f", "pytest"], capture_output=True, text=True)
        running = [p for p in found.stdout.split() if p and int(p) != os.getpid()]
        if not running or datetime.now(UTC) >= deadline:
            return {
                "waited_s": round(waited_s),
                "pytest_running_at_start": bool(running),
                "deadline_utc": deadline_utc,
            }
        time.sleep(poll_s)
        waited_s += poll_s


# --- ours ---------------------------------------------------------------------------


def build_ours() -> tuple[Any, Any, Any, Any]:
    from microhook.data.dataset import NormStats
    from microhook.policy.inference import Policy
    from microhook.policy.methods import registered
    from microhook.policy.modeling_microhook import build_model
    from microhook.train.trainer import backbone_for

    config = registered("microact3d").config("paper").replace(random_backbone=True)
    assert (config.chunk, config.dim, config.heads, config.feedforward) == (
        CHUNK,
        DIM,
        HEADS,
        FEEDFORWARD,
    )
    assert (config.encoder_layers, config.decoder_layers, config.cvae_layers) == (
        ENCODER_LAYERS,
        DECODER_LAYERS,
        CVAE_LAYERS,
    )
    assert (config.latent_dim, config.executed_steps, config.dropout) == (
        LATENT,
        EXECUTED,
        DROPOUT,
    )
    backbone = backbone_for(config)
    model = build_model(config, backbone.out_channels, backbone.grid_size())
    params = [*backbone.parameters(), *model.parameters()]
    optimizer = torch.optim.AdamW(params, lr=LR, weight_decay=WEIGHT_DECAY)
    stats = NormStats((0.0,) * 3, (1.0,) * 3, 0.0, 1.0, config.chunk, config.rho_um, ())
    return config, backbone, model, (optimizer, params, Policy, stats)


def ours_train_step(backbone: Any, model: Any, extra: Any, batch: dict[str, Any]) -> None:
    optimizer, params, _, _ = extra
    backbone.train()
    model.train()
    features = backbone(batch["frames_uint8"])
    loss, _ = model(
        {
            "features": features,
            "actions": batch["actions"],
            "mask": batch["mask"],
            "progress": batch["progress"],
        }
    )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
    optimizer.step()


# --- LeRobot ------------------------------------------------------------------------


def build_theirs() -> tuple[Any, Any, Any, Any]:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.act.processor_act import make_act_pre_post_processors

    config = ACTConfig(
        device="cpu",
        chunk_size=CHUNK,
        n_action_steps=EXECUTED,
        dim_model=DIM,
        n_heads=HEADS,
        dim_feedforward=FEEDFORWARD,
        n_encoder_layers=ENCODER_LAYERS,
        n_decoder_layers=DECODER_LAYERS,
        use_vae=True,
        latent_dim=LATENT,
        n_vae_encoder_layers=CVAE_LAYERS,
        dropout=DROPOUT,
        vision_backbone="resnet18",
        pretrained_backbone_weights=None,
        input_features={CAMERA: PolicyFeature(type=FeatureType.VISUAL, shape=(3, FRAME, FRAME))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        optimizer_lr=LR,
        optimizer_lr_backbone=LR,
        optimizer_weight_decay=WEIGHT_DECAY,
    )
    policy = ACTPolicy(config)
    stats = {
        CAMERA: {
            "mean": torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1),
            "std": torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1),
        },
        "action": {"mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM)},
    }
    pre, post = make_act_pre_post_processors(config, dataset_stats=stats)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=LR, weight_decay=WEIGHT_DECAY)
    return config, policy, (pre, post), optimizer


def theirs_train_step(policy: Any, processors: Any, optimizer: Any, batch: Any) -> None:
    pre, _ = processors
    policy.train()
    processed = pre(
        {
            CAMERA: batch["frames_float"],
            # read by ACT only for its device; not a feature, so no state token
            "observation.state": batch["state"],
            "action": batch["actions"],
            "action_is_pad": ~batch["mask"],
        }
    )
    loss, _ = policy.forward(processed)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), GRAD_CLIP)
    optimizer.step()


def theirs_policy_call(policy: Any, processors: Any, frame: np.ndarray) -> np.ndarray:
    from lerobot.envs.utils import preprocess_observation

    pre, post = processors
    observation = preprocess_observation({"pixels": {"cam": frame}})
    observation["observation.state"] = torch.zeros(1, ACTION_DIM)
    action = policy.select_action(pre(observation))
    return post(action).numpy()


# --- the run ------------------------------------------------------------------------


def count(module: Any) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--train-repeats", type=int, default=7)
    parser.add_argument("--call-repeats", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument(
        "--max-train-seconds",
        type=float,
        default=480.0,
        help="stop the training-step repeats after this long (at least 3 pairs)",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--wait-pytest-until", default=None, help="HH:MM UTC; no wait if unset")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    waited = (
        wait_for_pytest(args.wait_pytest_until, 30.0)
        if args.wait_pytest_until
        else {"waited_s": 0, "pytest_running_at_start": None}
    )

    torch.manual_seed(0)
    our_config, backbone, model, our_extra = build_ours()
    torch.manual_seed(0)
    _, policy, processors, their_optimizer = build_theirs()
    _, _, policy_cls, norm_stats = our_extra
    our_policy = policy_cls(our_config, backbone, model, norm_stats)

    g = torch.Generator().manual_seed(0)
    b = args.batch
    frames = torch.randint(0, 256, (b, 3, FRAME, FRAME), dtype=torch.uint8, generator=g)
    batch = {
        "frames_uint8": frames,
        "frames_float": frames.float() / 255.0,
        "state": torch.zeros(b, ACTION_DIM),
        "actions": torch.randn(b, CHUNK, ACTION_DIM, generator=g),
        "mask": torch.ones(b, CHUNK, dtype=torch.bool),
        "progress": torch.zeros(b),
    }
    batch["mask"][: b // 4, CHUNK // 2 :] = False  # some padded chunk ends
    frame = frames[0].permute(1, 2, 0).contiguous().numpy()

    def ours_train() -> None:
        ours_train_step(backbone, model, our_extra, batch)

    def theirs_train() -> None:
        theirs_train_step(policy, processors, their_optimizer, batch)

    def ours_call() -> None:
        our_policy.predict_action_chunk({"image": frame})

    def theirs_call() -> None:
        theirs_policy_call(policy, processors, frame)

    def timed(fn: Any, reset: Any = None) -> float:
        if reset is not None:
            reset()
        start = time.perf_counter()
        fn()
        return time.perf_counter() - start

    # shapes agree: one chunk (k, 3) per call from both
    assert our_policy.predict_action_chunk({"image": frame}).chunk.shape == (CHUNK, ACTION_DIM)
    policy.reset()
    assert theirs_policy_call(policy, processors, frame).shape == (1, ACTION_DIM)
    assert len(policy._action_queue) == EXECUTED - 1

    load_before = os.getloadavg()
    busy_before = other_processes()
    times: dict[str, list[float]] = {k: [] for k in ("ours_train", "theirs_train")}
    times |= {k: [] for k in ("ours_call", "theirs_call")}

    def to_inference() -> None:
        # what Policy.load gives and LeRobot's select_action does itself: eval mode
        backbone.eval()
        model.eval()
        policy.reset()

    # policy calls first, on models no training step has touched (as at deployment)
    pairs = [
        ("call", ours_call, theirs_call, to_inference, args.call_repeats, float("inf")),
        ("train", ours_train, theirs_train, None, args.train_repeats, args.max_train_seconds),
    ]
    start = time.perf_counter()
    for name, ours, theirs, reset, repeats, budget in pairs:
        section_start = time.perf_counter()
        for _ in range(args.warmup):
            for fn in (ours, theirs):
                if reset is not None:
                    reset()
                fn()
        for i in range(repeats):
            order = [("ours", ours, reset), ("theirs", theirs, reset)]
            if i % 2:
                order.reverse()
            for who, fn, rst in order:
                times[f"{who}_{name}"].append(timed(fn, rst))
            if i >= 2 and time.perf_counter() - section_start > budget:
                break
    elapsed = time.perf_counter() - start

    medians = {k: round(1000.0 * statistics.median(v), 2) for k, v in times.items()}
    best = {k: round(1000.0 * min(v), 2) for k, v in times.items()}
    import lerobot
    import torchvision

    result = {
        "benchmark": "act_vs_lerobot_act",
        "settings": {
            "chunk": CHUNK,
            "dim_model": DIM,
            "heads": HEADS,
            "encoder_layers": ENCODER_LAYERS,
            "decoder_layers": DECODER_LAYERS,
            "feedforward": FEEDFORWARD,
            "cvae": True,
            "cvae_layers": CVAE_LAYERS,
            "latent_dim": LATENT,
            "dropout": DROPOUT,
            "executed_steps_per_inference": EXECUTED,
            "camera": f"1 x {FRAME}x{FRAME} RGB",
            "backbone": "torchvision resnet18 layer4 (12x12 map), learnable, BN frozen",
            "backbone_weights": "random init (timing only, no pretrained weights)",
            "visual_tokens": backbone.grid_size()[0] * backbone.grid_size()[1],
            "state_token": False,
            "train_batch": b,
            "optimizer": f"AdamW lr {LR} wd {WEIGHT_DECAY}, grad clip {GRAD_CLIP}",
            "device": "cpu",
            "warmup": args.warmup,
            "train_repeats": len(times["ours_train"]),
            "call_repeats": len(times["ours_call"]),
            "interleaved": "ours/theirs alternate in every repeat, order flipped each repeat",
        },
        "trainable_parameters": {
            "ours": count(backbone) + count(model),
            "theirs": count(policy),
        },
        "median_ms": {
            "ours_train_step": medians["ours_train"],
            "theirs_train_step": medians["theirs_train"],
            "ours_policy_call": medians["ours_call"],
            "theirs_policy_call": medians["theirs_call"],
        },
        "best_ms": {
            "ours_train_step": best["ours_train"],
            "theirs_train_step": best["theirs_train"],
            "ours_policy_call": best["ours_call"],
            "theirs_policy_call": best["theirs_call"],
        },
        "ratio_ours_over_theirs": {
            "train_step": round(medians["ours_train"] / medians["theirs_train"], 3),
            "policy_call": round(medians["ours_call"] / medians["theirs_call"], 3),
        },
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "lerobot": getattr(lerobot, "__version__", "unknown"),
        },
        "threads": torch.get_num_threads(),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores_available": len(os.sched_getaffinity(0)),
        },
        "contention": {
            **waited,
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
            "busy_processes_before": busy_before,
            "busy_processes_after": other_processes(),
        },
        "timed_seconds": round(elapsed, 1),
        "finished_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
