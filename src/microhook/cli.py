"""The ``microhook`` command line. Each sub-command is registered by the room that owns it."""

import argparse
import importlib
import sys

# module -> function that adds its sub-parser(s); imported lazily so `--help` stays fast.
SUBCOMMANDS: list[str] = [
    "microhook.sim.cli",
    "microhook.demo.cli",
    "microhook.train.cli",
    "microhook.train.corrections_cli",
    "microhook.robot.teleop_cli",
    "microhook.robot.cli",
    "microhook.data.cli",
    "microhook.evaluate.cli",
    "microhook.evaluate.view",
    "microhook.evaluate.diagnose",
    "microhook.reproduce",
    "microhook.bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="microhook", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    for module_name in SUBCOMMANDS:
        importlib.import_module(module_name).add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        # Bad input: one clear line, no traceback.
        print(f"microhook: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
