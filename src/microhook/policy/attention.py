"""Action-supervised object attention (paper eq. 2-4) and the attention centroid.

One learnable slot queries the projected feature map H. Its attention is a sigmoid, not
a softmax (one slot has nothing to compete with), so A is a single-channel map in
[0, 1] that the action loss alone shapes. Layer norms on H and on the slot before the
projections follow Slot Attention (the paper is silent; they keep the dot products at a
stable scale).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class ObjectAttention(nn.Module):
    """L iterations of: A = sigmoid(Q K^T / sqrt(D)); u = A V / sum(A); s += MLP(GRU(s, u))."""

    def __init__(self, dim: int, iterations: int = 3) -> None:
        super().__init__()
        self.dim = dim
        self.iterations = iterations
        self.slot = nn.Parameter(torch.randn(dim) * dim**-0.5)
        self.norm_inputs = nn.LayerNorm(dim)
        self.norm_slot = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(dim, dim, bias=False)
        self.to_v = nn.Linear(dim, dim, bias=False)
        self.gru = nn.GRUCell(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))

    def attention(self, slot: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """Eq. 2: (B, N) sigmoid attention of the slot over the N positions."""
        q = self.to_q(self.norm_slot(slot))
        return torch.sigmoid(torch.einsum("bd,bnd->bn", q, keys) / math.sqrt(self.dim))

    def attend(self, slot: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Eq. 2 of a given ``slot`` (B, D) over other ``tokens`` (B, N, D) -> (B, N)
        (MicroHookACT weighs its ROI crop's tokens with the final slot's attention)."""
        return self.attention(slot, self.to_k(self.norm_inputs(tokens)))

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``tokens`` (B, N, D) -> (attention A^L (B, N), slot s^{L+1} (B, D))."""
        x = self.norm_inputs(tokens)
        keys, values = self.to_k(x), self.to_v(x)
        slot = self.slot.expand(tokens.shape[0], -1)
        for _ in range(self.iterations):
            attn = self.attention(slot, keys)
            # Eq. 3: aggregation normalised over the spatial positions.
            update = torch.einsum("bn,bnd->bd", attn, values) / (
                attn.sum(dim=1, keepdim=True) + 1e-6
            )
            # Eq. 4: GRU then a residual MLP.
            slot = slot + self.mlp(self.gru(update, slot))
        return attn, slot


def attention_centroid(attn: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, 2) centroid (x, y) of (B, H*W) attention maps, in token units (cell centres
    at 0.5, 1.5, ...)."""
    maps = attn.view(-1, height, width)
    ys = torch.arange(height, dtype=attn.dtype, device=attn.device) + 0.5
    xs = torch.arange(width, dtype=attn.dtype, device=attn.device) + 0.5
    total = maps.sum(dim=(1, 2)) + 1e-6
    x = (maps.sum(dim=1) * xs).sum(dim=1) / total
    y = (maps.sum(dim=2) * ys).sum(dim=1) / total
    return torch.stack([x, y], dim=1)


def attention_peak(attn: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, 2) centre (x, y) of the largest cell of (B, H*W) attention maps, in the
    token units of ``attention_centroid``."""
    index = attn.view(-1, height * width).argmax(dim=1)
    x = (index % width).to(attn.dtype) + 0.5
    y = torch.div(index, width, rounding_mode="floor").to(attn.dtype) + 0.5
    return torch.stack([x, y], dim=1)
