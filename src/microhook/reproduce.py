"""``microhook reproduce``: the README's main job, as resumable stages in one directory.

Stages run in order; each writes its outputs and then a ``.done`` marker in
``OUT/stages/``, so a rerun skips finished stages (``--redo STAGE`` forces one). The
stages present so far:

* ``preview``: a contact sheet of the five setups through focus (``setups.png``) and an
  expert rollout video on the Standard setup (``rollout.mp4``);
* ``collect``: the paper's 65 scripted-expert demonstrations (60 train + 5 val).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from microhook.demo.collect import collect, command_to_camera
from microhook.demo.expert import ExpertConfig, ScriptedExpert
from microhook.sim.config import BUILTIN_SETUPS
from microhook.sim.env import HookingEnv
from microhook.sim.show import contact_sheet


def write_rollout_video(path: Path, setup: str = "standard", seed: int = 0) -> dict[str, object]:
    """Play the scripted expert once and write the microscope view as MP4."""
    env = HookingEnv(setup)
    image, info = env.reset(seed=seed)
    expert = ScriptedExpert(ExpertConfig(), env.R_CR, env.setup.optics, seed)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fps = 1.0 / env.setup.episode.control_period_s
    n = env.setup.optics.roi_px
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (n, n))
    if not writer.isOpened():
        raise OSError(f"cannot open a video writer for {path}")
    frames = 0
    while True:
        command = expert.act(info)
        label = f"t={info['time_s']:.2f}s stage {command.stage}"
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        cv2.putText(bgr, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
        writer.write(bgr)
        frames += 1
        image, _, terminated, truncated, info = env.step(command_to_camera(env, command))
        if terminated or truncated:
            writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            break
    writer.release()
    tmp.replace(path)
    return {"frames": frames + 1, "outcome": info["outcome"], "time_s": info["time_s"]}


def _stage_preview(out: Path, args: argparse.Namespace) -> dict[str, object]:
    contact_sheet(list(BUILTIN_SETUPS), out / "setups.png", seed=args.seed)
    video = write_rollout_video(out / "rollout.mp4", seed=args.seed)
    return {"contact_sheet": "setups.png", "video": "rollout.mp4", "rollout": video}


def _stage_collect(out: Path, args: argparse.Namespace) -> dict[str, object]:
    report = collect(out / "demos", args.episodes, setup="standard", needle="demo")
    return report.as_dict()


STAGES: dict[str, Callable[[Path, argparse.Namespace], dict[str, object]]] = {
    "preview": _stage_preview,
    "collect": _stage_collect,
}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("reproduce", help="the main job: run every stage, resumably")
    parser.add_argument("--out", type=Path, default=Path("out"), help="output directory")
    parser.add_argument("--episodes", type=int, default=65, help="demonstrations to collect")
    parser.add_argument("--seed", type=int, default=0, help="seed of the preview scene")
    parser.add_argument(
        "--stages", nargs="+", choices=list(STAGES), default=list(STAGES), help="stages to run"
    )
    parser.add_argument("--redo", nargs="*", default=[], choices=list(STAGES), help="rerun these")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    marks = out / "stages"
    marks.mkdir(parents=True, exist_ok=True)
    for name in args.stages:
        done = marks / f"{name}.done"
        if done.exists() and name not in args.redo:
            print(f"[{name}] already done ({done})")
            continue
        print(f"[{name}] running")
        start = time.perf_counter()
        result = STAGES[name](out, args)
        result["wall_time_s"] = time.perf_counter() - start
        tmp = done.with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=2, default=_plain))
        tmp.replace(done)
        print(f"[{name}] done in {result['wall_time_s']:.0f} s")
    return 0


def _plain(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")
