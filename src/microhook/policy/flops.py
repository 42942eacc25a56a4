"""``microhook bench flops``: the floating-point operations of a preset's backbone and head
per camera frame, per training sample and per policy call, counted (not timed), with the
token counts they grow with; the counts behind docs/performance.md's cost model.

Counted with ``torch.utils.flop_counter.FlopCounterMode`` on random weights (the count
does not depend on the values): matrix products, convolutions and attention, one
multiply-add = 2 FLOPs. Element-wise work (normalisation, activations, softmax, the
input resize) is not counted. The counter cannot see two fused torch paths, so they are
switched off while counting; both do the same arithmetic as the paths counted instead:
the CPU's fused scaled-dot-product attention (counted through the math backend) and
``nn.TransformerEncoderLayer``'s fused inference path.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from microhook.policy.backbones import build_backbone
from microhook.policy.backbones.base import Backbone, seeded_init
from microhook.policy.backbones.vit import ViTBackbone
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.methods import BY_NAME, registered
from microhook.policy.modeling_microhook import build_model

COUNTER_NOTE = (
    "torch.utils.flop_counter.FlopCounterMode: matmul, convolution and attention FLOPs "
    "(1 multiply-add = 2 FLOPs); element-wise work not counted"
)


@contextmanager
def _countable_paths() -> Iterator[None]:
    """Route attention and encoder layers through kernels the counter sees."""
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with sdpa_kernel(SDPBackend.MATH):
            yield
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)


def count_flops(run: Callable[[], Any]) -> tuple[int, dict[str, int]]:
    """FLOPs of ``run()`` in total and per module (FlopCounterMode's module names)."""
    with _countable_paths(), FlopCounterMode(display=False) as counter:
        run()
    by_module = {name: sum(ops.values()) for name, ops in counter.get_flop_counts().items()}
    return counter.get_total_flops(), by_module


def vit_block_flops(tokens: int, width: int, mlp_hidden: int) -> int:
    """One pre-norm ViT block's matrix-product FLOPs on ``tokens`` tokens: the QKV and
    output projections (4 N d^2 multiply-adds), the MLP (2 N d h) and attention's two
    products (2 N^2 d), so its cost grows as N d (d + h) plus N^2 d."""
    n, d, h = tokens, width, mlp_hidden
    return 2 * (4 * n * d * d + 2 * n * d * h + 2 * n * n * d)


def _backbone(config: PolicyConfig) -> Backbone:
    return build_backbone(
        config.backbone,
        random_weights=True,
        block=config.backbone_block,
        stride=config.backbone_stride,
        input_size=config.input_size,
        learnable=config.learnable_backbone,
        seed=config.seed,
    )


def _tokens(backbone: Backbone) -> dict[str, Any]:
    h, w = backbone.grid_size()
    out: dict[str, Any] = {"grid": [h, w], "grid_tokens": h * w, "width": backbone.out_channels}
    if isinstance(backbone, ViTBackbone):
        out["prefix_tokens"] = backbone.prefix.shape[1]
        out["blocks_run"] = len(backbone.blocks)
        out["mlp_hidden"] = backbone.blocks[0].mlp.fc1.out_features
    return out


def _head_tokens(config: PolicyConfig, visual: int) -> dict[str, int]:
    return {
        "visual": visual,
        "encoder": 1 + visual,  # the latent token first
        "decoder_queries": config.chunk,
        "cvae_encoder": 1 + config.chunk,  # training only
    }


def preset_flops(config: PolicyConfig, batch: int) -> dict[str, Any]:
    """FLOPs of one preset/method: backbone per frame, head per policy call and per
    training sample (forward + backward of a ``batch``-sample loss, divided by it)."""
    backbone = _backbone(config)
    grid = backbone.grid_size()
    with seeded_init(config.seed):
        model = build_model(config, backbone.out_channels, grid)
    side = backbone.input_size
    frame = torch.randint(0, 256, (1, 3, side, side), dtype=torch.uint8)
    with torch.no_grad():
        features = backbone(frame)

    backbone.eval()
    with torch.no_grad():
        backbone_total, backbone_modules = count_flops(lambda: backbone(frame))

    # frozen for the call: the counter's module tracker hooks every tensor that needs grad
    model.eval().requires_grad_(False)
    with torch.no_grad():
        # HLF: the selector, then one stage's policy (a call runs only the current stage's)
        stage = torch.zeros(1, dtype=torch.long)
        # a model with a previous_frame_gap reads the previous call's map, computed then
        head_call, _ = count_flops(
            lambda: model.predict_action_chunk(features, stage, previous=features)
        )

    model.train().requires_grad_(True)
    generator = torch.Generator().manual_seed(config.seed)
    batch_features = features.expand(batch, -1, -1, -1).contiguous()
    actions = torch.randn(batch, config.chunk, 3, generator=generator)
    mask = torch.ones(batch, config.chunk, dtype=torch.bool)
    progress = torch.randn(batch, generator=generator)
    stages = torch.arange(batch) % 3

    def train_step() -> None:
        loss, _ = model(
            {
                "features": batch_features,
                "actions": actions,
                "mask": mask,
                "progress": progress,
                "stage": stages,
                "previous_features": batch_features,  # read by models with a gap only
            }
        )
        loss.backward()

    head_train, _ = count_flops(train_step)
    head_train_per_sample = head_train / batch
    # A sample of a model with a previous_frame_gap is two frames wherever the backbone
    # runs per sample; a policy call reuses the previous call's map.
    frames = 2 if config.previous_frame_gap else 1

    flops: dict[str, Any] = {
        "backbone_forward_per_frame": backbone_total,
        "head_per_policy_call": head_call,
        "policy_call": backbone_total + head_call,
        "policy_call_per_control_cycle": (backbone_total + head_call) / config.executed_steps,
        "head_train_per_sample": head_train_per_sample,
    }
    if config.learnable_backbone:
        # no feature cache: every sample runs the backbone forward and backward
        backbone.train()

        def backbone_step() -> None:
            backbone(frame).sum().backward()

        backbone_step_flops, _ = count_flops(backbone_step)
        flops["backbone_train_per_sample"] = frames * backbone_step_flops
        flops["train_per_sample"] = head_train_per_sample + flops["backbone_train_per_sample"]
    else:
        # cached features: the backbone runs once per cached frame copy, not per sample;
        # without a cache (online augmentation) each sample adds a backbone forward per frame
        flops["train_per_sample_cached"] = head_train_per_sample
        flops["train_per_sample_uncached"] = head_train_per_sample + frames * backbone_total

    tokens = _tokens(backbone)
    if isinstance(backbone, ViTBackbone):
        n = tokens["grid_tokens"] + tokens["prefix_tokens"]
        blocks = sum(
            v for k, v in backbone_modules.items() if k.count(".") == 2 and ".blocks." in k
        )
        flops["backbone_blocks_per_frame"] = blocks
        flops["backbone_blocks_formula"] = tokens["blocks_run"] * vit_block_flops(
            n, tokens["width"], tokens["mlp_hidden"]
        )
    return {
        "preset": config.preset,
        "method": config.method,
        "backbone": {
            k: v
            for k, v in backbone.describe().items()
            if k in ("name", "input_size", "stride", "block", "learnable")
        }
        | tokens,
        "head_tokens": _head_tokens(config, model.visual_tokens),
        "executed_steps": config.executed_steps,
        "train_batch": batch,
        "parameters": {
            "backbone_used": sum(p.numel() for p in backbone.parameters()),
            "head": sum(p.numel() for p in model.parameters()),
        },
        "flops": flops,
    }


def bench_flops(
    repeats: int = 50,
    presets: str = "cpu,paper",
    method: str = "microhookact",
    input_size: str | None = None,
    stride: str | None = None,
    local_size: str | None = None,
    batch: str | None = None,
) -> dict[str, Any]:
    """FLOPs per frame, per training sample and per policy call of each named preset
    (``repeats`` unused: a count is exact). ``input_size``, ``stride`` and ``local_size``
    override every preset's (tests count a tiny size); ``batch`` is the training batch
    (default the preset's)."""
    if method not in BY_NAME:
        raise ValueError(f"option 'method': expected one of {list(BY_NAME)}, got {method!r}")
    changes: dict[str, Any] = {}
    for field, value in (
        ("input_size", input_size),
        ("backbone_stride", stride),
        ("local_size", local_size),
    ):
        if value is not None:
            changes[field] = int(value)
    results = []
    for name in presets.split(","):
        config = registered(method).config(name).replace(**changes)
        size = config.batch_size if batch is None else int(batch)
        if size < 1:
            raise ValueError(f"option 'batch': expected at least 1, got {size}")
        results.append(preset_flops(config, size))
    return {
        "benchmark": "flops",
        "counter": COUNTER_NOTE,
        "torch": torch.__version__,
        "presets": results,
    }
