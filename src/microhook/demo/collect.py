"""Demonstration collection with the scripted expert, and the episode recorder.

``Recorder`` turns one env rollout into an ``Episode`` (the same format teleoperation
and real rigs write). Per cycle t it keeps the image I_t the operator saw, the stage
reading P_t, the threading flag b_t and the command issued after seeing I_t; the frame
after the last command is kept too, with a zero command, so eq. 8 sees the final moves.
Failed expert takes are discarded and counted, never saved.

``NeedleVariation`` optionally gives every take its own needle, drawn around the
demonstration needle (the paper demonstrates with one needle; this is an option for
studying the gap to the evaluation needle, off by default).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from microhook.data.episode import Episode, GroundTruth, write_episode
from microhook.demo.expert import Command, ExpertConfig, ScriptedExpert
from microhook.files import write_json_atomic
from microhook.sim.config import NeedleConfig, load_needle, to_dict
from microhook.sim.contact import SUCCESS
from microhook.sim.env import HookingEnv

NEEDLE_STREAM = 0x6E656564
"""Mixed into a take's seed for its needle draw, so the scene's own draws are unchanged."""

TIP_DIAMETER_MAX_UM = 29.9
"""The paper's stepped tip is under 30 um at its distal end."""


@dataclass(frozen=True)
class NeedleVariation:
    """How much each take's needle differs from the base needle (all zero: the base)."""

    size_spread: float = 0.0
    """Relative spread of the body and tip diameters and the tip and point lengths: each
    is scaled by its own uniform factor in [1 - s, 1 + s] (the tip diameter is then kept
    under 30 um)."""
    absorbance_range: tuple[float, float] | None = None
    """Uniform range of the metal's absorbance; None keeps the base needle's."""
    specular_range: tuple[float, float] | None = None
    """Uniform range of the specular stripe's brightening; None keeps the base needle's."""
    tint_spread: float = 0.0
    """Each RGB absorbance channel is the base one times a uniform factor in [1 - t, 1]."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.size_spread < 1.0:
            raise ValueError(f"size_spread: expected 0 <= s < 1, got {self.size_spread}")
        if not 0.0 <= self.tint_spread < 1.0:
            raise ValueError(f"tint_spread: expected 0 <= t < 1, got {self.tint_spread}")
        for name in ("absorbance_range", "specular_range"):
            bounds = getattr(self, name)
            if bounds is None:
                continue
            if len(bounds) != 2 or not 0.0 <= bounds[0] <= bounds[1] <= 1.0:
                raise ValueError(
                    f"{name}: expected [low, high] with 0 <= low <= high <= 1, got {bounds}"
                )
            object.__setattr__(self, name, (float(bounds[0]), float(bounds[1])))

    @property
    def active(self) -> bool:
        """Whether takes get needles other than the base one."""
        return bool(
            self.size_spread
            or self.tint_spread
            or self.absorbance_range is not None
            or self.specular_range is not None
        )

    def draw(self, base: NeedleConfig, seed: int) -> NeedleConfig:
        """The needle of the take with ``seed`` (the base needle when inactive)."""
        if not self.active:
            return base
        rng = np.random.default_rng((NEEDLE_STREAM, seed))

        def scaled(value: float) -> float:
            return value * float(rng.uniform(1.0 - self.size_spread, 1.0 + self.size_spread))

        body = scaled(base.body_diameter_um)
        tip_length = scaled(base.tip_length_um)
        tip_diameter = min(scaled(base.tip_diameter_um), TIP_DIAMETER_MAX_UM, body)
        point_length = min(scaled(base.point_length_um), tip_length)
        absorbance = (
            float(rng.uniform(*self.absorbance_range)) if self.absorbance_range else base.absorbance
        )
        specular = (
            float(rng.uniform(*self.specular_range)) if self.specular_range else base.specular
        )
        tint = rng.uniform(1.0 - self.tint_spread, 1.0, size=3)
        return replace(
            base,
            name=f"{base.name}~{seed}",
            body_diameter_um=body,
            tip_length_um=tip_length,
            tip_diameter_um=tip_diameter,
            point_length_um=point_length,
            absorbance=absorbance,
            specular=specular,
            color=tuple(float(c * t) for c, t in zip(base.color, tint, strict=True)),
        )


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
    expert = ScriptedExpert(config, env.R_CR, env.setup.optics, env.scene.entropy)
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
    needle_variation: dict[str, Any] = field(default_factory=dict)
    """The ``NeedleVariation`` each take's needle was drawn with."""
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
            "needle_variation": self.needle_variation,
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
    variation: NeedleVariation = NeedleVariation(),
    contact: str | None = None,
) -> CollectionReport:
    """Collect ``episodes`` successful expert demonstrations into ``out``.

    Seeds run from ``first_seed`` up; a failed take is discarded and the next seed is
    tried, up to ``max_attempts`` (default: twice the request). With an active
    ``variation`` each take's needle is drawn around ``needle`` from its seed; ``contact``
    names a contact instead of the setup's.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base_needle = load_needle(needle)
    env = HookingEnv(setup, needle=base_needle, contact=contact)
    report = CollectionReport(
        setup=env.setup.name,
        needle=needle,
        requested=episodes,
        expert=to_dict(config),
        needle_variation=to_dict(variation),
    )
    limit = max_attempts or 2 * episodes
    start = time.perf_counter()
    bar = tqdm(total=episodes, desc="collect", unit="ep", disable=not progress)
    seed = first_seed
    while len(report.saved) < episodes and seed < first_seed + limit:
        env.needle_config = variation.draw(base_needle, seed)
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
