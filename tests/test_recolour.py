"""Recoloured copies: the copies take the other set's mean colour and keep every label;
an existing directory of episodes is never written over."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from microhook.cli import main
from microhook.data.episode import episode_paths, read_episode, write_episode
from microhook.data.recolour import mean_colour, recolour


def _tinted(demos: Path, out: Path, gains: tuple[float, float, float]) -> Path:
    out.mkdir()
    for path in episode_paths(demos):
        episode = read_episode(path)
        episode.images = np.clip(episode.images * np.array(gains), 0, 255).astype(np.uint8)
        write_episode(out / path.name, episode)
    return out


def test_copies_take_the_other_sets_mean_colour_and_keep_the_labels(demos, tmp_path):
    blue = _tinted(demos, tmp_path / "blue", (0.25, 0.5, 0.85))
    record = recolour(demos, blue, tmp_path / "copies")
    assert record["episodes"] == len(episode_paths(demos))
    np.testing.assert_allclose(mean_colour(tmp_path / "copies"), mean_colour(blue), atol=1.0)
    assert record["gains"][0] < record["gains"][1] < record["gains"][2] < 1.0
    original = read_episode(episode_paths(demos)[0])
    copy = read_episode(tmp_path / "copies" / episode_paths(demos)[0].name)
    np.testing.assert_array_equal(copy.position_R, original.position_R)
    np.testing.assert_array_equal(copy.threading, original.threading)
    assert not np.array_equal(copy.images, original.images)
    saved = json.loads((tmp_path / "copies" / "recolour.json").read_text())
    assert saved["gains"] == record["gains"]


def test_refuses_a_directory_that_holds_episodes_and_a_source_without_any(demos, tmp_path):
    taken = tmp_path / "taken"
    shutil.copytree(demos, taken)
    before = {p.name: p.read_bytes() for p in episode_paths(taken)}
    with pytest.raises(FileExistsError, match="taken: already holds episodes"):
        recolour(demos, demos, taken)
    assert {p.name: p.read_bytes() for p in episode_paths(taken)} == before
    with pytest.raises(FileNotFoundError, match="empty: no episode files"):
        recolour(tmp_path / "empty", demos, tmp_path / "out")


def test_the_command_writes_the_copies(demos, tmp_path, capsys):
    assert (
        main(
            ["diagnose", "recolour", str(demos), "--like", str(demos), "--out", str(tmp_path / "o")]
        )
        == 0
    )
    assert "gains [1.0, 1.0, 1.0]" in capsys.readouterr().out
    assert len(episode_paths(tmp_path / "o")) == len(episode_paths(demos))
