"""Inference API: ``Policy.load(RUN)``, then ``policy.reset()`` and, every cycle,
``policy.select_action({"image": frame})`` (or ``predict_action_chunk`` for the whole
chunk and what there is to visualise).

``Policy`` is the closed-loop ``microhook.control.Controller`` of a trained run: the
frozen backbone, the method's ``PolicyModel`` and the training split's normalisation. It
runs on 384x384 RGB frames (``predict_action_chunks`` on the frames of several rollouts
at once) and returns the action chunk in {C} (um, denormalised) with the object
attention map, its centroid, the predicted progress and the modulation weights. HLF
keeps each rollout's stage between calls, and a model with a ``previous_frame_gap``
(``microhookact_t``) the backbone features of the rollout's last calls, whose frame it
reads as the previous one: with ``executed_steps`` equal to the gap (as trained), those
of the previous call, so the previous frame costs no backbone pass. ``reset()`` starts a
new rollout; its first call reads its own frame as the previous one, as training clamps
t - gap to the episode's first frame. With ``local_source: "roi"`` each call also crops
the full-resolution frame at the run's locator's attention peak and runs the backbone's
crop pass (``policy.roi``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from microhook.control import ChunkOutput, Controller, Observation
from microhook.data.dataset import NormStats
from microhook.devices import autocast, resolve_device, resolve_precision
from microhook.policy.backbones import backbone_for
from microhook.policy.base import ModelOutput, PolicyModel
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.modeling_microhook import build_model
from microhook.policy.roi import RoiCropper, cropper_of_run


@dataclass
class PolicyOutput(ChunkOutput):
    """One call's chunk ((k, 3) relative moves in {C}, um) and visualisation."""

    attention: np.ndarray | None = None
    """(h, w) object attention A^L in [0, 1] (MicroHookACT variants)."""
    centroid: np.ndarray | None = None
    """(x, y) attention centroid in token units."""
    progress: float | None = None
    """Predicted action progress p."""
    w_global: float | None = None
    """Modulation weight of the global coarse tokens."""
    w_local: float | None = None
    """Modulation weight of the local fine tokens."""
    stage: int | None = None
    """HLF: the stage whose policy produced the chunk."""
    global_tokens: np.ndarray | None = None
    """(64, D) F_GC before modulation."""
    local_tokens: np.ndarray | None = None
    """(121, D) F_LF before modulation."""


_VISUAL_FIELDS = [f.name for f in fields(PolicyOutput) if f.name != "chunk"]


class Policy(Controller):
    """A trained policy with its frozen backbone, ready for closed-loop control; it is
    called every ``executed_steps`` cycles (``config.executed_steps`` unless given)."""

    def __init__(
        self,
        config: PolicyConfig,
        backbone: torch.nn.Module,
        model: PolicyModel,
        stats: NormStats,
        executed_steps: int | None = None,
        device: str | torch.device = "cpu",
        precision: str = "fp32",
        roi: RoiCropper | None = None,
    ) -> None:
        steps = config.executed_steps if executed_steps is None else executed_steps
        if not 1 <= steps <= config.chunk:
            raise ValueError(
                f"executed_steps: expected 1 to the chunk ({config.chunk}), got {steps}"
            )
        gap = config.previous_frame_gap
        if gap % steps:
            raise ValueError(
                f"executed_steps: expected a divisor of the run's previous_frame_gap ({gap}): "
                f"the policy reads the frame {gap} cycles back, so that frame must have "
                f"been a call's, got {steps}"
            )
        super().__init__(steps)
        self.config = config
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        self.backbone = backbone.to(self.device).eval()
        self.model = model.to(self.device).eval()
        self.roi = None if roi is None else roi.to(self.device).eval()
        """The crop pass of a ``local_source: "roi"`` run."""
        self.stats = stats
        self.stages: dict[int, int] = {}
        """HLF's stage per rollout."""
        self.previous_calls = gap // steps
        """Calls back to the one whose frame is the previous frame (0: the model reads none)."""
        self.history: dict[int, deque[torch.Tensor]] = {}
        """Per rollout, the backbone features of its last ``previous_calls`` calls, oldest
        first."""

    @classmethod
    def load(
        cls,
        run: Path,
        checkpoint: str = "best",
        executed_steps: int | None = None,
        device: str | torch.device = "cpu",
        precision: str = "fp32",
    ) -> Policy:
        """Load ``run/<checkpoint>`` (best by validation, or last) with its config, to run
        on ``device`` in ``precision`` (``auto`` for either: see microhook.devices)."""
        run = Path(run)
        config = PolicyConfig.load(run / "config.json")
        weights = run / checkpoint / "model.safetensors"
        if not weights.is_file():
            raise FileNotFoundError(f"{weights}: no checkpoint (expected a training run directory)")
        stats = NormStats.load(run / "norm_stats.json")
        backbone = backbone_for(config)
        model = build_model(config, backbone.out_channels, backbone.grid_size())
        state = load_file(weights)
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        if missing or unexpected:
            raise ValueError(
                f"{weights}: checkpoint does not match the model of {run / 'config.json'} "
                f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
            )
        for name, tensor in expected.items():
            if state[name].shape != tensor.shape:
                raise ValueError(
                    f"{weights}: field '{name}': shape {tuple(state[name].shape)}, "
                    f"expected {tuple(tensor.shape)} from {run / 'config.json'}"
                )
        model.load_state_dict(state)
        if config.learnable_backbone:
            trained = run / checkpoint / "backbone.safetensors"
            if not trained.is_file():
                raise FileNotFoundError(
                    f"{trained}: the run trained its backbone (learnable_backbone), but its "
                    "checkpoint has no backbone weights"
                )
            backbone.load_state_dict(load_file(trained))
        roi = cropper_of_run(run, config, backbone) if config.local_source == "roi" else None
        return cls(config, backbone, model, stats, executed_steps, device, precision, roi)

    def start(self, rollout: int) -> None:
        self.stages[rollout] = 0
        self.history.pop(rollout, None)

    def forget(self, rollout: int) -> None:
        self.stages.pop(rollout, None)
        self.history.pop(rollout, None)

    def predict_action_chunks(
        self, observations: Sequence[Observation], rollouts: Sequence[int]
    ) -> list[PolicyOutput]:
        """The chunks for the frames of several rollouts, through the backbone and heads
        as one batch, so that the backbone's matrix products run on B rows at once (the
        cost per frame falls with B on a CPU and on a GPU). Rows are independent: row i's
        output is the one frame i gets alone, up to the order of floating-point sums."""
        if len(rollouts) != len(observations):
            raise ValueError(
                f"rollouts: expected {len(observations)} (one per observation), got {len(rollouts)}"
            )
        images = [np.asarray(observation["image"]) for observation in observations]
        for image in images:
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise ValueError(
                    "observation 'image': expected uint8 (H, W, 3), "
                    f"got {image.dtype} {image.shape}"
                )
        stages = [self.stages.get(rollout, 0) for rollout in rollouts]
        outputs = self._predict_images(np.stack(images), stages, rollouts)
        for rollout, output in zip(rollouts, outputs, strict=True):
            if output.stage is not None:
                self.stages[rollout] = output.stage
        return outputs

    @torch.inference_mode()  # no autograd records nor version counters on the batch
    def _predict_images(
        self, images: np.ndarray, stages: Sequence[int], rollouts: Sequence[int]
    ) -> list[PolicyOutput]:
        """The chunks for a checked uint8 (B, H, W, 3) batch of frames, row i of rollout
        ``rollouts[i]`` from stage ``stages[i]`` so far (HLF), each output's ``stage`` the
        one it moved to."""
        x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).to(self.device)
        stage = torch.tensor(list(stages), dtype=torch.int64, device=self.device)
        with autocast(self.device, self.precision):
            features = self.backbone(x)
            previous = self._previous(features, rollouts) if self.previous_calls else None
            local = None if self.roi is None else self.roi(x, features)
            predicted = self.model.predict_action_chunk(
                features, stage, previous=previous, local_features=local
            )
        return [self._row(predicted, i) for i in range(len(images))]

    def _previous(self, features: torch.Tensor, rollouts: Sequence[int]) -> torch.Tensor:
        """Each row's previous frame's features: those of its rollout's call
        ``previous_calls`` back, or of its first call while there are fewer (its own at
        the first); this call's are then kept for the calls to come."""
        rows = []
        for row, rollout in zip(features, rollouts, strict=True):
            kept = self.history.setdefault(rollout, deque(maxlen=self.previous_calls))
            rows.append(kept[0] if kept else row)
            kept.append(row)
        return torch.stack(rows)

    def _row(self, predicted: ModelOutput, i: int) -> PolicyOutput:
        chunk = self.stats.denormalize_actions(
            predicted.chunk[i].float().cpu().numpy().astype(np.float64)
        )
        output = PolicyOutput(chunk)
        for name in _VISUAL_FIELDS:
            value = getattr(predicted, name)
            if value is not None:
                row = value[i].cpu()
                row = row.float() if row.is_floating_point() else row  # NumPy has no bf16
                setattr(output, name, row.item() if row.ndim == 0 else row.numpy())
        return output
