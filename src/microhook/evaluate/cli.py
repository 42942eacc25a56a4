"""``microhook evaluate``: closed-loop rollouts of one trained run (or the scripted expert)
on a protocol, written as per-rollout JSON plus a summary (JSON and Markdown) and the
report page ``report.html``."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from microhook.demo.expert import EXPERT_EXECUTED_STEPS, ExpertConfig
from microhook.devices import add_device_arguments
from microhook.evaluate.figures import table_one_markdown
from microhook.evaluate.report_html import Evaluation, write_html_report
from microhook.evaluate.rollout import RolloutConfig
from microhook.evaluate.runner import ControllerSpec, evaluate, summarise
from microhook.files import write_json_atomic, write_text_atomic
from microhook.overrides import add_override_argument, parse_overrides
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.sim.cli import add_contact_argument
from microhook.sim.config import to_dict
from microhook.sim.protocols import PROTOCOLS, protocol_jobs


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="closed-loop rollouts of a trained run on a protocol"
    )
    parser.add_argument("run", help="run directory of `microhook train`, or 'expert'")
    parser.add_argument("--protocol", default="paper", choices=sorted(PROTOCOLS))
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--checkpoint", default="best", choices=["best", "last"])
    parser.add_argument("--per-setup", type=int, help="cap the rollouts of each setup")
    parser.add_argument("--max-cycles", type=int, help="cap the rollout length (cycles)")
    parser.add_argument("--needle", default="eval", help="needle name or YAML (default: eval)")
    parser.add_argument("--workers", type=int, help="worker processes (default: all cores)")
    parser.add_argument("--video", action="store_true", help="also write one MP4 per rollout")
    add_contact_argument(parser)
    parser.add_argument(
        "--paired",
        action="store_true",
        help="every setup draws the scene of the seed alone, the same geometry under each "
        "look (default: each setup its own scenes, independent trials)",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        help="rollouts each worker steps in lockstep, their frames sent through the policy "
        "as one batch (default: from the policy's device, 8 on a CPU; 1: one rollout at a "
        "time). Outcomes do not depend on it; the expert always runs one at a time",
    )
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run the rollouts as tasks on this Ray cluster ('auto': the one running on "
        "this machine; HOST:PORT; ray://HOST:PORT), the run's files shipped to the workers "
        "(needs microhook[cluster]); default: local worker processes",
    )
    parser.add_argument(
        "--executed-steps",
        type=int,
        help="chunk steps executed per policy call, so the policy is called every N cycles "
        "(default: 2, the paper's protocol; other values are diagnostics)",
    )
    add_device_arguments(parser)
    add_override_argument(
        parser,
        "with 'expert': override an operator parameter (an ExpertConfig field), e.g. to "
        "evaluate the expert a collection was made with",
    )
    parser.set_defaults(func=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    if args.run == "expert":
        expert = parse_overrides(ExpertConfig(), args.set)
        spec, name = ControllerSpec("expert", expert=expert), "expert"
        if args.executed_steps is not None:
            raise ValueError("--executed-steps: the expert reacts every cycle; policies only")
    elif args.set:
        raise ValueError(f"--set {args.set[0]!r}: operator overrides apply to 'expert' only")
    else:
        run = Path(args.run)
        if not (run / "config.json").is_file():
            raise FileNotFoundError(f"{run}: not a training run (no config.json); or use 'expert'")
        saved = PolicyConfig.load(run / "config.json")
        executed_steps = args.executed_steps
        if executed_steps is None:
            executed_steps = saved.executed_steps
        if not 1 <= executed_steps <= saved.chunk:
            raise ValueError(
                f"--executed-steps {executed_steps}: expected 1 to the run's chunk ({saved.chunk})"
            )
        spec = ControllerSpec(
            "policy",
            str(run),
            args.checkpoint,
            executed_steps=executed_steps,
            device=args.device,
            precision=args.precision,
        )
        name = run.name
    config = RolloutConfig(
        needle=args.needle, max_cycles=args.max_cycles, contact=args.contact, paired=args.paired
    )
    if args.batch_size is not None and args.batch_size < 1:
        raise ValueError(f"--batch-size {args.batch_size}: expected at least 1")
    if args.ray is not None and args.workers is not None:
        raise ValueError("--workers: local worker processes only; Ray runs a task per CPU")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rollouts = evaluate(
        spec,
        args.protocol,
        config,
        workers=args.workers,
        jobs=protocol_jobs(args.protocol, args.per_setup),
        video_dir=out / "videos" if args.video else None,
        batch_size=args.batch_size,
        ray_address=args.ray,
    )
    seconds = time.perf_counter() - start
    summary = {
        "run": args.run,
        "protocol": args.protocol,
        "needle": args.needle,
        "max_cycles": args.max_cycles,
        "contact": args.contact,
        "paired": args.paired,
        "executed_steps": EXPERT_EXECUTED_STEPS if spec.kind == "expert" else spec.executed_steps,
        **({"expert": to_dict(spec.expert)} if spec.expert else {}),
        "wall_time_s": seconds,
        "table": summarise(rollouts),
    }
    write_json_atomic(out / "rollouts.json", rollouts)
    write_json_atomic(out / "summary.json", summary)
    intervals = args.protocol != "paper"
    markdown = table_one_markdown({name: summary["table"]}, intervals=intervals)
    write_text_atomic(out / "summary.md", f"# {name}, {args.protocol} protocol\n\n{markdown}\n")
    videos = "videos" if args.video else None
    evaluation = Evaluation(name, args.protocol, rollouts, str(out / "rollouts.json"), videos)
    write_html_report(out, [evaluation], f"{name}, {args.protocol} protocol")
    print(
        json.dumps(
            {k: v for k, v in summary.items() if k != "table"}
            | {"overall": summary["table"]["overall"]},
            indent=2,
        )
    )
    return 0
