"""``microhook collect``: scripted-expert demonstrations into a directory of episodes."""

from __future__ import annotations

import argparse
from pathlib import Path

from microhook.demo.collect import collect


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect", help="record scripted-expert demonstrations (HDF5 episodes)"
    )
    parser.add_argument("--episodes", type=int, default=65, help="successful takes to save")
    parser.add_argument("--setup", default="standard", help="setup name or .yaml path")
    parser.add_argument("--needle", default="demo", help="needle: demo, eval or .yaml path")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first take")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.set_defaults(func=_collect)


def _collect(args: argparse.Namespace) -> int:
    report = collect(
        args.out, args.episodes, setup=args.setup, needle=args.needle, first_seed=args.first_seed
    )
    summary = report.as_dict()
    print(
        f"saved {summary['saved']} episodes to {args.out} "
        f"(discarded {len(report.discarded)} failed takes, "
        f"expert success {summary['expert_success_rate']:.1%}, "
        f"mean length {summary['mean_length_cycles']:.1f} cycles, "
        f"{summary['wall_time_s']:.0f} s)"
    )
    return 0
