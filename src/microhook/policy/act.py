"""ACT: the action-chunking transformer with its CVAE (Zhao et al. 2023), for 3D moves.

Training: a small transformer encodes [CLS, a_1..a_k] of the ground-truth chunk into a
Gaussian latent z (padded steps masked out). Inference: z = 0. The main encoder reads
[z token, visual tokens]; the decoder's k learned queries attend to it and a linear head
gives the chunk. No robot state is an input: the chunk is relative motion (paper eq. 1).
"""

from __future__ import annotations

import torch
from torch import nn


def _set_attention_dropout(module: nn.Module, p: float) -> None:
    """Dropout on the attention weights only (the residual and feed-forward dropout stay).

    On a CPU, sampling a mask over every (query, key) pair costs more than the attention
    itself, so the cpu preset turns this one off."""
    for child in module.modules():
        if isinstance(child, nn.MultiheadAttention):
            child.dropout = p


def _encoder(
    dim: int, heads: int, ff: int, dropout: float, attention_dropout: float, layers: int
) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(dim, heads, ff, dropout, batch_first=True)
    _set_attention_dropout(layer, attention_dropout)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ACT(nn.Module):
    """CVAE + transformer encoder/decoder + chunk head."""

    def __init__(
        self,
        dim: int,
        chunk: int,
        encoder_layers: int,
        decoder_layers: int,
        heads: int,
        feedforward: int,
        dropout: float,
        latent_dim: int,
        cvae_layers: int,
        action_dim: int = 3,
        attention_dropout: float | None = None,
    ) -> None:
        super().__init__()
        attention_dropout = dropout if attention_dropout is None else attention_dropout
        self.latent_dim = latent_dim
        self.action_in = nn.Linear(action_dim, dim)
        self.cls = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.cvae_pos = nn.Parameter(torch.randn(1, chunk + 1, dim) * 0.02)
        self.cvae_encoder = _encoder(
            dim, heads, feedforward, dropout, attention_dropout, cvae_layers
        )
        self.to_latent = nn.Linear(dim, 2 * latent_dim)
        self.latent_in = nn.Linear(latent_dim, dim)
        self.latent_pos = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.encoder = _encoder(dim, heads, feedforward, dropout, attention_dropout, encoder_layers)
        decoder_layer = nn.TransformerDecoderLayer(
            dim, heads, feedforward, dropout, batch_first=True
        )
        _set_attention_dropout(decoder_layer, attention_dropout)
        self.decoder = nn.TransformerDecoder(decoder_layer, decoder_layers)
        self.queries = nn.Parameter(torch.randn(1, chunk, dim) * 0.02)
        self.head = nn.Linear(dim, action_dim)

    def encode_latent(
        self, actions: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar) of q(z | chunk); ``mask`` (B, k) is True on valid steps."""
        b = actions.shape[0]
        tokens = torch.cat([self.cls.expand(b, -1, -1), self.action_in(actions)], dim=1)
        pad = torch.cat([torch.zeros_like(mask[:, :1]), ~mask], dim=1)
        encoded = self.cvae_encoder(tokens + self.cvae_pos, src_key_padding_mask=pad)
        mu, logvar = self.to_latent(encoded[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def forward(
        self,
        visual: torch.Tensor,
        actions: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """``visual`` (B, N, D) tokens with position embeddings -> (chunk (B, k, 3), mu,
        logvar); mu and logvar are None at inference (no ``actions``)."""
        b = visual.shape[0]
        if actions is not None:
            if mask is None:
                mask = torch.ones(actions.shape[:2], dtype=torch.bool, device=actions.device)
            mu, logvar = self.encode_latent(actions, mask)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            mu = logvar = None
            z = visual.new_zeros(b, self.latent_dim)
        latent = self.latent_in(z)[:, None] + self.latent_pos
        memory = self.encoder(torch.cat([latent, visual], dim=1))
        out = self.decoder(self.queries.expand(b, -1, -1), memory)
        return self.head(out), mu, logvar


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(q(z|x) || N(0, I)) summed over latent dimensions, mean over the batch (as ACT)."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()
