"""``microhook view``: an episode or a rollout as a Rerun recording (``.rrd``, or a viewer
with ``--spawn``).

What is logged, on the timelines ``cycle`` and ``time``: the camera stream
(``camera/image``, JPEG-compressed) with the simulator's tip and loop boxes when the
episode has ground truth; the tip, its path and the loop centre in 3D in {R}
(``world/...``, Z down; the loop drawn as a point of radius 25 um, the 50 um loop); the
threading flag, the contact state and the commands as scalars (``command/C`` or
``command/R``, in the frame each was issued in); for a policy's rollout its object
attention over the frame (``camera/attention``) and predicted progress at each call.

An EPISODE is an HDF5 episode file (``data/episode.py``). A ROLLOUT is an entry of a
``rollouts.json`` of ``microhook evaluate`` (``--rollout N``, 0-based, in the file's
order). Rollouts keep no frames, so the rollout is replayed: the controller named by the
``summary.json`` beside the file (a run directory, or ``expert`` with its operator
model; ``--run`` names another) on the same scene, seed, needle and cycle cap. The
scripted expert replays exactly; a policy replays up to float32 noise (a batched
evaluation sums in another order), so a replay whose outcome or length differs from the
saved one says so.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from microhook.data.episode import read_episode
from microhook.demo.expert import ExpertConfig
from microhook.evaluate.rollout import RolloutConfig, RolloutResult, rollout
from microhook.evaluate.runner import ControllerSpec
from microhook.files import atomic_path

LOOP_RADIUS_UM = 25.0
"""The drawn loop's radius: the 50 um micro-loop."""


def _rerun() -> Any:
    try:
        import rerun
    except ImportError:
        raise ValueError(
            "microhook view needs the Rerun SDK: pip install 'microhook[view]'"
        ) from None
    return rerun


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "view", help="an episode or a rollout as a Rerun recording (.rrd, or --spawn a viewer)"
    )
    parser.add_argument("source", type=Path, help="an HDF5 episode, or a rollouts.json")
    parser.add_argument(
        "--rollout", type=int, help="with a rollouts.json: the entry to replay (0-based)"
    )
    parser.add_argument(
        "--run",
        help="with a rollouts.json: the run directory (or 'expert') to replay with, instead "
        "of the one its summary.json names",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="the .rrd to write (default: beside the source, EPISODE.rrd or rollout_N.rrd)",
    )
    parser.add_argument("--spawn", action="store_true", help="also open a Rerun viewer")
    parser.set_defaults(func=_view)


def _view(args: argparse.Namespace) -> int:
    source: Path = args.source
    if not source.is_file():
        raise FileNotFoundError(
            f"{source}: no such file (expected an .h5 episode or a rollouts.json)"
        )
    if source.suffix == ".json":
        if args.rollout is None:
            raise ValueError(f"{source}: a rollouts.json needs --rollout N (the entry to replay)")
        out = args.out or source.with_name(f"rollout_{args.rollout}.rrd")
        view_rollout(source, args.rollout, out, args.run, spawn=args.spawn)
    else:
        if args.rollout is not None or args.run is not None:
            raise ValueError(f"{source}: --rollout and --run apply to a rollouts.json only")
        out = args.out or source.with_suffix(".rrd")
        view_episode(source, out, spawn=args.spawn)
    print(f"wrote {out}")
    return 0


def _recording(name: str, out: Path, tmp: Path, spawn: bool) -> Any:
    """A recording stream writing to ``tmp`` (and a spawned viewer)."""
    rr = _rerun()
    rec = rr.RecordingStream("microhook")
    if spawn:
        rec.spawn(connect=False)
        rec.set_sinks(rr.FileSink(str(tmp)), rr.GrpcSink())
    else:
        rec.save(str(tmp))
    rec.send_recording_name(f"{name} ({out.name})")
    # {R}: X, Y, Z of the stages, Z pointing down.
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
    return rec


def _log_cycle(rec: Any, t: int, period: float) -> None:
    rec.set_time("cycle", sequence=t)
    rec.set_time("time", duration=t * period)


def _log_world(rec: Any, tip_R: np.ndarray, loop_R: np.ndarray | None, t: int) -> None:
    """The tip, its path so far and (when known) the loop centre at cycle ``t``, in {R}."""
    rr = _rerun()
    rec.log("world/tip", rr.Points3D([tip_R[t]], radii=3.0, colors=[[40, 120, 230]]))
    rec.log("world/tip_path", rr.LineStrips3D([tip_R[: t + 1]], colors=[[40, 120, 230]]))
    if loop_R is not None:
        loop = rr.Points3D([loop_R[t]], radii=LOOP_RADIUS_UM, colors=[[240, 150, 30]])
        rec.log("world/loop", loop)


def view_episode(path: Path, out: Path, spawn: bool = False) -> None:
    """Write the episode file ``path`` as the Rerun recording ``out``."""
    rr = _rerun()
    episode = read_episode(path)
    gt = episode.gt
    # A real recording has no ground truth: its stage reading is the tip.
    tip_R = gt.tip_R if gt is not None else episode.position_R
    period = episode.control_period_s
    frames = ("C", "R")
    with atomic_path(out) as tmp:
        rec = _recording(path.stem, out, tmp, spawn)
        for t in range(episode.n_frames):
            _log_cycle(rec, t, period)
            rec.log("camera/image", rr.Image(episode.images[t]).compress(jpeg_quality=90))
            rec.log("threading", rr.Scalars(float(episode.threading[t])))
            frame = frames[int(episode.command_frame[t])]
            rec.log(f"command/{frame}", rr.Scalars(episode.command[t]))
            _log_world(rec, tip_R, None if gt is None else gt.loop_R, t)
            if gt is not None:
                rec.log("contact", rr.Scalars(float(gt.contact[t])))
                boxes = np.stack([gt.tip_box[t], gt.loop_box[t]])
                rec.log(
                    "camera/boxes",
                    rr.Boxes2D(
                        array=boxes, array_format=rr.Box2DFormat.XYXY, labels=["tip", "loop"]
                    ),
                )
        rec.log("outcome", rr.TextLog(f"{episode.source} {episode.outcome}"))
        rec.flush()
        rec.disconnect()


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not JSON ({err})") from None


def _load_rollout(path: Path, index: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Entry ``index`` of the rollouts file ``path`` and the summary.json beside it ({}
    when there is none)."""
    rows = _read_json(path)
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ValueError(
            f"{path}: expected a list of rollout objects, as microhook evaluate writes"
        )
    if not 0 <= index < len(rows):
        raise ValueError(
            f"--rollout {index}: expected 0 to {len(rows) - 1} ({path} has {len(rows)})"
        )
    row = rows[index]
    for name, kind in (("setup", str), ("seed", int), ("outcome", str), ("cycles", int)):
        if not isinstance(row.get(name), kind):
            raise ValueError(
                f"{path}: rollout {index}: field '{name}': expected {kind.__name__}, "
                f"got {row.get(name)!r}"
            )
    summary_path = path.with_name("summary.json")
    summary = _read_json(summary_path) if summary_path.is_file() else {}
    if not isinstance(summary, dict):
        raise ValueError(f"{summary_path}: expected a JSON object, as microhook evaluate writes")
    return row, summary


def _spec(summary: dict[str, Any], run: str | None, where: Path) -> ControllerSpec:
    """The controller that made the rollouts, from their summary.json (or ``run``)."""
    name = run or summary.get("run")
    if name is None:
        raise ValueError(f"{where}: field 'run' is missing; name the controller with --run")
    if name == "expert":
        given = summary.get("expert", {}) if run is None else {}
        known = {f.name for f in fields(ExpertConfig)}
        unknown = sorted(set(given) - known)
        if unknown:
            raise ValueError(f"{where}: field 'expert': unknown operator parameters {unknown}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
        return ControllerSpec("expert", expert=ExpertConfig(**values))
    if not (Path(name) / "config.json").is_file():
        raise FileNotFoundError(f"{name}: not a training run (no config.json); give --run RUN")
    return ControllerSpec("policy", name, executed_steps=summary.get("executed_steps"))


def replay(path: Path, index: int, run: str | None = None) -> tuple[dict[str, Any], RolloutResult]:
    """Rollout ``index`` of the rollouts file ``path``, its saved row and its replay with
    frames and policy calls recorded."""
    row, summary = _load_rollout(path, index)
    spec = _spec(summary, run, path.with_name("summary.json"))
    config = RolloutConfig(
        needle=summary.get("needle", "eval"),
        max_cycles=summary.get("max_cycles"),
        contact=summary.get("contact"),
        paired=bool(summary.get("paired", False)),
    )
    controller = spec.build()
    result = rollout(
        controller, row["setup"], row["seed"], config, record_frames=True, record_calls=True
    )
    if (result.outcome, result.cycles) != (row["outcome"], row["cycles"]):
        print(
            f"{path}: rollout {index}: the replay ended {result.outcome} after "
            f"{result.cycles} cycles, the saved rollout {row['outcome']} after "
            f"{row['cycles']} (a policy replays up to float32 noise; an older summary.json "
            "has no max_cycles)"
        )
    return row, result


def view_rollout(
    path: Path, index: int, out: Path, run: str | None = None, spawn: bool = False
) -> None:
    """Replay rollout ``index`` of the rollouts file ``path`` and write it as the Rerun
    recording ``out``."""
    rr = _rerun()
    row, result = replay(path, index, run)
    period = result.time_s / max(result.cycles, 1)
    tip_R = result.positions_R
    loop_R = result.loop_C @ result.R_CR
    calls = {
        int(info["cycle"]): call for info, call in zip(result.infos, result.calls, strict=True)
    }
    threading = result.threading_cycle
    with atomic_path(out) as tmp:
        rec = _recording(f"{row['setup']}_{row['seed']}", out, tmp, spawn)
        for t, frame in enumerate(result.frames):
            _log_cycle(rec, t, period)
            rec.log("camera/image", rr.Image(frame).compress(jpeg_quality=90))
            _log_world(rec, tip_R, loop_R, t)
            rec.log("threading", rr.Scalars(float(threading is not None and t >= threading)))
            rec.log("contact", rr.Scalars(float(result.contact[t])))
            if t < len(result.commands_C):
                rec.log("command/C", rr.Scalars(result.commands_C[t]))
            call = calls.get(t)
            if call is not None and getattr(call, "progress", None) is not None:
                rec.log("progress", rr.Scalars(float(call.progress)))
            if call is not None and getattr(call, "attention", None) is not None:
                rec.log("camera/attention", rr.Image(_overlay(call.attention, frame.shape[:2])))
        rec.log("outcome", rr.TextLog(f"{result.outcome} after {result.cycles} cycles"))
        rec.flush()
        rec.disconnect()


def _overlay(attention: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The attention map as an RGBA image of the frame's size: inferno colours, opacity
    growing with attention, so the frame shows through where the policy does not look."""
    h, w = shape
    up = cv2.resize(np.clip(np.asarray(attention, np.float32), 0, 1), (w, h))
    rgb = cv2.applyColorMap((up * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    alpha = (up * 200).astype(np.uint8)[..., None]
    return np.concatenate([rgb, alpha], axis=2)
