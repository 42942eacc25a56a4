"""Demonstration collection with the scripted expert, and the episode recorder.

``Recorder`` turns one env rollout into an ``Episode`` (the same format teleoperation
and real rigs write). Per cycle t it keeps the image I_t the operator saw, the stage
reading P_t, the threading flag b_t and the command issued after seeing I_t; the frame
after the last command is kept too, with a zero command, so eq. 8 sees the final moves.
Failed expert takes are discarded and counted, never saved.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from microhook.data.episode import Episode, GroundTruth, write_episode
from microhook.demo.expert import Command, ExpertConfig, ScriptedExpert
from microhook.files import write_json_atomic
from microhook.sim.config import to_dict
from microhook.sim.contact import SUCCESS
from microhook.sim.env import HookingEnv


class Recorder:
    """Accumulates one episode from an env's observations, infos and commands."""

    def __init__(self, env: HookingEnv, source: str) -> None:
        self.env = env
        self.source = source
        self.frames: list[dict[str, Any]] = []

    def record(self, image: np.ndarray, info: dict[str, Any], command: Command | None) -> None:
        """Record the frame seen at this cycle and the command then issued (None: last)."""
        delta = np.zeros(3) if command is None else np.asarray(command.delta, dtype=float)
        frame = 0 if command is None or command.frame == "C" else 1
        threading = bool(command.threading) if command is not None else None
        self.frames.append(
            {"image": image, "info": info, "command": delta, "frame": frame, "thr": threading}
        )

    def episode(self, outcome: str) -> Episode:
        env, frames = self.env, self.frames
        flags = []
        on = False
        for f in frames:
            # The last frame (no command) keeps the flag of the cycle before it.
            on = on or bool(f["thr"])
            flags.append(1 if on else 0)
        infos = [f["info"] for f in frames]
        scene = env.scene
        pose = {
            "loop_center_R": scene.loop_center_R.tolist(),
            "holder_angle_deg": float(np.degrees(scene.holder_angle_rad)),
            "curvature_sign": scene.fme.curvature_sign,
        }
        truth = GroundTruth(
            tip_box=np.array([i["tip_box"] for i in infos], dtype=np.float32),
            loop_box=np.array([i["loop_box"] for i in infos], dtype=np.float32),
            tip_R=np.array([i["tip_R"] for i in infos], dtype=np.float64),
            loop_R=np.array([i["loop_R"] for i in infos], dtype=np.float64),
            tip_defocus_um=np.array([i["tip_defocus_um"] for i in infos], dtype=np.float32),
            loop_defocus_um=np.array([i["loop_defocus_um"] for i in infos], dtype=np.float32),
            contact=np.array([i["contact"] for i in infos], dtype=np.uint8),
            loop_pose=json.dumps(pose),
        )
        return Episode(
            images=np.stack([f["image"] for f in frames]),
            position_R=np.array([i["position_R"] for i in infos], dtype=np.float64),
            threading=np.array(flags, dtype=np.uint8),
            command=np.array([f["command"] for f in frames], dtype=np.float64),
            command_frame=np.array([f["frame"] for f in frames], dtype=np.uint8),
            R_CR=env.R_CR.copy(),
            um_per_px=env.setup.optics.um_per_px,
            control_period_s=env.setup.episode.control_period_s,
            setup=env.setup.name,
            seed=scene.seed,
            needle=scene.needle.config.name,
            source=self.source,
            success=outcome == SUCCESS,
            outcome=outcome,
            setup_config=json.dumps(to_dict(env.setup)),
            needle_config=json.dumps(to_dict(scene.needle.config)),
            gt=truth,
        )


def command_to_camera(env: HookingEnv, command: Command) -> np.ndarray:
    """The env's action (in {C}) for a command given in {C} or {R}."""
    return command.delta if command.frame == "C" else env.R_CR @ command.delta


def run_expert(
    env: HookingEnv, seed: int, config: ExpertConfig = ExpertConfig(), source: str = "sim-expert"
) -> Episode:
    """Play one expert episode on the scene of ``seed``; returns it (successful or not)."""
    image, info = env.reset(seed=seed)
    expert = ScriptedExpert(config, env.R_CR, env.setup.optics, seed)
    recorder = Recorder(env, source)
    while True:
        command = expert.act(info)
        recorder.record(image, info, command)
        image, _, terminated, truncated, info = env.step(command_to_camera(env, command))
        if terminated or truncated:
            recorder.record(image, info, None)
            return recorder.episode(info["outcome"])


@dataclass
class CollectionReport:
    """What a collection run did (written as ``collection.json`` beside the episodes)."""

    setup: str
    needle: str
    requested: int
    expert: dict[str, Any] = field(default_factory=dict)
    """The ``ExpertConfig`` the takes were played with."""
    saved: list[str] = field(default_factory=list)
    discarded: list[dict[str, Any]] = field(default_factory=list)
    lengths_cycles: list[int] = field(default_factory=list)
    wall_time_s: float = 0.0

    @property
    def success_rate(self) -> float:
        tried = len(self.saved) + len(self.discarded)
        return len(self.saved) / tried if tried else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "setup": self.setup,
            "needle": self.needle,
            "requested": self.requested,
            "expert": self.expert,
            "saved": len(self.saved),
            "discarded": self.discarded,
            "expert_success_rate": self.success_rate,
            "mean_length_cycles": float(np.mean(self.lengths_cycles))
            if self.lengths_cycles
            else 0.0,
            "wall_time_s": self.wall_time_s,
            "files": self.saved,
        }


def collect(
    out: Path,
    episodes: int,
    setup: str = "standard",
    needle: str = "demo",
    first_seed: int = 0,
    config: ExpertConfig = ExpertConfig(),
    max_attempts: int | None = None,
    progress: bool = True,
) -> CollectionReport:
    """Collect ``episodes`` successful expert demonstrations into ``out``.

    Seeds run from ``first_seed`` up; a failed take is discarded and the next seed is
    tried, up to ``max_attempts`` (default: twice the request).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = HookingEnv(setup, needle=needle)
    report = CollectionReport(
        setup=env.setup.name, needle=needle, requested=episodes, expert=to_dict(config)
    )
    limit = max_attempts or 2 * episodes
    start = time.perf_counter()
    bar = tqdm(total=episodes, desc="collect", unit="ep", disable=not progress)
    seed = first_seed
    while len(report.saved) < episodes and seed < first_seed + limit:
        episode = run_expert(env, seed, config)
        if episode.success:
            path = out / f"episode_{len(report.saved):04d}.h5"
            write_episode(path, episode)
            report.saved.append(path.name)
            report.lengths_cycles.append(episode.n_frames - 1)
            bar.update(1)
        else:
            report.discarded.append({"seed": seed, "outcome": episode.outcome})
        bar.set_postfix(discarded=len(report.discarded))
        seed += 1
    bar.close()
    report.wall_time_s = time.perf_counter() - start
    write_json_atomic(out / "collection.json", report.as_dict())
    if len(report.saved) < episodes:
        raise RuntimeError(
            f"only {len(report.saved)} of {episodes} expert takes succeeded in {limit} attempts "
            f"(see {out / 'collection.json'})"
        )
    return report
