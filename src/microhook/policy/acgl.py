"""Attention-centred global-local (ACGL) features and the progress modulation (eq. 7-8).

Both crops are centred on the attention centroid (or its peak, ``crop_centre``) and zero
padded beyond the map:

* global coarse: a window of F's own size, average-pooled to ``pool x pool`` (64 tokens);
* local fine: a ``local x local`` window at full resolution (121 tokens), or, with
  ``local_source: "roi"``, the central window of a finer map of a crop of the frame at
  the crop centre (``policy.roi``).

Crops are sampled bilinearly at the (continuous) centroid, which for an integer centroid
equals an integer crop; the centroid is detached (where to look is decided by the
attention map, what is seen trains the features). Each crop gets a learned 2D position
embedding, then is flattened.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def centred_crop(features: torch.Tensor, centre: torch.Tensor, size: int) -> torch.Tensor:
    """(B, C, size, size) window of ``features`` (B, C, H, W) centred on ``centre`` (B, 2)
    in token units (x, y), zero outside the map."""
    b, _, h, w = features.shape
    offsets = torch.arange(size, dtype=features.dtype, device=features.device) - (size - 1) / 2
    xs = centre[:, 0:1] + offsets  # (B, size) token coordinates of the window's cells
    ys = centre[:, 1:2] + offsets
    # grid_sample wants [-1, 1] over the map's extent (align_corners=False convention).
    gx = (2.0 * xs / w - 1.0)[:, None, :].expand(b, size, size)
    gy = (2.0 * ys / h - 1.0)[:, :, None].expand(b, size, size)
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class ACGL(nn.Module):
    """Global coarse and local fine tokens around the attention centroid."""

    def __init__(self, dim: int, grid: tuple[int, int], pool: int = 8, local: int = 11) -> None:
        super().__init__()
        self.grid = grid
        self.pool = pool
        self.local = local
        self.global_pos = nn.Parameter(torch.randn(pool * pool, dim) * 0.02)
        self.local_pos = nn.Parameter(torch.randn(local * local, dim) * 0.02)

    def forward(
        self, attentive: torch.Tensor, centroid: torch.Tensor, local_map: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``attentive`` F (B, D, H, W) -> (global (B, pool^2, D), local (B, local^2, D)).
        With ``local_map`` (B, D, g, g), a map already centred where to look (the ROI
        crop's), the local tokens are its central window instead of F's at the centroid."""
        h, w = self.grid
        centre = centroid.detach()
        window = centred_crop(attentive, centre, max(h, w))
        coarse = F.adaptive_avg_pool2d(window, self.pool).flatten(2).transpose(1, 2)
        if local_map is None:
            fine = centred_crop(attentive, centre, self.local)
        else:
            g_h, g_w = local_map.shape[-2:]
            middle = local_map.new_tensor([g_w / 2.0, g_h / 2.0]).expand(len(local_map), 2)
            fine = centred_crop(local_map, middle, self.local)
        return coarse + self.global_pos, fine.flatten(2).transpose(1, 2) + self.local_pos


class ProgressHead(nn.Module):
    """MLP from the object slot to the action progress p (eq. 6 units)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1))

    def forward(self, slot: torch.Tensor) -> torch.Tensor:
        return self.mlp(slot).squeeze(-1)


def modulation_weights(
    progress: torch.Tensor, delta: float, tau: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7: w_L = sigmoid((p - delta) / tau), w_G = 1 - w_L."""
    w_local = torch.sigmoid((progress - delta) / tau)
    return 1.0 - w_local, w_local
