"""The evaluation report as a web page: ``report.html`` and its folder ``report_files/``,
written beside the rollouts by ``microhook evaluate`` (one method) and ``microhook
reproduce`` (its whole Table I).

The page is self-contained and opens from disk: no server, nothing fetched from the
network, a little vanilla JavaScript inline. It shows Table I with Wilson 95 % intervals
and the paper's numbers beside them (``figures.table_one_rows``), then one row per
rollout (setup, seed, outcome and cause, cycles, time, the cycles of the switch to
threading and of the first rim contact, a lazily loaded thumbnail of the last frame),
with filters and sorting by any column. Each rollout opens on demand: its video (when
the rollouts were run with ``--video``), a plot of its trajectory against the loop in
{C} and, for a policy with object attention, the attention over the frame at a few
calls. Plots and stills are written here, at report time, from what ``rollouts.json``
keeps (``runner.rollout_row``); rows of older files without those fields show less.
"""

from __future__ import annotations

import base64
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import jinja2
import numpy as np

from microhook.evaluate.figures import SETUP_TITLES, plt, table_one_rows, title
from microhook.evaluate.runner import summarise
from microhook.evaluate.video import decode_jpeg_base64
from microhook.files import atomic_directory, atomic_path, write_bytes_atomic, write_text_atomic

FILES = "report_files"
"""The page's folder of thumbnails, plots and stills, beside ``report.html``."""
REQUIRED = {
    "setup": str,
    "seed": int,
    "outcome": str,
    "success": bool,
    "cycles": int,
    "time_s": (int, float),
    "positions_C": list,
}
"""Fields every rollout row must have (``rollouts.json`` of any version)."""
PLOT_DPI = 100
"""Resolution of the trajectory plots: readable at the page's width, small on disk."""


@dataclass(frozen=True)
class Evaluation:
    """One method's rollouts on one protocol, as the page shows them."""

    method: str
    """The method's name (a registered method, ``policy.methods``, gets its label and the
    paper's row; ``figures.title``)."""
    protocol: str
    rows: list[dict[str, Any]]
    """The rows of ``rollouts.json``."""
    source: str
    """Where the rows were read from, for error messages."""
    videos: str | None = None
    """Folder of the rows' videos, relative to the page (None: no videos)."""


def _check_row(row: Any, where: str) -> None:
    if not isinstance(row, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(row).__name__}")
    for name, kind in REQUIRED.items():
        if name not in row:
            raise ValueError(f"{where}: field '{name}' is missing")
        value = row[name]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ValueError(
                f"{where}: field '{name}': expected {getattr(kind, '__name__', 'a number')}, "
                f"got {value!r:.40}"
            )
    for name in ("positions_C", "loop_C"):
        if name in row:
            p = np.asarray(row[name], dtype=float)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) < 1 or not np.isfinite(p).all():
                raise ValueError(
                    f"{where}: field '{name}': expected finite (T+1, 3) um, got shape {p.shape}"
                )
    for name in ("threading_cycle", "rim_contact_cycle"):
        value = row.get(name)
        if value is not None and (not isinstance(value, int) or not 0 <= value <= row["cycles"]):
            raise ValueError(
                f"{where}: field '{name}': expected null or a cycle 0..{row['cycles']}, "
                f"got {value!r}"
            )


def _trajectory_plot(fig: Any, row: dict[str, Any], path: Path) -> None:
    """The tip against the loop in {C}: C-X/C-Y (as the camera sees them, C-Y down) and
    C-Z over time, with the first rim contact and the switch to threading marked."""
    tip = np.asarray(row["positions_C"], dtype=float)
    loop = np.asarray(row["loop_C"], dtype=float) if "loop_C" in row else None
    period = row["time_s"] / max(row["cycles"], 1)
    t = np.arange(len(tip)) * period
    fig.clf()
    plane, depth = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.6]})
    fig.subplots_adjust(left=0.08, right=0.99, bottom=0.16, top=0.9, wspace=0.22)
    plane.plot(tip[:, 0], tip[:, 1], color="tab:blue", lw=1, label="tip")
    plane.plot(*tip[0, :2], "o", color="tab:blue", ms=4)
    depth.plot(t, tip[:, 2], color="tab:blue", lw=1, label="tip")
    if loop is not None:
        plane.plot(loop[:, 0], loop[:, 1], color="tab:orange", lw=1, label="loop centre")
        plane.add_patch(plt.Circle(loop[0, :2], 25.0, fill=False, color="tab:orange", lw=0.8))
        depth.plot(t[: len(loop)], loop[:, 2], color="tab:orange", lw=1, label="loop centre")
    marks = (
        ("rim_contact_cycle", "tab:red", "first rim contact"),
        ("threading_cycle", "k", "threading"),
    )
    for name, color, label in marks:
        cycle = row.get(name)
        if cycle is None or cycle >= len(tip):
            continue
        plane.plot(*tip[cycle, :2], "x", color=color, ms=7, mew=1.5)
        depth.axvline(
            cycle * period, color=color, ls="--", lw=0.9, label=f"{label} (cycle {cycle})"
        )
    plane.set_aspect("equal", adjustable="datalim")
    plane.invert_yaxis()
    plane.set_xlabel("C-X (um)", fontsize=7)
    plane.set_ylabel("C-Y (um)", fontsize=7)
    plane.set_title("image plane", fontsize=8)
    depth.invert_yaxis()
    depth.set_xlabel("time (s)", fontsize=7)
    depth.set_ylabel("C-Z, deeper down (um)", fontsize=7)
    depth.set_title("depth over time", fontsize=8)
    # Fixed places: "best" legends and tight boxes cost a draw each, 250 times.
    depth.legend(fontsize=6, loc="upper right")
    for ax in (plane, depth):
        ax.tick_params(labelsize=6)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=PLOT_DPI)


def _attention_still(row: dict[str, Any], where: str) -> bytes:
    """The attention snapshots side by side, each map over its frame (JPEG)."""
    panels = []
    for i, shot in enumerate(row["attention"]):
        frame = decode_jpeg_base64(shot["frame_jpeg"], f"{where}: field 'attention'[{i}]")
        attention = np.asarray(shot["map"], dtype=np.float32)
        if attention.ndim != 2 or not np.isfinite(attention).all():
            raise ValueError(
                f"{where}: field 'attention'[{i}].map: expected a finite 2-D map, "
                f"got shape {attention.shape}"
            )
        h, w = frame.shape[:2]
        up = cv2.resize(np.clip(attention, 0, 1), (w, h), interpolation=cv2.INTER_LINEAR)
        heat = cv2.applyColorMap((up * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
        panel = cv2.addWeighted(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), 0.5, heat, 0.5, 0)
        label = f"cycle {shot['cycle']}"
        cv2.putText(panel, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        panels.append(panel)
    ok, data = cv2.imencode(".jpg", np.hstack(panels), [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise ValueError(f"{where}: field 'attention': JPEG encoding failed")
    return data.tobytes()


def _page_row(index: int, evaluation: Evaluation, row: dict[str, Any]) -> dict[str, Any]:
    """What the template needs of one rollout."""
    return {
        "id": f"r{index}",
        "method": title(evaluation.method),
        "protocol": evaluation.protocol,
        "setup": SETUP_TITLES.get(row["setup"], row["setup"]),
        "seed": row["seed"],
        "outcome": "success" if row["success"] else "failure",
        "cause": "" if row["success"] else row["outcome"],
        "cycles": row["cycles"],
        "time_s": row["time_s"],
        "threading_cycle": row.get("threading_cycle"),
        "rim_contact_cycle": row.get("rim_contact_cycle"),
        "thumbnail": None,
        "plot": None,
        "attention": None,
        "video": f"{evaluation.videos}/{row['video']}"
        if evaluation.videos and "video" in row
        else None,
    }


def _slug(text: str) -> str:
    """``text`` as a safe file name: a run's or setup's name may hold any character."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text)


def write_html_report(out: Path, evaluations: list[Evaluation], title: str) -> Path:
    """Write ``out/report.html`` and ``out/report_files/`` for ``evaluations`` (a rerun
    replaces both whole); returns the page's path."""
    out = Path(out)
    for evaluation in evaluations:
        for i, row in enumerate(evaluation.rows):
            _check_row(row, f"{evaluation.source}: rollout {i}")
    protocols = list(dict.fromkeys(e.protocol for e in evaluations))
    tables = []
    for protocol in protocols:
        measured = {
            e.method: summarise(e.rows) for e in evaluations if e.protocol == protocol and e.rows
        }
        tables.append({"protocol": protocol, "rows": table_one_rows(measured, intervals=True)})
    rows = []
    fig = plt.figure(figsize=(8.0, 2.8))
    try:
        with atomic_directory(out / FILES, replace=True) as files:
            for kind in ("thumbs", "plots", "attention"):
                (files / kind).mkdir()
            for evaluation in evaluations:
                for i, row in enumerate(evaluation.rows):
                    where = f"{evaluation.source}: rollout {i}"
                    page = _page_row(len(rows), evaluation, row)
                    name = _slug(f"{page['id']}_{evaluation.method}_{row['setup']}_{row['seed']}")
                    if "thumbnail_jpeg" in row:
                        decode_jpeg_base64(
                            row["thumbnail_jpeg"], f"{where}: field 'thumbnail_jpeg'"
                        )
                        page["thumbnail"] = f"{FILES}/thumbs/{name}.jpg"
                        data = base64.b64decode(row["thumbnail_jpeg"])
                        write_bytes_atomic(files / "thumbs" / f"{name}.jpg", data)
                    page["plot"] = f"{FILES}/plots/{name}.png"
                    _trajectory_plot(fig, row, files / "plots" / f"{name}.png")
                    if row.get("attention"):
                        page["attention"] = f"{FILES}/attention/{name}.jpg"
                        still = _attention_still(row, where)
                        write_bytes_atomic(files / "attention" / f"{name}.jpg", still)
                    rows.append(page)
    finally:
        plt.close(fig)
    environment = jinja2.Environment(
        loader=jinja2.PackageLoader("microhook.evaluate", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
    )
    html = environment.get_template("report.html.j2").render(
        title=title,
        setups=list(SETUP_TITLES.values()),
        tables=tables,
        rows=rows,
        filters={
            "method": sorted({r["method"] for r in rows}),
            "protocol": protocols,
            "setup": list(dict.fromkeys(r["setup"] for r in rows)),
            "outcome": sorted({r["outcome"] for r in rows}),
            "cause": sorted({r["cause"] for r in rows if r["cause"]}),
        },
    )
    page = out / "report.html"
    write_text_atomic(page, html)
    return page
