"""Rendering speed: median frames/s of one 384x384 frame with all optics, on one core."""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np


def _pin_single_thread() -> None:
    """One core: NumPy's BLAS, OpenCV and torch all single-threaded."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    import cv2

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def bench_sim(repeats: int = 50, setup: str = "standard", seed: str = "0") -> dict[str, Any]:
    """Frames/s while the needle approaches (static layers cached, as in a rollout) and
    for a frame rendered from scratch (scene textures included)."""
    _pin_single_thread()
    from microhook.sim.config import load_setup
    from microhook.sim.render import Renderer
    from microhook.sim.scene import sample_scene

    scene = sample_scene(load_setup(setup), int(seed))
    renderer = Renderer(scene)
    start, loop = scene.tip_start_R, scene.loop_center_R
    rollout, contact = [], []
    for i in range(repeats):
        tip = start + (loop - start) * (i / max(repeats - 1, 1)) * 0.98
        t0 = time.perf_counter()
        renderer.render(tip, np.zeros(3), i)
        rollout.append(time.perf_counter() - t0)
    for i in range(max(repeats // 5, 3)):
        # A deflected loop forces the electrode layer to be re-rendered near the loop.
        t0 = time.perf_counter()
        renderer.render(loop, np.array([0.0, 3.0 + 0.1 * i, 1.0]), i)
        contact.append(time.perf_counter() - t0)
    cold = []
    for i in range(max(repeats // 10, 3)):
        t0 = time.perf_counter()
        Renderer(scene).render(start, np.zeros(3), i)
        cold.append(time.perf_counter() - t0)
    return {
        "benchmark": "sim_render",
        "setup": setup,
        "roi_px": scene.setup.optics.roi_px,
        "threads": 1,
        "repeats": repeats,
        "median_fps": 1.0 / float(np.median(rollout)),
        "median_ms": 1000.0 * float(np.median(rollout)),
        "median_fps_loop_deflected": 1.0 / float(np.median(contact)),
        "median_ms_new_scene": 1000.0 * float(np.median(cold)),
    }
