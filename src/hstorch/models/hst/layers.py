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


class Dropout(nn.Module):
    """Inverted dropout drawing one random byte per element: ``p`` is rounded to a multiple of 1/256.

    The same job as :class:`torch.nn.Dropout`, about four times faster on a CPU, where the Bernoulli
    sampler draws a full random word per element (the largest single cost of a training step before).
    The bytes come from torch's default generator, so ``torch.manual_seed`` and RNG-state checkpoints
    cover them.
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.threshold = round(p * 256)  # a byte below this is dropped
        self.p = self.threshold / 256

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.threshold == 0:
            return x
        n = x.numel()
        # every bit random: the default random_() range leaves the top bit of each word 0
        words = torch.empty((n + 7) // 8, dtype=torch.int64, device=x.device).random_(-2 ** 63, 2 ** 63 - 1)
        keep = words.view(torch.uint8)[:n].view(x.shape) >= self.threshold
        return x * keep * (1.0 / (1.0 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"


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
        if mask is not None:  # [N, 1|L, S]: a key-only mask stays unexpanded along the queries
            mask = safe_key_mask(mask.expand(N, mask.shape[-2], S)).unsqueeze(1)  # [N, 1, 1|L, S]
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
        self.drop = Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor | None = None, mask: torch.Tensor | None = None
                ) -> torch.Tensor:
        x = self.norm1(q + self.drop(self.attn(q, q if kv is None else kv, mask)))
        return self.norm2(x + self.drop(self.ff(x)))
