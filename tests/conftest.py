"""Fixtures shared by the whole test session: one microhook cache and one demonstration set.

Most of the suite's time goes to real work that several tests repeat on the same inputs:
collecting expert demonstrations and computing frozen-backbone features of their frames.
Both are deterministic and the feature cache is content-addressed (backbone, frame hash,
augmentation), so a session computes them once and every later test reads the same
bytes it would have computed. Under ``pytest -n`` (pytest-xdist, the default in
pyproject.toml) the workers share both.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

# Two pytest-xdist workers share two cores, and torch's OpenMP threads spin while they
# wait for work, taking the core from the other worker. Passive waiting measured 454 s
# and 871 busy core-seconds for the suite, against 482 s and 949 spinning (docs/research.md).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _run_directory(factory: pytest.TempPathFactory) -> Path:
    """This run's directory: the session's own, or under ``pytest -n`` (pytest-xdist) the
    one above the workers' own, which they all share."""
    basetemp = factory.getbasetemp()
    return basetemp.parent if os.environ.get("PYTEST_XDIST_WORKER") else basetemp


@pytest.fixture(scope="session", autouse=True)
def microhook_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``$MICROHOOK_CACHE`` for every test: converted backbone weights and cached
    features land in one session directory, never in the user's ``~/.cache``, and a
    feature computed by one test is a cache hit for the next. Tests about computing
    into an empty cache make their own ``FeatureCache(tmp_path)``. The cache is
    content-addressed and written atomically, so pytest-xdist workers share it: a feature
    one computed is a hit for the other, and two writing the same entry keep one copy."""
    root = _run_directory(tmp_path_factory) / "microhook_cache"
    root.mkdir(exist_ok=True)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MICROHOOK_CACHE", str(root))
        yield root


@pytest.fixture(scope="session")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three successful expert takes on ``standard`` with the demo needle, exactly what
    ``microhook reproduce --episodes 3`` collects (``collection.json`` included). Shared
    by every test that asks for it: a test that changes episodes copies them first."""
    from filelock import FileLock

    from microhook.demo.collect import collect

    # One set for all the workers of a `pytest -n` run: the first collects, the rest wait.
    shared = _run_directory(tmp_path_factory)
    out = shared / "demos"
    with FileLock(shared / "demos.lock"):
        if not out.exists():
            partial = shared / "demos.partial"
            collect(partial, 3, setup="standard", needle="demo", progress=False)
            partial.rename(out)
    return out
