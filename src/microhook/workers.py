"""Worker processes of every process pool (features, trainings, rollouts, corrections).

A spawned worker spends about 6 s of a 2-core CPU importing torch and timm before its
first job, and a pipeline starts a pool per method and stage. Here every pool forks its
workers from one forkserver per process, which imported them once: a pool after the
first starts in about 0.1 s. The server is a fresh interpreter that has started no
threads and touched no GPU, so a forked worker is as clean as a spawned one. Each
worker takes the parent's environment of the moment (the server keeps the one it
started with) and, as a spawned worker does, its working directory and ``sys.path``.
Where forkserver is missing (Windows), workers are spawned.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from multiprocessing.context import BaseContext
from multiprocessing.pool import Pool
from typing import Any

PRELOAD = ("torch", "timm")
"""Imported once in the forkserver (the slow imports of every worker)."""


def context() -> BaseContext:
    """The start method's context (for a pool's shared values as well as the pool)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    forkserver = multiprocessing.get_context("forkserver")
    forkserver.set_forkserver_preload(list(PRELOAD))
    return forkserver


def pool(
    processes: int,
    initializer: Callable[..., None] | None = None,
    initargs: Sequence[Any] = (),
) -> Pool:
    """A pool of ``processes`` workers, each running ``initializer(*initargs)`` first."""
    return context().Pool(processes, _start, (dict(os.environ), initializer, tuple(initargs)))


def _start(
    environment: dict[str, str],
    initializer: Callable[..., None] | None,
    initargs: tuple[Any, ...],
) -> None:
    os.environ.clear()
    os.environ.update(environment)
    if initializer is not None:
        initializer(*initargs)
