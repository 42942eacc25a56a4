"""``microhook bench TARGET``: benchmarks that print one JSON object each (speed, and
``contact``: how often a person-like operator hooks on the simulator's contact; ``rig``: what
the emulated rig devices cost a control cycle; ``flops``: the operations each preset's
backbone and head count per frame, training sample and policy call).

Each target lives in the room that owns the code it measures; this table only names it.
"""

import argparse
import importlib
import json
import sys

TARGETS: dict[str, str] = {
    "sim": "microhook.sim.bench:bench_sim",
    "contact": "microhook.demo.operator:bench_contact",
    "contact-calibration": "microhook.demo.operator:bench_contact_calibration",
    "features": "microhook.policy.bench:bench_features",
    "train": "microhook.train.bench:bench_train",
    "policy": "microhook.train.bench:bench_policy",
    "evaluate": "microhook.evaluate.bench:bench_evaluate",
    "flops": "microhook.policy.flops:bench_flops",
    "rig": "microhook.robot.bench:bench_rig",
    "loop": "microhook.robot.loop_bench:bench_loop",
}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="benchmarks (JSON on stdout)")
    parser.add_argument("target", choices=sorted(TARGETS))
    parser.add_argument("--json", action="store_true", help="print JSON (the only format)")
    parser.add_argument("--repeats", type=int, default=50, help="timed repetitions")
    parser.add_argument("--backbone", help="backbone for `features` (same as --option backbone=)")
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="target-specific option, repeatable",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    module_name, func_name = TARGETS[args.target].split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    options = dict(opt.split("=", 1) for opt in args.option)
    if args.backbone:
        options["backbone"] = args.backbone
    result = func(repeats=args.repeats, **options)
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0
