"""``microhook sim ...``: look at the simulator (contact sheets)."""

from __future__ import annotations

import argparse
from pathlib import Path

from microhook.sim.config import CONTACTS
from microhook.sim.show import contact_sheet, resolve_setups


def add_contact_argument(parser: argparse.ArgumentParser) -> None:
    """``--contact NAME``: a named contact instead of the setups' own (docs/setups.md)."""
    parser.add_argument(
        "--contact",
        choices=sorted(CONTACTS),
        help="the contact model instead of the setup's (default: the setup's, 'calibrated' "
        "in every built-in setup; 'strict': the unscaled thresholds; 'mechanics')",
    )


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser("sim", help="simulator tools")
    commands = sim.add_subparsers(dest="sim_command", required=True)
    show = commands.add_parser("show", help="contact sheet of a scene through focus (PNG)")
    show.add_argument(
        "--setup", default="standard", help="setup name, a .yaml path, or 'all' for the five"
    )
    show.add_argument("--seed", type=int, default=0, help="scene seed")
    show.add_argument("--out", type=Path, required=True, help="output PNG")
    add_contact_argument(show)
    show.set_defaults(func=_show)


def _show(args: argparse.Namespace) -> int:
    path = contact_sheet(resolve_setups(args.setup), args.out, seed=args.seed, contact=args.contact)
    print(f"wrote {path}")
    return 0
