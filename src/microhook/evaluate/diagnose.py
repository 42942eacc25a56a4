"""``microhook diagnose``: checks of a trained run that need no closed-loop rollout.

``diagnose open-loop RUN`` screens a run on its validation episodes, teacher-forced
(``evaluate/openloop.py``): the switch to threading and the in-plane response against
the demonstrations, written as JSON with a short table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from microhook.devices import add_device_arguments
from microhook.files import write_json_atomic


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "diagnose", help="checks of a trained run without closed-loop rollouts"
    )
    checks = parser.add_subparsers(dest="check", required=True)
    open_loop = checks.add_parser(
        "open-loop",
        help="the switch to threading and the in-plane response on the run's validation "
        "episodes, teacher-forced (docs/evaluation.md, 'Open-loop screening')",
    )
    open_loop.add_argument("run", type=Path, help="run directory of `microhook train`")
    open_loop.add_argument(
        "--data",
        type=Path,
        help="the episodes the run was trained on (default: for a run of `microhook "
        "reproduce`, its OUT/demos, or OUT/data/NAME for a round of corrections)",
    )
    open_loop.add_argument(
        "--val-episodes",
        type=int,
        help="held-out episodes, as given to train (default: the usable episodes of "
        "--data beyond the training episodes the run's norm_stats.json lists)",
    )
    open_loop.add_argument("--checkpoint", default="best", choices=["best", "last"])
    open_loop.add_argument(
        "--out", type=Path, help="JSON summary (default: RUN/open_loop_CHECKPOINT.json)"
    )
    open_loop.add_argument(
        "--json", action="store_true", help="print the JSON summary instead of the table"
    )
    add_device_arguments(open_loop)
    open_loop.set_defaults(func=_open_loop)


def _open_loop(args: argparse.Namespace) -> int:
    from microhook.evaluate.openloop import format_table, open_loop

    report = open_loop(
        args.run,
        args.data,
        checkpoint=args.checkpoint,
        val_episodes=args.val_episodes,
        device=args.device,
        precision=args.precision,
    )
    out = args.out or args.run / f"open_loop_{args.checkpoint}.json"
    write_json_atomic(out, report)
    print(json.dumps(report, indent=2) if args.json else f"{format_table(report)}\nwritten: {out}")
    return 0
