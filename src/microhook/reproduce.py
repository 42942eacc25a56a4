"""``microhook reproduce``: the README's main job, as resumable stages in one directory.

Stages run in order; each writes its outputs and then a ``.done`` marker in
``OUT/stages/`` that records the stage's scope (the methods, preset and sizes it ran
for). A rerun skips a stage whose marker has the same scope; a stage finished for
another scope (say, without ``--all-methods``) runs again and keeps what it can: the
demonstrations, finished trainings (which resume from their last epoch) and saved
rollouts. ``--redo STAGE`` forces a stage:

* ``preview``: a contact sheet of the five setups through focus (``setups.png``) and an
  expert rollout video on the Standard setup (``rollout.mp4``);
* ``collect``: the paper's 65 scripted-expert demonstrations (60 train + 5 val);
* ``train``: MicroHookACT (``--all-methods``: and the four baselines) on the preset;
* ``correct`` (only with ``--corrections N``; not the paper's protocol): N rounds of
  data aggregation for every evaluated method alike. Round r runs the method's current
  policy under the scripted expert's watch (``microhook correct``, the same seeds for
  every method), adds the expert's take-overs to the training data and fine-tunes the
  policy on it (``train --init-from``) into ``runs/<method>_round<r>``; the last
  round's policy is the one evaluated;
* ``evaluate``: closed-loop rollouts of every trained method on the paper protocol
  (``--extended``: also 50 per setup), the evaluation needle, fixed seeds;
* ``report``: ``report.md`` with Table I (and II with ``--all-methods``) beside the
  paper's numbers, the figures as PNG and ``results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from microhook.demo.collect import collect, command_to_camera
from microhook.demo.expert import ExpertConfig, ScriptedExpert
from microhook.evaluate.metrics import TABLE_TWO_FRAMES
from microhook.evaluate.runner import ControllerSpec
from microhook.evaluate.video import write_video
from microhook.files import read_json_record, write_json_atomic
from microhook.overrides import add_override_argument, parse_overrides
from microhook.policy.configuration_microhook import PRESETS, PolicyConfig, preset
from microhook.policy.methods import METHODS, registered
from microhook.sim.cli import add_contact_argument
from microhook.sim.config import BUILTIN_SETUPS
from microhook.sim.env import HookingEnv
from microhook.sim.show import contact_sheet
from microhook.workers import pool as worker_pool

if TYPE_CHECKING:
    from microhook.evaluate.report import ReportOptions


@dataclass(frozen=True)
class PipelineOptions:
    """The options of ``microhook reproduce`` (``add_parser`` documents each); built from
    the command line once, in ``_reproduce``, and passed to every stage."""

    out: Path = Path("out")
    episodes: int = 65
    seed: int = 0
    preset: str = "cpu"
    all_methods: bool = False
    extended: bool = False
    corrections: int = 0
    correction_rollouts: int = 40
    correction_epochs: int = 15
    epochs: int | None = None
    val_episodes: int = 5
    rollouts_per_setup: int | None = None
    max_cycles: int | None = None
    table_two_frames: int = TABLE_TWO_FRAMES
    """Clear-tip frames each Table II row averages (``--all-methods``)."""
    policy_overrides: tuple[str, ...] = ()
    """``--set KEY=VALUE`` changes to every trained method's policy config."""
    stages: tuple[str, ...] = ()
    """Stages to run, in order (empty: all of ``STAGES``)."""
    redo: tuple[str, ...] = ()
    """Stages to rerun even when their marker says they are done."""
    ray: str | None = None
    """A Ray cluster's address for the evaluate stage (None: local worker processes)."""
    contact: str | None = None
    """A named contact for the demonstrations and the evaluation (None: the setups')."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"--preset {self.preset!r}: expected one of {sorted(PRESETS)}")
        for name, value, least in (
            ("--episodes", self.episodes, 1),
            ("--val-episodes", self.val_episodes, 1),
            ("--corrections", self.corrections, 0),
            ("--correction-rollouts", self.correction_rollouts, 1),
            ("--correction-epochs", self.correction_epochs, 1),
            ("--epochs", self.epochs, 1),
            ("--rollouts-per-setup", self.rollouts_per_setup, 1),
            ("--max-cycles", self.max_cycles, 1),
            ("--table-two-frames", self.table_two_frames, 1),
        ):
            if value is not None and value < least:
                raise ValueError(f"{name} {value}: expected at least {least}")
        if self.contact is not None and self.corrections:
            raise ValueError("--contact: not with --corrections (their rollouts use the setups')")
        for name in (*self.stages, *self.redo):
            if name not in STAGES:
                raise ValueError(f"stage {name!r}: expected one of {list(STAGES)}")
        parse_overrides(preset(self.preset), list(self.policy_overrides))  # names the bad one

    @classmethod
    def from_namespace(cls, args: argparse.Namespace) -> PipelineOptions:
        """The options of a parsed ``microhook reproduce`` command line."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in vars(args).items() if k in names}
        values["policy_overrides"] = tuple(args.set)
        values["stages"] = tuple(values.get("stages") or ())
        values["redo"] = tuple(values.get("redo") or ())
        return cls(**values)

    def report(self) -> ReportOptions:
        """The report's share of the options."""
        from microhook.evaluate.report import ReportOptions  # matplotlib: only for a report

        return ReportOptions(
            self.preset,
            self.val_episodes,
            self.max_cycles,
            self.all_methods,
            self.corrections,
            self.table_two_frames,
            self.contact,
        )


def write_rollout_video(path: Path, setup: str = "standard", seed: int = 0) -> dict[str, object]:
    """Play the scripted expert once and write the microscope view as MP4."""
    env = HookingEnv(setup)
    image, info = env.reset(seed=seed)
    expert = ScriptedExpert(ExpertConfig(), env.R_CR, env.setup.optics, env.scene.entropy)
    frames, labels = [], []
    while True:
        command = expert.act(info)
        frames.append(image)
        labels.append(f"t={info['time_s']:.2f}s stage {command.stage}")
        image, _, terminated, truncated, info = env.step(command_to_camera(env, command))
        if terminated or truncated:
            frames.append(image)
            labels.append(f"t={info['time_s']:.2f}s {info['outcome']}")
            break
    write_video(path, frames, 1.0 / env.setup.episode.control_period_s, labels)
    return {"frames": len(frames), "outcome": info["outcome"], "time_s": info["time_s"]}


def _stage_preview(out: Path, options: PipelineOptions) -> dict[str, object]:
    contact_sheet(list(BUILTIN_SETUPS), out / "setups.png", seed=options.seed)
    video = write_rollout_video(out / "rollout.mp4", seed=options.seed)
    return {"contact_sheet": "setups.png", "video": "rollout.mp4", "rollout": video}


def _stage_collect(out: Path, options: PipelineOptions) -> dict[str, object]:
    demos = out / "demos"
    report = read_json_record(demos / "collection.json")
    if report is not None:
        files = report.get("files") or []
        if len(files) == options.episodes and all((demos / name).exists() for name in files):
            noun = "demonstration" if options.episodes == 1 else "demonstrations"
            print(f"[collect] keeping the {options.episodes} {noun} in {demos}")
            return report
    return collect(
        demos, options.episodes, setup="standard", needle="demo", contact=options.contact
    ).as_dict()


def methods(options: PipelineOptions) -> list[str]:
    """The methods trained and evaluated (``--all-methods`` adds the paper's baselines)."""
    when = {"always", "all_methods"} if options.all_methods else {"always"}
    return [m.name for m in METHODS if m.reproduce in when]


def trained_methods(options: PipelineOptions) -> list[str]:
    """The methods the train stage trains (``--all-methods`` adds Table II's CNN run)."""
    when = {"always", "all_methods", "table_ii"} if options.all_methods else {"always"}
    return [m.name for m in METHODS if m.reproduce in when]


def training_order(options: PipelineOptions) -> list[str]:
    """``trained_methods``, the slowest first, so that the last trainings side by side to
    finish are short."""
    return sorted(trained_methods(options), key=lambda m: -registered(m).train_slowness)


def method_config(method: str, preset_name: str, overrides: tuple[str, ...] = ()) -> PolicyConfig:
    """The registered method's config in the preset, then ``overrides`` (``--set KEY=VALUE``)."""
    return parse_overrides(registered(method).config(preset_name), list(overrides))


def _train_job(job: tuple[str, PolicyConfig, Path, int, int, int]) -> dict[str, object]:
    import torch

    from microhook.train.trainer import train

    method, config, out, val_episodes, threads, position = job
    torch.set_num_threads(threads)
    run = out / "runs" / method
    resume = (run / "last").exists()
    result = train(
        config, out / "demos", run, resume=resume, val_episodes=val_episodes, bar_position=position
    )
    return {
        "run": str(run.relative_to(out)),
        "feature_seconds": result.feature_seconds,
        "train_seconds": result.train_seconds,
        "final": result.final,
    }


def _stage_train(out: Path, options: PipelineOptions) -> dict[str, object]:
    """Train every method; with several, every config's frozen features are cached first
    (shared entries are computed once), then the trainings run side by side, one
    single-threaded process per core (a small model does not scale to two threads)."""
    from microhook.train.trainer import prepare_features

    trained = training_order(options)
    configs = {}
    for method in trained:
        config = method_config(method, options.preset, options.policy_overrides)
        configs[method] = (
            config if options.epochs is None else config.replace(epochs=options.epochs)
        )
    cpus = len(os.sched_getaffinity(0))
    workers = min(cpus, len(trained))
    if workers == 1:
        return {
            m: _train_job((m, c, out, options.val_episodes, cpus, 0)) for m, c in configs.items()
        }
    # Every config's features, computed once: a config whose entries are already cached
    # (another method on the same backbone) only hashes the episodes.
    feature_seconds = {
        m: prepare_features(c, out / "demos", val_episodes=options.val_episodes)
        for m, c in configs.items()
    }
    jobs = [
        (m, c, out, options.val_episodes, max(1, cpus // workers), i % workers)
        for i, (m, c) in enumerate(configs.items())
    ]
    with worker_pool(workers) as pool:
        results = pool.map(_train_job, jobs, chunksize=1)
    summary: dict[str, object] = dict(zip(configs, results, strict=True))
    summary["prepare_feature_seconds"] = feature_seconds
    summary["parallel_trainings"] = workers
    return summary


def round_run(method: str, r: int) -> str:
    """The run name of ``method`` after ``r`` correction rounds (0: its training)."""
    return method if r == 0 else f"{method}_round{r}"


def correction_runs(method: str, options: PipelineOptions) -> list[str]:
    """The run names of ``method``'s correction rounds (empty without ``--corrections``)."""
    return [round_run(method, r) for r in range(1, options.corrections + 1)]


def policy_run(out: Path, method: str, options: PipelineOptions) -> Path:
    """The run evaluated for ``method``: its last correction round, or its training."""
    return out / "runs" / round_run(method, options.corrections)


def _link_episodes(paths: list[Path], data: Path) -> None:
    """Fill ``data`` with hard links (copies where links fail) to the episode files."""
    data.mkdir(parents=True)
    for path in paths:
        try:
            os.link(path, data / path.name)
        except OSError:
            shutil.copy2(path, data / path.name)


def _correction_round(
    out: Path, method: str, r: int, options: PipelineOptions
) -> dict[str, object]:
    """Round ``r`` for ``method``: corrections of the previous policy, then fine-tuning.
    Kept when its record says it was made from the previous policy's current weights."""
    from microhook.demo.corrections import (
        CORRECTION_SEED_BASE,
        InterventionConfig,
        collect_corrections,
    )
    from microhook.policy.inference import Policy
    from microhook.train.trainer import train

    previous = out / "runs" / round_run(method, r - 1)
    data = out / "data" / round_run(method, r)
    run = out / "runs" / round_run(method, r)
    first_seed = CORRECTION_SEED_BASE + 1000 * (r - 1)
    record_path = data / "round.json"
    record = {
        "policy": str(previous.relative_to(out)),
        "controller": _controller_id(ControllerSpec("policy", str(previous))),
        "first_seed": first_seed,
        "rollouts": options.correction_rollouts,
        "max_cycles": options.max_cycles,
    }
    if read_json_record(record_path) != record:
        # Corrections of other weights (or a round cut off half-way): made again, and
        # the fine-tuning on them too.
        shutil.rmtree(data, ignore_errors=True)
        shutil.rmtree(run, ignore_errors=True)
        # The demonstrations and every earlier round's corrections (round r-1 has them).
        episodes = sorted((out / "demos").glob("episode_*.h5"))
        if r > 1:
            episodes += sorted((out / "data" / round_run(method, r - 1)).glob("correction_*.h5"))
        _link_episodes(episodes, data)
        collect_corrections(
            Policy.load,
            previous,
            data,
            options.correction_rollouts,
            first_seed=first_seed,
            config=InterventionConfig(max_cycles=options.max_cycles),
        )
        write_json_atomic(record_path, record)
    report = read_json_record(data / f"corrections_seed{first_seed}.json") or {}
    config = method_config(method, options.preset, options.policy_overrides).replace(
        epochs=options.correction_epochs
    )
    result = train(
        config,
        data,
        run,
        resume=(run / "last").exists(),
        val_episodes=options.val_episodes,
        init_from=previous,
    )
    return {
        "run": str(run.relative_to(out)),
        "data": str(data.relative_to(out)),
        "corrections_saved": report.get("saved"),
        "triggers": report.get("triggers"),
        "corrections_seconds": report.get("wall_time_s"),
        "train_seconds": result.train_seconds,
        "final": result.final,
    }


def _stage_correct(out: Path, options: PipelineOptions) -> dict[str, object]:
    return {
        method: [
            _correction_round(out, method, r, options) for r in range(1, options.corrections + 1)
        ]
        for method in methods(options)
    }


def _controller_id(spec: ControllerSpec) -> str:
    """What saved rollouts were made with: the checkpoint's weights, or the expert."""
    if spec.kind == "expert":
        # The operator is seeded by each scene: rollouts saved before that are made again.
        config = json.dumps(dataclasses.asdict(spec.expert or ExpertConfig()))
        return "scripted expert, seeded by the scene " + config
    from microhook.policy.backbones.base import file_sha256

    return "sha256:" + file_sha256(Path(spec.run) / spec.checkpoint / "model.safetensors")


def _stage_evaluate(out: Path, options: PipelineOptions) -> dict[str, object]:
    """Every method (and the expert) on every protocol, reusing saved rollouts whose
    record matches. Locally one evaluation after another; with ``--ray`` every pending
    one at once on the cluster, each saved as soon as its last rollout is back. With
    ``--extended`` the paper protocol's rollouts are taken from the extended protocol's,
    which hold them (``sim.protocols.protocol_rows``), rather than run twice."""
    from microhook.evaluate.rollout import RolloutConfig
    from microhook.evaluate.runner import evaluate, protocol_jobs, summarise
    from microhook.sim.protocols import protocol_rows

    protocols = ["paper", "extended"] if options.extended else ["paper"]
    results_dir = out / "results"
    results_dir.mkdir(exist_ok=True)
    config = RolloutConfig(max_cycles=options.max_cycles, contact=options.contact)
    summary: dict[str, object] = {}
    # Wall time of the rollouts evaluated in this run (saved ones are not timed again);
    # on Ray, from the sweep's start until the entry's last rollout is back.
    seconds: dict[str, float] = {}
    specs = {
        m: ControllerSpec("policy", str(policy_run(out, m, options))) for m in methods(options)
    }
    specs["expert"] = ControllerSpec("expert")
    pending: dict[str, tuple[ControllerSpec, list[tuple[str, int]]]] = {}
    within_extended: list[str] = []  # paper entries taken from the extended rollouts
    sources: dict[str, dict[str, object]] = {}
    tables: dict[str, object] = {}
    for protocol in protocols:
        for name, spec in specs.items():
            entry = f"{name}/{protocol}"
            path = results_dir / f"{name}_{protocol}.json"
            record = path.with_suffix(".source.json")
            sources[entry] = {
                "controller": _controller_id(spec),
                "rollouts_per_setup": options.rollouts_per_setup,
                "max_cycles": options.max_cycles,
            }
            saved = read_json_record(record)
            if path.exists() and saved is None:
                print(f"[evaluate] {path}: no source record (an older version); reused")
            if path.exists() and saved in (None, sources[entry]):
                tables[entry] = summarise(json.loads(path.read_text()))
            elif protocol == "paper" and "extended" in protocols:
                within_extended.append(entry)
            else:
                pending[entry] = (spec, protocol_jobs(protocol, options.rollouts_per_setup))
            summary[entry] = None  # keeps the methods' order

    def save(entry: str, rollouts: list[dict[str, object]], started: float | None) -> None:
        name, protocol = entry.split("/")
        path = results_dir / f"{name}_{protocol}.json"
        write_json_atomic(path, rollouts)
        write_json_atomic(path.with_suffix(".source.json"), sources[entry])
        tables[entry] = summarise(rollouts)
        if started is None:
            print(f"[evaluate] {name} {protocol}: taken from its extended rollouts")
            return
        seconds[entry] = time.perf_counter() - started
        print(f"[evaluate] {name} {protocol}: {seconds[entry]:.0f} s")

    if options.ray is not None and pending:
        from microhook.evaluate.cluster import evaluate_sweep

        sweep_start = time.perf_counter()
        evaluate_sweep(
            pending, options.ray, config, on_done=lambda entry, rows: save(entry, rows, sweep_start)
        )
    for entry, (spec, jobs) in pending.items():
        if entry not in tables:
            started = time.perf_counter()
            save(entry, evaluate(spec, entry.split("/")[1], config, jobs=jobs), started)
    for entry in within_extended:
        name = entry.split("/")[0]
        extended = json.loads((results_dir / f"{name}_extended.json").read_text())
        save(entry, protocol_rows(extended, "paper", options.rollouts_per_setup), None)
    summary.update(tables)
    summary["seconds"] = seconds
    return summary


def _stage_report(out: Path, options: PipelineOptions) -> dict[str, object]:
    from microhook.evaluate.report import write_report  # matplotlib: only when reporting

    trained = trained_methods(options)
    trained += [run for m in methods(options) for run in correction_runs(m, options)]
    evaluated = {m: policy_run(out, m, options) for m in methods(options)}
    return write_report(
        out, methods(options), options.report(), trained=trained, evaluated=evaluated
    )


STAGES: dict[str, Callable[[Path, PipelineOptions], dict[str, object]]] = {
    "preview": _stage_preview,
    "collect": _stage_collect,
    "train": _stage_train,
    "correct": _stage_correct,
    "evaluate": _stage_evaluate,
    "report": _stage_report,
}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("reproduce", help="the main job: run every stage, resumably")
    parser.add_argument("--out", type=Path, default=Path("out"), help="output directory")
    parser.add_argument("--episodes", type=int, default=65, help="demonstrations to collect")
    parser.add_argument("--seed", type=int, default=0, help="seed of the preview scene")
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="policy preset")
    parser.add_argument(
        "--all-methods", action="store_true", help="also the four baselines and Table II"
    )
    parser.add_argument("--extended", action="store_true", help="also 50 rollouts per setup")
    add_contact_argument(parser)
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="evaluate on this Ray cluster, every method at once ('auto': the one running "
        "on this machine; HOST:PORT; ray://HOST:PORT); default: local worker processes",
    )
    variant = parser.add_argument_group("expert corrections (a variant, not the paper's protocol)")
    variant.add_argument(
        "--corrections", type=int, default=0, help="rounds of `microhook correct` per method"
    )
    variant.add_argument(
        "--correction-rollouts", type=int, default=40, help="corrected rollouts per round"
    )
    variant.add_argument(
        "--correction-epochs", type=int, default=15, help="fine-tuning epochs per round"
    )
    smoke = parser.add_argument_group("smoke runs (smaller than the paper; for tests)")
    smoke.add_argument("--epochs", type=int, help="override the preset's epochs")
    smoke.add_argument("--val-episodes", type=int, default=5, help="held-out episodes")
    smoke.add_argument("--rollouts-per-setup", type=int, help="cap the rollouts of a setup")
    smoke.add_argument("--max-cycles", type=int, help="cap the rollout length (cycles)")
    smoke.add_argument(
        "--table-two-frames",
        type=int,
        default=TABLE_TWO_FRAMES,
        help="clear-tip frames each Table II row averages",
    )
    add_override_argument(
        smoke, "change every method's policy config (e.g. input_size=112), after the preset's"
    )
    parser.add_argument(
        "--stages", nargs="+", choices=list(STAGES), default=list(STAGES), help="stages to run"
    )
    parser.add_argument("--redo", nargs="*", default=[], choices=list(STAGES), help="rerun these")
    parser.set_defaults(func=_reproduce)


def stage_scope(name: str, options: PipelineOptions) -> dict[str, object]:
    """What a stage's outputs depend on; a marker with another scope is not honoured."""
    scope = _stage_scope(name, options)
    if options.policy_overrides and name in ("train", "correct", "evaluate", "report"):
        # Only when given, so that the markers of runs without overrides stay valid.
        scope["overrides"] = list(options.policy_overrides)
    if options.contact is not None and name != "preview":
        scope["contact"] = options.contact
    if name == "report" and options.table_two_frames != TABLE_TWO_FRAMES:
        scope["table_two_frames"] = options.table_two_frames
    return scope


def _stage_scope(name: str, options: PipelineOptions) -> dict[str, object]:
    if name == "preview":
        return {"seed": options.seed}
    if name == "collect":
        return {"episodes": options.episodes}
    if name == "train":
        return {
            "preset": options.preset,
            "methods": trained_methods(options),
            "epochs": options.epochs,
            "val_episodes": options.val_episodes,
        }
    corrections = {
        "rounds": options.corrections,
        "rollouts": options.correction_rollouts,
        "epochs": options.correction_epochs,
    }
    if name == "correct":
        return {
            "preset": options.preset,
            "methods": methods(options),
            "corrections": corrections,
            "max_cycles": options.max_cycles,
            "val_episodes": options.val_episodes,
        }
    return {
        "preset": options.preset,
        "methods": methods(options),
        "corrections": corrections,
        "extended": options.extended,
        "rollouts_per_setup": options.rollouts_per_setup,
        "max_cycles": options.max_cycles,
    }


def _reproduce(args: argparse.Namespace) -> int:
    return run(PipelineOptions.from_namespace(args))


def run(options: PipelineOptions) -> int:
    """Run ``options.stages`` (all by default) in order, each skipped when its marker
    (``out/stages/<stage>.done``) records the same scope, unless in ``options.redo``."""
    out = options.out
    marks = out / "stages"
    marks.mkdir(parents=True, exist_ok=True)
    for name in options.stages or STAGES:
        done = marks / f"{name}.done"
        scope = stage_scope(name, options)
        before = read_json_record(done)
        if before is not None and name not in options.redo:
            if before.get("scope") == scope:
                print(f"[{name}] already done ({done})")
                continue
            print(f"[{name}] done before for another scope; running it for {scope}")
        print(f"[{name}] running")
        start = time.perf_counter()
        result = STAGES[name](out, options)
        result["wall_time_s"] = time.perf_counter() - start
        result["scope"] = scope
        # An earlier run's finished work is kept (not with --redo), so its time counts too.
        if before is not None and name not in options.redo:
            earlier = before.get("total_wall_time_s", before.get("wall_time_s", 0.0))
            result["total_wall_time_s"] = earlier + result["wall_time_s"]
            result["runs"] = before.get("runs", 1) + 1
        else:
            result["total_wall_time_s"] = result["wall_time_s"]
            result["runs"] = 1
        write_json_atomic(done, result)
        print(f"[{name}] done in {result['wall_time_s']:.0f} s")
    return 0
