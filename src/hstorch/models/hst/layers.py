"""The Transformer layer of Figure 3 (top right): multi-head attention, dense layers and post-LayerNorm."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def safe_key_mask(mask: torch.Tensor) -> torch.Tensor:
    """A boolean attention mask (True = attend) where a query with no valid key attends to every key.

    Such queries belong to padding agents; their (finite) outputs are never used, and without this
    the softmax over an empty set gives NaN.
    """
    return mask | ~mask.any(-1, keepdim=True)


class MultiHeadAttention(nn.Module):
    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float, kv_dim: int | None = None) -> None:
        super().__init__()
        self.heads, self.head_dim, self.dropout = heads, head_dim, dropout
        kv_dim = kv_dim or dim
        self.q = nn.Linear(dim, heads * head_dim)
        self.k = nn.Linear(kv_dim, heads * head_dim)
        self.v = nn.Linear(kv_dim, heads * head_dim)
        self.out = nn.Linear(heads * head_dim, dim)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """q ``[N, L, d]``, kv ``[N, S, d]``, mask broadcastable to ``[N, L, S]`` (True = attend)."""
        N, L, _ = q.shape
        S = kv.shape[1]
        qh = self.q(q).view(N, L, self.heads, self.head_dim).transpose(1, 2)  # [N, heads, L, hd]
        kh = self.k(kv).view(N, S, self.heads, self.head_dim).transpose(1, 2)
        vh = self.v(kv).view(N, S, self.heads, self.head_dim).transpose(1, 2)
        if mask is not None:
            mask = safe_key_mask(mask.expand(N, L, S)).unsqueeze(1)  # [N, 1, L, S]
        y = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(N, L, self.heads * self.head_dim))


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, ff: int, out: int | None = None) -> None:
        super().__init__(nn.Linear(dim, ff), nn.ReLU(), nn.Linear(ff, out or dim))


class TransformerLayer(nn.Module):
    """Post-LN Transformer layer: ``x = LN(q + MHA(q, kv)); x = LN(x + FF(x))``, dropout on both branches.

    Self-attention (SA) when ``kv`` is ``q``; cross-attention (XA) otherwise.
    """

    def __init__(self, dim: int, ff: int, heads: int, head_dim: int, dropout: float,
                 kv_dim: int | None = None, attn_dropout: float | None = None) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(dim, heads, head_dim, dropout if attn_dropout is None else attn_dropout, kv_dim)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ff = FeedForward(dim, ff)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor | None = None, mask: torch.Tensor | None = None
                ) -> torch.Tensor:
        x = self.norm1(q + self.drop(self.attn(q, q if kv is None else kv, mask)))
        return self.norm2(x + self.drop(self.ff(x)))
