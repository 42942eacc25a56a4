"""Worker pools: forked from a server that imported torch, yet each worker sees the
parent's environment and directory of the moment, as a spawned one would."""

import os
import sys

import pytest

from microhook.workers import context, pool


def _probe(_: int) -> tuple[str | None, str, bool, str | None]:
    return (
        os.environ.get("MICROHOOK_WORKER_PROBE"),
        os.getcwd(),
        "torch" in sys.modules,
        os.environ.get("MICROHOOK_INITIALISED"),
    )


def _initialise(value: str) -> None:
    os.environ["MICROHOOK_INITIALISED"] = value


@pytest.mark.skipif(sys.platform == "win32", reason="no forkserver on Windows")
def test_a_worker_takes_the_parents_environment_and_directory_of_the_moment(tmp_path, monkeypatch):
    assert context().get_start_method() == "forkserver"
    with pool(1) as first:  # starts the server with today's environment
        assert first.map(_probe, range(1))[0][0] is None
    monkeypatch.setenv("MICROHOOK_WORKER_PROBE", "set later")
    monkeypatch.chdir(tmp_path)
    with pool(2, _initialise, ("yes",)) as later:
        rows = later.map(_probe, range(2))
    assert rows == [("set later", str(tmp_path), True, "yes")] * 2
    # A change a worker makes stays in that worker.
    assert "MICROHOOK_INITIALISED" not in os.environ


def test_a_workers_error_reaches_the_parent():
    with pool(1) as workers, pytest.raises(ZeroDivisionError):
        workers.map(_divide_by_zero, range(1))


def _divide_by_zero(value: int) -> float:
    return 1 / value
