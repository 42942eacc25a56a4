"""``microhook diagnose``: checks of a run, its evaluations or demonstrations, running no rollout.

``diagnose open-loop RUN`` screens a run on its validation episodes, teacher-forced
(``evaluate/openloop.py``): the switch to threading and the in-plane response against
the demonstrations, written as JSON with a short table. ``diagnose press-timing DEMOS``
reads demonstrations alone: how soon fine alignment moves towards the loop, by offset,
as median and mean (what an L1 and an L2 loss learn). ``diagnose crossing SOURCE...``
reads evaluations' rollouts or demonstrations: the in-plane miss at the loop's plane
(``evaluate/crossing.py``). ``diagnose recolour SRC --like DIR --out OUT`` writes copies
of SRC's episodes with DIR's mean colour (``data/recolour.py``), for an open-loop screen
that tells a colour shift from the rest of a setup's change.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from microhook.devices import add_device_arguments
from microhook.files import write_json_atomic


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "diagnose", help="checks of a run, its evaluations or demonstrations, running no rollout"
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
    open_loop.add_argument(
        "--held-out",
        type=Path,
        help="screen every episode of this directory instead, episodes the run never saw "
        "(for example `microhook collect --setup new_background` takes); not with --data",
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
    timing = checks.add_parser(
        "press-timing",
        help="how soon the demonstrations' fine alignment moves towards the loop, by "
        "in-plane offset: median and mean (docs/policy.md, action_loss)",
    )
    timing.add_argument("data", type=Path, help="directory of episodes (demonstrations)")
    timing.add_argument(
        "--val-episodes",
        type=int,
        default=5,
        help="held-out episodes left out, as in train (default 5): the training split is read",
    )
    timing.add_argument("--out", type=Path, help="also write the JSON summary here")
    timing.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    timing.set_defaults(func=_press_timing)
    crossing = checks.add_parser(
        "crossing",
        help="the in-plane miss at the loop: the point's distance from the loop centre as "
        "it comes down to the loop's plane, of evaluations or demonstrations "
        "(docs/evaluation.md, 'The miss at the loop')",
    )
    crossing.add_argument(
        "sources",
        type=Path,
        nargs="+",
        help="an evaluation's rollouts.json (or its directory), or a directory of episodes",
    )
    crossing.add_argument("--out", type=Path, help="also write the JSON summaries here")
    crossing.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    crossing.set_defaults(func=_crossing)
    recolour = checks.add_parser(
        "recolour",
        help="copies of episodes with another set's mean colour (layout and texture kept), "
        "to screen with open-loop --held-out (docs/evaluation.md, 'Colour alone')",
    )
    recolour.add_argument("source", type=Path, help="directory of episodes to copy")
    recolour.add_argument(
        "--like", type=Path, required=True, help="directory of episodes whose mean colour to take"
    )
    recolour.add_argument("--out", type=Path, required=True, help="new directory for the copies")
    recolour.set_defaults(func=_recolour)


def _open_loop(args: argparse.Namespace) -> int:
    from microhook.evaluate.openloop import format_table, open_loop

    report = open_loop(
        args.run,
        args.data,
        checkpoint=args.checkpoint,
        val_episodes=args.val_episodes,
        held_out=args.held_out,
        device=args.device,
        precision=args.precision,
    )
    out = args.out or args.run / f"open_loop_{args.checkpoint}.json"
    write_json_atomic(out, report)
    print(json.dumps(report, indent=2) if args.json else f"{format_table(report)}\nwritten: {out}")
    return 0


def _press_timing(args: argparse.Namespace) -> int:
    from microhook.data.dataset import DatasetConfig, EpisodeDataset
    from microhook.evaluate.openloop import Demonstrations, format_press_timing, press_timing

    split = EpisodeDataset(args.data, "train", DatasetConfig(val_episodes=args.val_episodes))
    report = press_timing(Demonstrations.from_split(split))
    if args.out:
        write_json_atomic(args.out, report)
    print(json.dumps(report, indent=2) if args.json else format_press_timing(report))
    return 0


def _crossing(args: argparse.Namespace) -> int:
    from microhook.evaluate.crossing import crossings_of, format_table, summarize

    report = {str(source): summarize(crossings_of(source)) for source in args.sources}
    if args.out:
        write_json_atomic(args.out, report)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print("\n".join(format_table(name, summary) for name, summary in report.items()))
    return 0


def _recolour(args: argparse.Namespace) -> int:
    from microhook.data.recolour import recolour

    record = recolour(args.source, args.like, args.out)
    print(
        f"wrote {record['episodes']} episodes to {args.out}: mean RGB "
        f"{record['source_mean_rgb']} -> {record['target_mean_rgb']} (gains {record['gains']})"
    )
    return 0
