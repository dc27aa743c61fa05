"""Small building blocks: an MLP and a post-norm attention block with a key-validity mask."""

from __future__ import annotations

import torch
from torch import nn


def mlp(d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0) -> nn.Sequential:
    """Linear - ReLU - (dropout) - Linear."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(d_hidden, d_out))


class AttentionBlock(nn.Module):
    """Multi-head attention of ``query`` over ``context`` plus a feed-forward, each with a residual
    and LayerNorm (the transformer encoder layer, usable for self- or cross-attention).

    ``key_valid`` (B, M) bool marks the context tokens that may be attended to; every row must
    keep at least one valid key (callers keep the ego / current lane valid), so no NaN arises.
    """

    def __init__(self, d_model: int, heads: int, dropout: float, ff_mult: int = 2) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d_model, heads, dropout=dropout, batch_first=True)
        self.ff = mlp(d_model, ff_mult * d_model, d_model, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, context: torch.Tensor, key_valid: torch.Tensor) -> torch.Tensor:
        attended, _ = self.attn(query, context, context, key_padding_mask=~key_valid, need_weights=False)
        x = self.norm1(query + self.drop(attended))
        return self.norm2(x + self.drop(self.ff(x)))


def masked_max(x: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of ``x`` over ``dim`` where ``valid`` (broadcastable, without the feature axis) holds;
    zeros where no entry is valid."""
    valid = valid.unsqueeze(-1)
    filled = x.masked_fill(~valid, torch.finfo(x.dtype).min)
    pooled = filled.max(dim=dim).values
    return torch.where(valid.any(dim=dim), pooled, torch.zeros_like(pooled))
