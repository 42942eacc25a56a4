"""Recoloured copies of episodes, for telling a colour shift from every other change.

``recolour`` scales every frame's channels by one gain each, so that the copies' mean
colour becomes another set of episodes' (for example Standard takes tinted like New
Background's): layout, texture, blur and every label stay as they were. Screening a run
on the copies (``microhook diagnose open-loop RUN --held-out OUT``) shows whether a
setup's failure follows its colour alone (docs/evaluation.md, 'Colour alone').
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from microhook.data.episode import episode_paths, read_episode, write_episode
from microhook.files import write_json_atomic


def mean_colour(directory: Path, stride: int = 10) -> np.ndarray:
    """Mean RGB (0-255) over every ``stride``-th frame of the directory's episodes."""
    paths = episode_paths(directory)
    if not paths:
        raise FileNotFoundError(f"{directory}: no episode files (expected *.h5)")
    sums, count = np.zeros(3), 0
    for path in paths:
        images = read_episode(path).images[::stride]
        sums += images.reshape(-1, 3).sum(0, dtype=np.float64)
        count += images.shape[0] * images.shape[1] * images.shape[2]
    return sums / count


def recolour(source: Path, like: Path, out: Path) -> dict[str, Any]:
    """Write to ``out`` a copy of each of ``source``'s episodes whose frames have
    ``like``'s mean colour (one gain per channel, clipped to 0-255), and ``out/
    recolour.json``; returns that record. ``out`` must hold no episode yet."""
    out = Path(out)
    if episode_paths(out):
        raise FileExistsError(f"{out}: already holds episodes; recolour writes a new directory")
    before, target = mean_colour(source), mean_colour(like)
    gains = target / np.maximum(before, 1e-6)
    out.mkdir(parents=True, exist_ok=True)
    paths = episode_paths(source)
    for path in paths:
        episode = read_episode(path)
        scaled = episode.images.astype(np.float32) * gains.astype(np.float32)
        episode.images = np.clip(scaled + 0.5, 0, 255).astype(np.uint8)
        write_episode(out / path.name, episode)
    record = {
        "source": str(source),
        "like": str(like),
        "episodes": len(paths),
        "source_mean_rgb": before.round(2).tolist(),
        "target_mean_rgb": target.round(2).tolist(),
        "gains": gains.round(4).tolist(),
    }
    write_json_atomic(out / "recolour.json", record)
    return record
