"""The report stage: measured tables and figures from the runs and rollout results of a
``microhook reproduce`` directory, written as ``report.md``, ``results.json``, PNGs and
the web page ``report.html`` (Table I and every rollout: ``report_html``).

Table II (attention recall and focality) uses frames from closed-loop MicroHookACT
rollouts on which the tip is clear (inside the depth of field), the simulator's boxes of
the tip and the loop as ground truth, and the attention map thresholded at 0.5 after
bilinear upsampling to the ROI.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from microhook.control import Controller
from microhook.data.episode import episode_paths, read_episode
from microhook.devices import resolve_device
from microhook.evaluate.figures import (
    PAPER_TABLE_II,
    aligned_endpoints_figure,
    comparison_markdown,
    comparisons,
    rollout_figure,
    table_one_markdown,
    table_two_markdown,
    trajectories_figure,
)
from microhook.evaluate.metrics import TABLE_TWO_FRAMES, attention_recall_focality, box_mask
from microhook.evaluate.report_html import Evaluation, write_html_report
from microhook.evaluate.rollout import RolloutConfig, rollout
from microhook.evaluate.runner import ControllerSpec, summarise
from microhook.files import read_json_record, write_json_atomic, write_text_atomic
from microhook.policy.methods import registered
from microhook.sim.config import load_setup
from microhook.sim.optics import depth_of_field_um


def attention_metrics(
    controller: Controller,
    frames: int = TABLE_TWO_FRAMES,
    first_seed: int = 200_000,
    max_cycles: int | None = None,
    setup: str = "standard",
) -> dict[str, Any]:
    """Mean recall/focality of ``controller``'s attention (its calls' ``attention``) over
    ``frames`` clear-tip frames of closed-loop rollouts (at most 40 rollouts, and no more
    than ``frames``, of at most ``max_cycles`` cycles) on ``setup`` (Table II: the
    Standard one; another shows what a domain shift does to the attention)."""
    half_dof = depth_of_field_um(load_setup(setup).optics) / 2.0
    recalls, focalities = [], []
    seed = first_seed
    config = RolloutConfig(max_cycles=max_cycles)
    while len(recalls) < frames and seed < first_seed + min(40, frames):
        result = rollout(controller, setup, seed, config, record_calls=True)
        clear = [i for i, info in enumerate(result.infos) if abs(info["tip_defocus_um"]) < half_dof]
        # Spread the chosen frames over the clear part of the rollout.
        for i in clear[:: max(1, len(clear) // 10)]:
            call, info = result.calls[i], result.infos[i]
            size = 384
            attention = cv2.resize(call.attention, (size, size), interpolation=cv2.INTER_LINEAR)
            truth = box_mask((size, size), [info["tip_box"], info["loop_box"]])
            recall, focality = attention_recall_focality(attention, truth)
            recalls.append(recall)
            focalities.append(focality)
            if len(recalls) == frames:
                break
        seed += 1
    if not recalls:
        return {"recall": None, "focality": None, "frames": 0}
    return {
        "recall": float(np.mean(recalls)),
        "focality": float(np.mean(focalities)),
        "frames": len(recalls),
    }


@dataclass(frozen=True)
class ReportOptions:
    """What the report needs of the pipeline's options (``reproduce.PipelineOptions``)."""

    preset: str
    """Policy preset of the runs."""
    val_episodes: int
    """Held-out demonstrations (the last ones by name)."""
    max_cycles: int | None = None
    """Rollout length cap of the shown rollouts (None: the setup's)."""
    all_methods: bool = False
    """The baselines were run too (and Table II is measured)."""
    corrections: int = 0
    """Rounds of expert corrections per method."""
    table_two_frames: int = TABLE_TWO_FRAMES
    """Clear-tip frames each Table II row averages."""
    contact: str | None = None
    """The named contact the demonstrations and rollouts ran on (None: the setups')."""


def _best(run: Path) -> Controller:
    return ControllerSpec("policy", str(run), "best").build()


BACKBONE_TITLES = {
    "dinov2_vits14": "DINOv2 ViT-S/14",
    "dinov3_vitb16": "DINOv3 ViT-B/16",
    "efficientnet_lite0": "EfficientNet-Lite0",
    "resnet18": "ResNet-18",
}


def table_two_rows(
    preset_name: str,
    device: str,
    vit: dict[str, Any] | None,
    cnn: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Table II's rows: the measured ``vit`` (MicroHookACT on the preset's ViT) and
    ``cnn`` (on the preset's CNN), None where not trained, under their backbones' names,
    each beside the paper row of its kind (frozen or learnable), then the paper rows of
    backbones not run, with why. ``device`` is the type the trainings ran on (``cpu``,
    ``cuda``)."""
    configs = {
        "ViT": (registered("microhookact").config(preset_name), "DINOv3-ViT", "dinov3_vitb16", vit),
        "CNN": (
            registered("microhookact_cnn").config(preset_name),
            "ResNet-18",
            "resnet18",
            cnn,
        ),
    }
    rows: dict[str, Any] = {}
    covered = set()
    for role, (config, paper_name, paper_backbone, metrics) in configs.items():
        if metrics is None:
            continue
        kind = "learnable" if config.learnable_backbone else "frozen"
        name = f"{BACKBONE_TITLES[config.backbone]} ({kind}; the {preset_name} preset's {role})"
        rows[name] = {**metrics, "paper": PAPER_TABLE_II[f"{paper_name} ({kind})"]}
        if config.backbone == paper_backbone:
            covered.add(f"{paper_name} ({kind})")
    no_gpu = (
        "; training a backbone end to end needs a GPU, and this run had none"
        if device != "cuda"
        else ""
    )
    cnn_config = configs["CNN"][0]
    cnn_title = BACKBONE_TITLES[cnn_config.backbone]
    if cnn_config.learnable_backbone:
        learnable_cnn = f"not run: no run on the {preset_name} preset's CNN ({cnn_title})"
    else:
        learnable_cnn = (
            f"not run: the {preset_name} preset's CNN is {cnn_title}, frozen; the paper "
            "preset's is ResNet-18, learnable (backbone_weights=PATH)" + no_gpu
        )
    notes = {
        "ResNet-18 (learnable)": learnable_cnn,
        "DINOv3-ViT (learnable)": "not run: `microhook reproduce` trains the ViT frozen "
        "(`microhook train --set learnable_backbone=true` trains it end to end)" + no_gpu,
        "ResNet-18 (frozen)": "not run: no package ships ImageNet ResNet-18 weights (a "
        "local file: backbone=resnet18, backbone_weights=PATH)",
    }
    for name, note in notes.items():
        if name not in covered:
            rows[name] = {"paper": PAPER_TABLE_II[name], "note": note}
    return rows


def _table_two(out: Path, args: ReportOptions) -> dict[str, Any]:
    def measured(method: str) -> dict[str, Any] | None:
        run = out / "runs" / method
        if not run.exists():
            return None
        return attention_metrics(_best(run), args.table_two_frames, max_cycles=args.max_cycles)

    # The trainings ran where ``train``'s default device (auto) put them.
    device = resolve_device("auto").type
    return table_two_rows(
        args.preset, device, measured("microhookact"), measured("microhookact_cnn")
    )


def write_report(
    out: Path,
    methods: list[str],
    args: ReportOptions,
    trained: list[str] | None = None,
    evaluated: dict[str, Path] | None = None,
) -> dict[str, Any]:
    """Write report.md, results.json, the figures and report.html into ``out``; returns
    the summary.
    ``trained`` lists the runs of the training table (default: ``methods``);
    ``evaluated`` maps a method to the run its rollouts came from (default
    ``out/runs/<method>``)."""
    evaluated = evaluated or {}
    ours = evaluated.get("microhookact", out / "runs" / "microhookact")
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    results_dir = out / "results"
    tables: dict[str, Any] = {}
    rollouts: dict[str, list[dict[str, Any]]] = {}
    evaluations: list[Evaluation] = []
    for protocol in ("paper", "extended"):
        for name in [*methods, "expert"]:
            path = results_dir / f"{name}_{protocol}.json"
            if path.exists():
                rows = json.loads(path.read_text())
                tables[f"{name}/{protocol}"] = summarise(rows)
                evaluations.append(Evaluation(name, protocol, rows, str(path)))
                if protocol == "paper":
                    rollouts[name] = rows
    paper_tables = {m: tables[f"{m}/paper"] for m in [*methods, "expert"] if f"{m}/paper" in tables}
    extended = {
        m: tables[f"{m}/extended"] for m in [*methods, "expert"] if f"{m}/extended" in tables
    }
    compared = {"paper": comparisons(paper_tables), "extended": comparisons(extended)}

    trajectories_figure(rollouts, figures / "trajectories_C.png")
    demos = [read_episode(p, images=False) for p in episode_paths(out / "demos")]
    demo_paths = [ep.position_R @ ep.R_CR.T for ep in demos[: len(demos) - args.val_episodes]]
    endpoints = [np.asarray(r["positions_C"]) for r in rollouts.get("microhookact", [])]
    aligned_endpoints_figure(
        demo_paths, endpoints, figures / "aligned_endpoints.png", "MicroHookACT"
    )
    controller = ControllerSpec("policy", str(ours)).build()
    shown = rollout(
        controller,
        "standard",
        100_000,
        RolloutConfig(max_cycles=args.max_cycles),
        record_frames=True,
        record_calls=True,
    )
    rollout_figure(shown.frames, shown.calls, figures / "rollout_attention_progress.png")
    write_html_report(out, evaluations, "MicroHook reproduction: Table I and every rollout")

    table_two = _table_two(out, args) if args.all_methods else None
    rounds = args.corrections
    trained = trained or methods
    histories = {m: json.loads((out / "runs" / m / "history.json").read_text()) for m in trained}
    runs = {m: h[-1] for m, h in histories.items()}
    # Summed over epochs, so a training that was stopped and resumed still counts in full.
    train_seconds = {m: sum(e["epoch_seconds"] for e in h) for m, h in histories.items()}
    results = {
        "table_I_paper_protocol": paper_tables,
        "table_I_extended": extended,
        "comparisons_with_microhookact": compared,
        "table_II": table_two,
        "final_losses": runs,
        "training_seconds": train_seconds,
        "machine": {"platform": platform.platform(), "cpus": _cpus()},
        "evaluated_runs": {m: str(Path(p).relative_to(out)) for m, p in evaluated.items()},
        "correction_rounds": rounds,
    }
    write_json_atomic(out / "results.json", results)
    stages = {}
    # The report stage's own marker is written after this file, so its time is not known here.
    for p in sorted((out / "stages").glob("*.done")):
        if p.stem == "report":
            continue
        mark = read_json_record(p) or {}
        total = mark.get("total_wall_time_s", mark.get("wall_time_s"))
        stages[p.stem] = (total, mark.get("runs", 1))
    lines = [
        "# MicroHook reproduction report",
        "",
        f"Preset `{args.preset}`; every number below was measured by `microhook reproduce` "
        f"in the simulator (the evaluation needle, fixed seeds, the "
        f"`{args.contact or 'calibrated'}` contact, docs/simulator.md); the paper's rows are "
        "quoted for comparison only. The scripted expert is the demonstrator, evaluated as a "
        "reference with the same protocol.",
    ]
    if rounds:
        lines += [
            "",
            f"**Not the paper's protocol:** every learned method was fine-tuned on {rounds} "
            "round(s) of expert corrections of its own policy (`reproduce --corrections "
            f"{rounds}`, `microhook correct`, the same correction seeds for every method), "
            "and the last round's policy was evaluated. The paper trains on 60 "
            "demonstrations only. Table II reads the policies trained on the "
            "demonstrations alone.",
        ]
    lines += [
        "",
        "## Table I: success under the five setups (paper protocol: 10 + 4 x 5 rollouts)",
        "",
        table_one_markdown(paper_tables),
    ]
    if extended:
        lines += [
            "",
            "## Table I, extended protocol (50 per setup, Wilson 95 % intervals)",
            "",
            table_one_markdown(extended, intervals=True),
        ]
    for protocol, rows in compared.items():
        if rows:
            lines += [
                "",
                f"MicroHookACT against each method, overall ({protocol} protocol; "
                "a p under 0.05 says the difference is unlikely to be chance):",
                "",
                comparison_markdown(rows),
            ]
    for protocol, protocol_tables in (("paper", paper_tables), ("extended", extended)):
        if protocol_tables:
            lines += ["", f"Failure causes ({protocol} protocol):", ""]
            for name, table in protocol_tables.items():
                causes = sorted(table["overall"]["failures"].items(), key=lambda c: -c[1])
                listed = ", ".join(f"`{cause}` {count}" for cause, count in causes)
                lines.append(f"- {name}: {listed or 'none'}")
    if table_two is not None:
        lines += [
            "",
            "## Table II: object attention (recall / focality, threshold 0.5)",
            "",
            table_two_markdown(table_two),
        ]
    lines += [
        "",
        "## Training (final epoch)",
        "",
        "| method | train loss | val loss | epochs | training time (s, sum of epochs) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for m, h in runs.items():
        lines.append(
            f"| {m} | {h['train_loss']:.4f} | {h['val_loss']:.4f} | {h['epoch']} "
            f"| {train_seconds[m]:.0f} |"
        )
    if rounds:
        lines += [
            "",
            "## Expert corrections (`microhook correct`, one directory per round under `data/`)",
            "",
            "| round's data | policy corrected | rollouts | episodes saved | triggers | time (s) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for data in sorted((out / "data").glob("*_round*")):
            record = read_json_record(data / "round.json") or {}
            reports = sorted(data.glob("corrections_seed*.json"))
            report = (read_json_record(reports[0]) if reports else None) or {}
            lines.append(
                f"| {data.name} | {record.get('policy', '?')} | {report.get('rollouts', '?')} "
                f"| {report.get('saved', '?')} | {report.get('triggers', '?')} "
                f"| {report.get('wall_time_s', 0):.0f} |"
            )
    lines += [
        "",
        "## Figures",
        "",
        "- `figures/trajectories_C.png`: trajectories in {C} per method and setup (Fig. 3)",
        "- `figures/aligned_endpoints.png`: demonstrations and MicroHookACT rollouts, "
        "endpoints aligned (Fig. 3f)",
        "- `figures/rollout_attention_progress.png`: attention, ACGL features by PCA, "
        "progress and modulation weights over one Standard rollout (Fig. 6)",
        "- `report.html` (open it from disk): Table I with Wilson intervals beside the "
        "paper's, and every rollout with its last frame, trajectory plot and attention",
        "",
        "## Wall time per stage (s)",
        "",
        "Summed over every run of a stage (a stage rerun for a new scope keeps its "
        "finished work, so its first run's time is part of the cost). The report stage's "
        "own time is recorded in `stages/report.done`, written after this file.",
        "",
    ]
    lines += [
        f"- {name}: {seconds:.0f}" + (f" (over {runs} runs of the stage)" if runs > 1 else "")
        for name, (seconds, runs) in stages.items()
        if seconds
    ]
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
    return {"report": "report.md", "results": "results.json", "page": "report.html"}


def _cpus() -> int:
    import os

    return os.cpu_count() or 1
