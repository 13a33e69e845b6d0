"""Agent self-alignment (Figure 3, dark green): a learned query per timestep slot attends along the time
axis of each agent only, so that an agent's masked future tokens carry its own history and differ from
every other agent's, without an agent enumeration (permutation equivariance is kept)."""

from __future__ import annotations

import torch
from torch import nn

from .config import HSTConfig
from .layers import Dropout, FeedForward, MultiHeadAttention


class AgentSelfAlignment(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.empty(1, cfg.num_steps, cfg.hidden).uniform_(-1, 1))
        self.attn = MultiHeadAttention(cfg.hidden, cfg.heads, cfg.stack_head_dim, cfg.attn_dropout)
        self.norm1, self.norm2 = nn.LayerNorm(cfg.hidden), nn.LayerNorm(cfg.hidden)
        self.ff = FeedForward(cfg.hidden, cfg.ff)
        self.drop = Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
        """x ``[B, A, T, h]``; observed ``[B, A, T]`` (keys: the agent's observed steps)."""
        B, A, T, h = x.shape
        seq = x.reshape(B * A, T, h)
        y = self.attn(self.query.expand(B * A, T, h), seq, observed.reshape(B * A, 1, T))  # [BA, T, h]
        y = self.norm1(seq + self.drop(y))
        y = self.norm2(y + self.drop(self.ff(y)))
        return y.view(B, A, T, h)
