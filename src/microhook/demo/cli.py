"""``microhook collect``: scripted-expert demonstrations into a directory of episodes
(``microhook correct``, which needs a trained policy, is ``train.corrections_cli``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from microhook.demo.collect import collect
from microhook.overrides import add_override_argument, parse_overrides
from microhook.sim.cli import add_contact_argument


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect", help="record scripted-expert demonstrations (HDF5 episodes)"
    )
    parser.add_argument("--episodes", type=int, default=65, help="successful takes to save")
    parser.add_argument("--setup", default="standard", help="setup name or .yaml path")
    parser.add_argument("--needle", default="demo", help="needle: demo, eval or .yaml path")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first take")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    add_contact_argument(parser)
    add_override_argument(
        parser, "override an operator parameter (an ExpertConfig field), e.g. aim_spread_um=4"
    )
    parser.add_argument(
        "--vary-needle",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="give each take its own needle drawn around --needle (a NeedleVariation field), "
        "e.g. size_spread=0.15 or specular_range=[0.2,0.6]; repeatable",
    )
    parser.set_defaults(func=_collect)


def _collect(args: argparse.Namespace) -> int:
    from microhook.demo.collect import NeedleVariation
    from microhook.demo.expert import ExpertConfig

    config = parse_overrides(ExpertConfig(), args.set)
    variation = parse_overrides(NeedleVariation(), args.vary_needle, option="--vary-needle")
    report = collect(
        args.out,
        args.episodes,
        setup=args.setup,
        needle=args.needle,
        first_seed=args.first_seed,
        config=config,
        variation=variation,
        contact=args.contact,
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
