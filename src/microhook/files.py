"""Atomic file writes: a temporary file beside the target, then a rename, so a reader
(or a crash) never sees half a file and an existing good file survives a failed write;
and reading back the JSON records that resumable work leaves behind."""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any

import numpy as np


def _plain(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    path = Path(path)
    # Unique per writer, so two processes writing the same file cannot share a temporary.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # A full disk or an interrupt: the old file stays, and no half-written copy.
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON (NumPy values converted) atomically."""
    write_text_atomic(path, json.dumps(data, indent=2, default=_plain))


def read_json_record(path: Path) -> dict[str, Any] | None:
    """A JSON object an earlier run wrote (a stage marker, say); None if the file is
    absent or unreadable, with a message naming it, so that the work is redone."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        print(f"{path}: unreadable ({err}); ignoring it")
        return None
    if not isinstance(record, dict):
        print(f"{path}: expected a JSON object; ignoring it")
        return None
    return record
