"""``microhook data``: commands on directories of episodes (``data inspect``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="inspect directories of HDF5 episodes")
    commands = data.add_subparsers(dest="data_command", required=True)
    inspect = commands.add_parser(
        "inspect",
        help="figure (PNG) and JSON summary of a directory of episodes",
        description="Counts, lengths and outcomes, sample frames and the 3D trajectories "
        "in {C} of every episode in DIR; writes FILE.png and FILE.json.",
    )
    inspect.add_argument("dir", type=Path, help="directory of episode_*.h5 files")
    inspect.add_argument("--out", type=Path, required=True, help="output figure (.png)")
    inspect.add_argument("--samples", type=int, default=3, help="episodes whose frames are shown")
    inspect.set_defaults(func=_inspect)


def _inspect(args: argparse.Namespace) -> int:
    from microhook.data.inspect import inspect_directory

    info = inspect_directory(args.dir, args.out, samples=args.samples)
    cycles = info["length_cycles"]
    print(
        f"{info['episodes']} episodes, {info['successes']} successful, length "
        f"{cycles['min']:.0f}-{cycles['max']:.0f} cycles (median {cycles['median']:.0f}); "
        f"wrote {args.out} and {args.out.with_suffix('.json')}"
    )
    return 0
