"""Multimodality induction: repeat the tokens M times, tell the copies apart with learned mode identifiers,
and infer one set of mixture logits for the whole scene (the mode identifiers attend over every
agent/time/mode token)."""

from __future__ import annotations

import torch
from torch import nn

from .config import HSTConfig
from .layers import Dropout, FeedForward, MultiHeadAttention


class MultimodalityInduction(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.num_modes = cfg.num_modes
        self.modes = nn.Parameter(torch.empty(cfg.num_modes, cfg.hidden).uniform_(-1, 1))  # [M, h]
        self.norm1, self.norm2 = nn.LayerNorm(cfg.hidden), nn.LayerNorm(cfg.hidden)
        self.ff = FeedForward(cfg.hidden, cfg.ff)
        self.drop = Dropout(cfg.dropout)
        self.logit_attn = MultiHeadAttention(cfg.hidden, cfg.heads, cfg.stack_head_dim, cfg.attn_dropout)
        self.logit_norm = nn.LayerNorm(cfg.hidden)
        self.logit_ff = FeedForward(cfg.hidden, cfg.ff, out=1)

    def forward(self, x: torch.Tensor, agent_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x ``[B, A, T, 1, h]`` -> tokens ``[B, A, T, M, h]`` and scene-level logits ``[B, M]``."""
        B, A, T, _, h = x.shape
        M = self.num_modes
        rep = x.expand(B, A, T, M, h)  # [B, A, T, M, h]
        y = self.norm1(rep + self.modes)
        y = self.norm2(rep + self.drop(self.ff(y)))  # [B, A, T, M, h]
        keys = y.reshape(B, A * T * M, h)
        mask = agent_mask.repeat_interleave(T * M, dim=1)[:, None, :]  # [B, 1, ATM]
        if M * self.logit_attn.heads <= self.logit_attn.heads * self.logit_attn.head_dim:  # few modes: fold
            z = self.logit_attn.learned_query(self.modes, keys, mask)  # [B, M, h]
        else:
            z = self.logit_attn(self.modes.expand(B, M, h), keys, mask)  # [B, M, h]
        logits = self.logit_ff(self.logit_norm(z)).squeeze(-1)  # [B, M]
        return y, logits
