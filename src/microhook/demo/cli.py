"""``microhook collect``: scripted-expert demonstrations into a directory of episodes;
``microhook correct``: the expert's corrections of a trained policy's rollouts."""

from __future__ import annotations

import argparse
from pathlib import Path

from microhook.demo.collect import collect
from microhook.overrides import add_override_argument, parse_overrides


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect", help="record scripted-expert demonstrations (HDF5 episodes)"
    )
    parser.add_argument("--episodes", type=int, default=65, help="successful takes to save")
    parser.add_argument("--setup", default="standard", help="setup name or .yaml path")
    parser.add_argument("--needle", default="demo", help="needle: demo, eval or .yaml path")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first take")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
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

    from microhook.demo.corrections import CORRECTION_SEED_BASE

    correct = subparsers.add_parser(
        "correct",
        help="run a trained policy under the scripted expert's watch and record the "
        "expert's take-overs as episodes (HG-DAgger-style data aggregation)",
    )
    correct.add_argument("run", type=Path, help="training run directory of the policy")
    correct.add_argument("--out", type=Path, required=True, help="directory of the episodes")
    correct.add_argument("--rollouts", type=int, default=40, help="rollouts to run")
    correct.add_argument("--setup", default="standard", help="setup name or .yaml path")
    correct.add_argument("--needle", default="demo", help="needle: demo, eval or .yaml path")
    correct.add_argument(
        "--first-seed", type=int, default=CORRECTION_SEED_BASE, help="seed of the first rollout"
    )
    correct.add_argument("--checkpoint", default="best", help="checkpoint: best or last")
    correct.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    correct.add_argument(
        "--max-cycles", type=int, default=None, help="time limit (default: the setup's)"
    )
    add_override_argument(
        correct, "override a take-over rule (an InterventionConfig field), e.g. misaligned_um=1e9"
    )
    correct.set_defaults(func=_correct)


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


def _correct(args: argparse.Namespace) -> int:
    from microhook.demo.corrections import InterventionConfig, collect_corrections

    rules = parse_overrides(InterventionConfig(max_cycles=args.max_cycles), args.set)
    report = collect_corrections(
        args.run,
        args.out,
        args.rollouts,
        setup=args.setup,
        needle=args.needle,
        first_seed=args.first_seed,
        config=rules,
        checkpoint=args.checkpoint,
        workers=args.workers,
    ).as_dict()
    print(
        f"saved {report['saved']} corrections to {args.out} from {report['rollouts']} rollouts "
        f"(take-overs {report['triggers']}, policy unaided successes "
        f"{report['policy_successes_unaided']}, expert failures after take-over "
        f"{report['expert_failures_after_takeover']}, {report['wall_time_s']:.0f} s)"
    )
    return 0
