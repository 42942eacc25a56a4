"""Contact sheets: a scene seen through focus, so a person can judge blur and setups.

Each row is one setup; its columns show the needle tip on the optical ray through the
loop centre, from 2000 um above the loop down to the first contact with the loop's
inner edge (reached by advancing along C's Z in 2 um steps).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from microhook.files import atomic_path
from microhook.sim.config import BUILTIN_SETUPS, SetupConfig, load_setup
from microhook.sim.env import HookingEnv

HEIGHTS_UM = (2000.0, 1200.0, 700.0, 400.0, 200.0, 80.0)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    for color, width in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, width, cv2.LINE_AA)
    return out


def through_focus(setup: SetupConfig, seed: int = 0) -> list[np.ndarray]:
    """Labelled frames of one scene at ``HEIGHTS_UM`` and at first rim contact."""
    env = HookingEnv(setup)
    env.reset(seed=seed)
    scene = env.scene
    cam = scene.camera
    loop = scene.loop_center_R
    loop_xy = cam.to_camera(loop)[:2]
    tiles = []
    for height in HEIGHTS_UM:
        tip = np.round(cam.point_on_ray_at_height(loop_xy[0], loop_xy[1], loop[2] - height))
        image, info = env.reset(seed=seed, options={"tip_R": tip})
        tiles.append(
            _label(image, f"{setup.name}  h={height:.0f} dz={info['tip_defocus_um']:.0f}um")
        )
    info = {"rim_contact": False, "outcome": None}
    while not info["rim_contact"] and info["outcome"] is None:
        image, _, _, _, info = env.step(np.array([0.0, 0.0, 2.0]))
    tiles.append(_label(image, f"{setup.name}  contact ({info['outcome'] or 'rim'})"))
    return tiles


def contact_sheet(setups: list[str], out: Path, seed: int = 0, contact: str | None = None) -> Path:
    """Write a PNG with one through-focus row per setup (``contact``: a named contact
    instead of each setup's); returns the path."""
    rows = [np.hstack(through_focus(load_setup(name, contact), seed)) for name in setups]
    sheet = np.vstack(rows)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {out}")
    return out


def resolve_setups(name: str) -> list[str]:
    """``all`` means the five evaluation setups side by side."""
    return list(BUILTIN_SETUPS) if name == "all" else [name]
