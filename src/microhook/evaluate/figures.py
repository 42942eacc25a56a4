"""Tables and figures of the reproduction: Table I and II beside the paper's numbers,
Fig. 3 (trajectories in {C}), Fig. 3f (endpoints aligned) and Fig. 6 (attention, ACGL
features by PCA, progress and modulation weights over a rollout). Every number and
figure is computed from measured rollouts; the paper's numbers are only quoted beside.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from microhook.evaluate.metrics import fisher_exact_p
from microhook.files import atomic_path
from microhook.policy.methods import BY_NAME

SETUP_TITLES = {
    "standard": "Standard",
    "hard_position": "Hard Position",
    "new_background": "New Background",
    "new_angle": "New Angle",
    "new_fme": "New FME",
}
EXPERT_TITLE = "Scripted expert (reference)"
# Table II of the paper: (recall, focality) per backbone; Table I's rows are the methods'
# (policy.methods).
PAPER_TABLE_II = {
    "ResNet-18 (learnable)": (0.99, 0.21),
    "ResNet-18 (frozen)": (0.95, 0.21),
    "DINOv3-ViT (learnable)": (0.99, 0.02),
    "DINOv3-ViT (frozen)": (0.97, 0.35),
}


def title(name: str) -> str:
    """A result's name in tables and figures: its method's label (``policy.methods``),
    the expert's, or the name itself (a run of no registered method)."""
    if name == "expert":
        return EXPERT_TITLE
    return BY_NAME[name].label if name in BY_NAME else name


def table_one_rows(
    tables: dict[str, dict[str, Any]], intervals: bool = False, paper: bool = True
) -> list[dict[str, Any]]:
    """Table I's rows: per method its measured row (cells "successes/rollouts", with the
    Wilson 95 % interval when ``intervals``) and, when ``paper`` and the paper has the
    method, the paper's row beneath it. Each row: ``label``, ``kind`` ("measured" or
    "paper"), ``cells`` (the setups of ``SETUP_TITLES``, then overall) and ``time``."""
    rows = []
    for method, table in tables.items():
        cells = []
        for s in [*SETUP_TITLES, "overall"]:
            row = table.get(s)
            if row is None:
                cells.append("–")
                continue
            cell = f"{row['successes']}/{row['rollouts']}"
            if intervals:
                low, high = row["wilson95"]
                cell += f" [{low:.2f}, {high:.2f}]"
            cells.append(cell)
        time = table["overall"]["mean_time_s"]
        label = title(method)
        rows.append(
            {
                "label": f"{label} (measured)",
                "kind": "measured",
                "cells": cells,
                "time": f"{time:.1f}" if time is not None else "–",
            }
        )
        quoted = BY_NAME[method].paper_row if method in BY_NAME else None
        if quoted is not None and paper:
            counts = [10, 5, 5, 5, 5]
            cells = [f"{w}/{n}" for w, n in zip(quoted.successes, counts, strict=True)]
            cells.append(f"{quoted.overall}/30")
            rows.append(
                {
                    "label": f"{label} (paper)",
                    "kind": "paper",
                    "cells": cells,
                    "time": str(quoted.time_s),
                }
            )
    return rows


def table_one_markdown(tables: dict[str, dict[str, Any]], intervals: bool = False) -> str:
    """Measured Table I (one row per method) with the paper's row beneath each (not with
    ``intervals``: the paper's 30 rollouts beside the extended protocol's 250)."""
    head = "| Method | " + " | ".join(SETUP_TITLES.values()) + " | Overall | Time (s) |"
    lines = [head, "|" + " --- |" * (len(SETUP_TITLES) + 3)]
    for row in table_one_rows(tables, intervals, paper=not intervals):
        lines.append(f"| {row['label']} | " + " | ".join(row["cells"]) + f" | {row['time']} |")
    return "\n".join(lines)


def comparisons(
    tables: dict[str, dict[str, Any]], reference: str = "microhookact"
) -> dict[str, dict[str, Any]]:
    """Each other method's overall success against ``reference``'s: the counts and the
    two-sided p of Fisher's exact test (is the difference more than chance?)."""
    if reference not in tables:
        return {}
    ref = tables[reference]["overall"]
    rows = {}
    for method, table in tables.items():
        if method == reference:
            continue
        row = table["overall"]
        rows[method] = {
            "successes": row["successes"],
            "rollouts": row["rollouts"],
            "reference_successes": ref["successes"],
            "reference_rollouts": ref["rollouts"],
            "fisher_p": fisher_exact_p(
                ref["successes"], ref["rollouts"], row["successes"], row["rollouts"]
            ),
        }
    return rows


def comparison_markdown(rows: dict[str, dict[str, Any]], reference: str = "microhookact") -> str:
    """The rows of ``comparisons`` as a table: who is ahead, by how much, and the p."""
    ours = title(reference)
    lines = [
        f"| Method | Overall | {ours} | {ours} minus method (points) | Fisher p (two-sided) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for method, row in rows.items():
        rate = row["successes"] / row["rollouts"]
        ref_rate = row["reference_successes"] / row["reference_rollouts"]
        lines.append(
            f"| {title(method)} | {row['successes']}/{row['rollouts']} "
            f"| {row['reference_successes']}/{row['reference_rollouts']} "
            f"| {100 * (ref_rate - rate):+.1f} | {row['fisher_p']:.3g} |"
        )
    return "\n".join(lines)


def table_two_markdown(rows: dict[str, Any]) -> str:
    """Measured attention recall/focality, or the reason a row has none: not run (its
    note says why), or run without a clear-tip frame (the tip never came into focus)."""
    lines = [
        "| Backbone | Recall | Focality | Frames | Paper row |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, row in rows.items():
        paper = row.get("paper")
        paper_cell = f"{paper[0]:.2f} / {paper[1]:.2f}" if paper else "–"
        if "frames" not in row:
            lines.append(f"| {name} | not run | not run | – | {paper_cell} |")
        elif row["frames"] == 0:
            lines.append(f"| {name} | no clear-tip frame | – | 0 | {paper_cell} |")
        else:
            measured = f"{row['recall']:.2f} | {row['focality']:.2f} | {row['frames']}"
            lines.append(f"| {name} | {measured} | {paper_cell} |")
    notes = [f"- {name}: {row['note']}" for name, row in rows.items() if row.get("note")]
    return "\n".join(lines + (["", *notes] if notes else []))


def _save(fig: plt.Figure, path: Path) -> None:
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)


def trajectories_figure(results: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Fig. 3(a-e): each method's trajectories in {C} (X-Z and Y-Z), per setup."""
    methods = list(results)
    setups = list(SETUP_TITLES)
    fig, axes = plt.subplots(
        len(methods), len(setups), figsize=(3.2 * len(setups), 2.8 * len(methods)), squeeze=False
    )
    for i, method in enumerate(methods):
        for j, setup in enumerate(setups):
            ax = axes[i, j]
            for r in results[method]:
                if r["setup"] != setup:
                    continue
                p = np.asarray(r["positions_C"])
                rel = p - p[0]
                color = "tab:green" if r["success"] else "tab:red"
                ax.plot(rel[:, 0], rel[:, 2], color=color, lw=0.8, alpha=0.8)
                ax.plot(rel[:, 1], rel[:, 2], color=color, lw=0.8, alpha=0.35, ls="--")
            ax.invert_yaxis()
            ax.set_title(f"{title(method)}\n{SETUP_TITLES[setup]}", fontsize=8)
            ax.tick_params(labelsize=6)
            if j == 0:
                ax.set_ylabel("C-Z from start (um)", fontsize=7)
    fig.suptitle(
        "Trajectories in {C} from the start (solid: X, dashed: Y; green success, red failure)",
        fontsize=9,
    )
    _save(fig, path)


def aligned_endpoints_figure(
    demos: list[np.ndarray], evaluations: list[np.ndarray], path: Path, label: str
) -> None:
    """Fig. 3f: demonstration and evaluation trajectories in {C}, endpoints aligned."""
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    for p in demos:
        rel = p - p[-1]
        ax.plot(rel[:, 0], rel[:, 1], rel[:, 2], color="tab:blue", lw=0.6, alpha=0.5)
    for p in evaluations:
        rel = p - p[-1]
        ax.plot(rel[:, 0], rel[:, 1], rel[:, 2], color="tab:orange", lw=0.6, alpha=0.7)
    ax.invert_zaxis()
    ax.set_xlabel("C-X (um)")
    ax.set_ylabel("C-Y (um)")
    ax.set_zlabel("C-Z (um)")
    ax.set_title(
        f"{len(demos)} demonstrations (blue), {len(evaluations)} {label} rollouts (orange)",
        fontsize=8,
    )
    _save(fig, path)


def _pca_rgb(tokens: list[np.ndarray]) -> list[np.ndarray]:
    """One PCA (3 components) fitted over all tokens, each set mapped to RGB in [0, 1]."""
    stacked = np.concatenate(tokens)
    centred = stacked - stacked.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    projected = centred @ vt[:3].T
    low, high = projected.min(axis=0), projected.max(axis=0)
    scaled = (projected - low) / np.maximum(high - low, 1e-9)
    out, start = [], 0
    for t in tokens:
        out.append(scaled[start : start + len(t)])
        start += len(t)
    return out


def rollout_figure(
    frames: list[np.ndarray], calls: list[Any], path: Path, columns: int = 6
) -> None:
    """Fig. 6: frames with object attention, ACGL features by PCA, progress and weights."""
    idx = np.linspace(0, len(calls) - 1, columns).round().astype(int)
    fig = plt.figure(figsize=(2.2 * columns, 8.6))
    grid = fig.add_gridspec(5, columns, height_ratios=[1, 1, 1, 1, 1.1])
    globals_ = [calls[i].global_tokens for i in idx]
    locals_ = [calls[i].local_tokens for i in idx]
    rgb = _pca_rgb(globals_ + locals_)
    g_side = round(len(globals_[0]) ** 0.5)
    l_side = round(len(locals_[0]) ** 0.5)
    for col, i in enumerate(idx):
        frame = frames[min(2 * i, len(frames) - 1)]
        ax = fig.add_subplot(grid[0, col])
        ax.imshow(frame)
        ax.set_title(f"call {i}", fontsize=7)
        ax.axis("off")
        ax = fig.add_subplot(grid[1, col])
        ax.imshow(frame)
        att = calls[i].attention
        ax.imshow(
            att,
            extent=(0, frame.shape[1], frame.shape[0], 0),
            cmap="inferno",
            alpha=0.6,
            vmin=0,
            vmax=1,
        )
        ax.axis("off")
        ax = fig.add_subplot(grid[2, col])
        ax.imshow(rgb[col].reshape(g_side, g_side, 3))
        ax.axis("off")
        ax = fig.add_subplot(grid[3, col])
        ax.imshow(rgb[len(idx) + col].reshape(l_side, l_side, 3))
        ax.axis("off")
    fig.text(0.01, 0.86, "frame", rotation=90, fontsize=8)
    fig.text(0.01, 0.66, "attention", rotation=90, fontsize=8)
    fig.text(0.01, 0.48, "F_GC (PCA)", rotation=90, fontsize=8)
    fig.text(0.01, 0.30, "F_LF (PCA)", rotation=90, fontsize=8)
    ax = fig.add_subplot(grid[4, :])
    progress = [c.progress for c in calls]
    ax.plot(progress, label="predicted progress p", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot([c.w_global for c in calls], label="w_G", color="tab:orange")
    ax2.plot([c.w_local for c in calls], label="w_L", color="tab:green")
    ax2.set_ylim(-0.05, 1.05)
    ax.scatter(idx, [progress[i] for i in idx], marker="v", color="k", zorder=3)
    ax.set_xlabel("policy call (every 2 cycles)")
    ax.set_ylabel("p")
    ax.legend(loc="upper left", fontsize=7)
    ax2.legend(loc="lower right", fontsize=7)
    _save(fig, path)
