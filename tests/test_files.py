"""Atomic writes keep the old file on failure; records read back or are ignored by name."""

import json

import numpy as np
import pytest

from microhook import files
from microhook.files import (
    atomic_directory,
    read_json_record,
    write_json_atomic,
    write_text_atomic,
)


def test_json_is_written_whole_with_numpy_values(tmp_path):
    path = tmp_path / "record.json"
    write_json_atomic(path, {"a": np.float32(1.5), "b": np.arange(3), "c": np.int64(7)})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": 7}
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "results.json"
    write_json_atomic(path, {"kept": True})
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        write_json_atomic(path, {"bad": object()})

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "replace", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_text_atomic(path, "half")
    assert json.loads(path.read_text()) == {"kept": True}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_records_that_cannot_be_read_are_ignored_by_name(tmp_path, capsys):
    assert read_json_record(tmp_path / "absent.json") is None
    broken = tmp_path / "broken.json"
    broken.write_text('{"stage": ')
    assert read_json_record(broken) is None
    assert f"{broken}: unreadable" in capsys.readouterr().out
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    assert read_json_record(listed) is None
    assert f"{listed}: expected a JSON object" in capsys.readouterr().out
    good = tmp_path / "good.json"
    write_json_atomic(good, {"scope": {"preset": "cpu"}})
    assert read_json_record(good) == {"scope": {"preset": "cpu"}}


def test_a_directory_appears_whole_or_not_at_all(tmp_path):
    out = tmp_path / "dataset"
    with pytest.raises(RuntimeError, match="killed"), atomic_directory(out) as tmp:
        (tmp / "meta").mkdir()
        (tmp / "meta" / "info.json").write_text("{}")
        raise RuntimeError("killed half-way")
    assert list(tmp_path.iterdir()) == []
    out.mkdir()  # an empty directory may be replaced
    with atomic_directory(out) as tmp:
        (tmp / "meta").mkdir()
        write_json_atomic(tmp / "meta" / "info.json", {"done": True})
    assert json.loads((out / "meta" / "info.json").read_text()) == {"done": True}
    assert [p.name for p in tmp_path.iterdir()] == ["dataset"]
    with pytest.raises(ValueError, match="not an empty directory"), atomic_directory(out):
        pass
