"""The one model interface every method implements (MicroHookACT, its ablations, the
raw-feature ACT baselines and HLF), shaped like LeRobot's ``PreTrainedPolicy``:

* ``forward(batch) -> (loss, logs)``: the training loss on a batch of cached backbone
  features and normalised targets;
* ``predict_action_chunk(features, stage, previous=, local_features=) -> ModelOutput``:
  normalised chunks for a batch of feature maps (and, for a model with a
  ``previous_frame_gap``, the maps of the earlier frames; with ``local_source: "roi"``,
  the ROI crop's maps), with what there is to visualise.

The trainer and the inference ``Policy`` (backbone + model + normalisation, which is the
closed-loop ``microhook.control.Controller``) call these two methods only, whatever the
method.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import nn

from microhook.policy.configuration_microhook import PolicyConfig

Batch = dict[str, torch.Tensor]
"""A training batch: ``features`` (B, C, H, W) float32, ``actions`` (B, k, 3) normalised
chunks, ``mask`` (B, k) bool (valid steps), ``progress`` (B,) eq. 6 labels, ``stage`` (B,)
int64 (0 coarse alignment, 1 fine alignment, 2 threading); for a model whose config has a
``previous_frame_gap``, also ``previous_features`` (B, C, H, W): the map of the frame that
many cycles earlier in the same episode (clamped to its first frame); with
``local_source: "roi"`` also ``local_features`` (B, C, g, g), the ROI crop's map
(``policy.roi``)."""


@dataclass
class ModelOutput:
    """A batch of predictions: normalised chunks, and per-row visualisation (None where
    the method has none)."""

    chunk: torch.Tensor
    """(B, k, 3) normalised cumulative displacements."""
    stage: torch.Tensor | None = None
    """(B,) int64: HLF's stage per row after this call."""
    progress: torch.Tensor | None = None
    """(B,) predicted progress p (eq. 6 units)."""
    attention: torch.Tensor | None = None
    """(B, H, W) object attention A^L."""
    centroid: torch.Tensor | None = None
    """(B, 2) centre (x, y) of the ACGL crops in token units."""
    w_global: torch.Tensor | None = None
    """(B,) modulation weight of the global coarse tokens."""
    w_local: torch.Tensor | None = None
    """(B,) modulation weight of the local fine tokens."""
    global_tokens: torch.Tensor | None = None
    """(B, 64, D) F_GC before modulation."""
    local_tokens: torch.Tensor | None = None
    """(B, 121, D) F_LF before modulation."""


class PolicyModel(nn.Module, ABC):
    """A method's trainable head on the (frozen, cached) backbone's feature map."""

    config: PolicyConfig
    visual_tokens: int
    """Visual tokens ACT reads per call (HLF: one stage policy's)."""

    @abstractmethod
    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss of ``batch`` (see ``Batch``) and its parts, for the logs."""

    @abstractmethod
    def predict_action_chunk(
        self,
        features: torch.Tensor,
        stage: torch.Tensor | None = None,
        *,
        previous: torch.Tensor | None = None,
        local_features: torch.Tensor | None = None,
    ) -> ModelOutput:
        """Chunks for (B, C, H, W) ``features``. ``stage`` is each row's stage so far
        (B,) int64 (HLF only; None: 0); other methods ignore it. ``previous`` is the map
        of each row's frame ``config.previous_frame_gap`` cycles earlier (models with a
        gap only; the others ignore it). ``local_features`` (B, C, g, g) is the ROI
        crop's map (MicroHookACT with ``local_source: "roi"`` only)."""
