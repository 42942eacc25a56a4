"""``microhook train``: train a policy preset (or a baseline) on a directory of episodes."""

from __future__ import annotations

import argparse
from pathlib import Path

from microhook.devices import add_device_arguments
from microhook.overrides import add_override_argument, parse_overrides
from microhook.policy.configuration_microhook import PRESETS, PolicyConfig
from microhook.policy.methods import BY_NAME, registered


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train a policy on demonstration episodes")
    parser.add_argument("--preset", choices=sorted(PRESETS), help="config preset (default: cpu)")
    parser.add_argument(
        "--method",
        choices=list(BY_NAME),
        help="policy (default: microhookact), as `microhook reproduce` trains it",
    )
    parser.add_argument("--data", type=Path, required=True, help="directory of episodes")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue run/last exactly, with the run's own config.json (--set epochs=N "
        "extends it)",
    )
    parser.add_argument("--val-episodes", type=int, default=5, help="held-out episodes")
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="fine-tune this trained run (its best weights and normalisation), e.g. on "
        "demonstrations plus `microhook correct` episodes",
    )
    parser.add_argument(
        "--micro-batches",
        type=int,
        default=1,
        help="split each step's batch into N shards whose gradients are averaged "
        "(gradient accumulation; under torchrun, per rank); an N-rank torchrun run equals "
        "one process with --micro-batches N",
    )
    parser.add_argument(
        "--no-feature-cache",
        action="store_true",
        help="run the frozen backbone on every step's frames instead of caching its "
        "features (a learnable backbone always does)",
    )
    add_device_arguments(parser)
    add_override_argument(parser, "override a config field (a PolicyConfig field)")
    parser.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    from microhook.train.trainer import train

    config = parse_overrides(_base_config(args), args.set)
    result = train(
        config,
        args.data,
        args.out,
        resume=args.resume,
        val_episodes=args.val_episodes,
        init_from=args.init_from,
        device=args.device,
        precision=args.precision,
        micro_batches=args.micro_batches,
        use_feature_cache=not args.no_feature_cache,
    )
    if not result.run_by_this_process:
        return 0  # a torchrun rank other than 0: rank 0 reports
    final = result.final
    print(
        f"trained {config.method} ({config.preset}) in {result.train_seconds:.0f} s "
        f"(+{result.feature_seconds:.0f} s features): "
        f"train loss {final.get('train_loss', float('nan')):.4f}, "
        f"val loss {final.get('val_loss', float('nan')):.4f}; run in {args.out}"
    )
    return 0


def _base_config(args: argparse.Namespace) -> PolicyConfig:
    """The run's saved config when resuming one, else the method's in the preset."""
    saved = args.out / "config.json"
    if args.resume and saved.is_file():
        if args.preset or args.method:
            raise ValueError(
                f"--resume continues {args.out} with its own config ({saved}); "
                "--preset and --method do not apply (change fields with --set)"
            )
        return PolicyConfig.load(saved)
    return registered(args.method or "microhookact").config(args.preset or "cpu")
