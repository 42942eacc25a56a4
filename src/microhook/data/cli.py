"""``microhook data``: commands on directories of episodes (``data inspect``);
``microhook export`` / ``import``: episodes to and from other dataset formats (LeRobot)."""

from __future__ import annotations

import argparse
from pathlib import Path
from types import ModuleType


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

    export = subparsers.add_parser("export", help="write episodes in another dataset format")
    formats = export.add_subparsers(dest="export_format", required=True)
    to_lerobot = formats.add_parser(
        "lerobot",
        help="a LeRobot dataset (format v3.0) from a directory of episodes",
        description="Writes the episodes in DIR as a LeRobot v3.0 dataset (Parquet frames, "
        "lossless MP4 video, metadata) in a new directory; docs/lerobot.md has the mapping.",
    )
    to_lerobot.add_argument("dir", type=Path, help="directory of episode_*.h5 files")
    to_lerobot.add_argument("--out", type=Path, required=True, help="new dataset directory")
    to_lerobot.set_defaults(func=_export_lerobot)

    imp = subparsers.add_parser("import", help="read episodes from another dataset format")
    formats = imp.add_subparsers(dest="import_format", required=True)
    from_lerobot = formats.add_parser(
        "lerobot",
        help="episodes from a LeRobot dataset (format v3.0)",
        description="Writes the episodes of the LeRobot v3.0 dataset DIR as HDF5 episodes in "
        "a new directory; docs/lerobot.md lists the features it needs.",
    )
    from_lerobot.add_argument("dir", type=Path, help="LeRobot dataset directory (with meta/)")
    from_lerobot.add_argument("--out", type=Path, required=True, help="new episode directory")
    from_lerobot.set_defaults(func=_import_lerobot)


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


def _lerobot() -> ModuleType:
    """The LeRobot module, imported only when used: it needs the ``lerobot`` extra."""
    try:
        from microhook.data import lerobot
    except ModuleNotFoundError as err:
        raise ValueError(f"{err.name} is missing: pip install 'microhook[lerobot]'") from err
    return lerobot


def _export_lerobot(args: argparse.Namespace) -> int:
    info = _lerobot().export_lerobot(args.dir, args.out)
    print(
        f"exported {info['total_episodes']} episodes ({info['total_frames']} frames) to "
        f"{args.out} (LeRobot {info['codebase_version']}, fps {info['fps']})"
    )
    return 0


def _import_lerobot(args: argparse.Namespace) -> int:
    paths = _lerobot().import_lerobot(args.dir, args.out)
    print(f"imported {len(paths)} episodes to {args.out}")
    return 0
