"""The attention blocks of the stack, all on tokens ``[B, A, T, M, h]`` (M = 1 before multimodality).

* :class:`FullSelfAttention`: every agent-timestep attends to every agent-timestep (per mode).
* :class:`FactorizedSelfAttention`: a time-axis then an agent-axis layer, as in Scene Transformer.
* :class:`ModeSelfAttention`: attention across the modes of each agent-timestep.
* :class:`DistanceBias`: a learned score bias per head from the distances between agents (optional).

Keys of agents with no observed history (padding) are masked everywhere. With ``interaction=False``
an agent attends only to its own tokens. ``first_query`` lets the last layer that needs every token as a
key compute its output for the future steps only (what the head needs).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import HSTConfig
from .layers import TransformerLayer, attention_mask


def _layer(cfg: HSTConfig, few_keys: bool = False) -> TransformerLayer:
    return TransformerLayer(cfg.hidden, cfg.ff, cfg.heads, cfg.stack_head_dim, cfg.dropout,
                            attn_dropout=cfg.attn_dropout, few_keys=few_keys, norm_first=cfg.norm_first)


class FullSelfAttention(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.layer = _layer(cfg)
        self.interaction = cfg.interaction

    def forward(self, x: torch.Tensor, agent_mask: torch.Tensor, first_query: int = 0,
                masks: dict | None = None, bias: torch.Tensor | None = None) -> torch.Tensor:
        """x ``[B, A, T, M, h]``; only steps ``first_query..T-1`` are returned (all of them are keys).

        ``masks``: a dict shared by the layers of one forward pass; a mask is built once per shape.
        ``bias``: ``[B, heads, A, A]`` added to the scores between agents' tokens (:class:`DistanceBias`).
        """
        B, A, T, M, h = x.shape
        Tq = T - first_query
        kv = x.permute(0, 3, 1, 2, 4).reshape(B * M, A * T, h)  # [BM, AT, h]
        q = kv if not first_query else x[:, :, first_query:].permute(0, 3, 1, 2, 4).reshape(B * M, A * Tq, h)
        key = (T, M, Tq if not self.interaction else 0, bias is not None)
        mask = None if masks is None else masks.get(key)
        if mask is None:
            mask = agent_mask.repeat_interleave(T, dim=1)[:, None, :]  # [B, 1, AT]
            if not self.interaction:
                agent = torch.arange(A, device=x.device)
                mask = mask & (agent.repeat_interleave(Tq)[:, None] == agent.repeat_interleave(T)[None, :])
            mask = attention_mask(mask.repeat_interleave(M, dim=0))  # [BM, 1, 1|ATq, AT]
            if bias is not None:  # scores + bias where attended, -inf elsewhere
                scores = bias.repeat_interleave(Tq, dim=2).repeat_interleave(T, dim=3)  # [B, heads, ATq, AT]
                scores = scores.repeat_interleave(M, dim=0).to(x.dtype)  # [BM, heads, ATq, AT]
                mask = scores.masked_fill(~mask, float("-inf"))
            if masks is not None:
                masks[key] = mask
        y = self.layer(q, kv, mask=mask)
        return y.view(B, M, A, Tq, h).permute(0, 2, 3, 1, 4)


class DistanceBias(nn.Module):
    """``[B, heads, A, A]`` score biases from the distances between the agents' last observed positions:
    per head, a learned mix of ``exp(-d / s)`` for a few scales ``s`` (metres). The weights start at zero,
    so a new model attends as one without it."""

    SCALES = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)

    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.register_buffer("scales", torch.tensor(self.SCALES), persistent=False)
        self.mix = nn.Linear(len(self.SCALES), cfg.heads, bias=False)
        nn.init.zeros_(self.mix.weight)

    def forward(self, last: torch.Tensor) -> torch.Tensor:
        """last ``[B, A, 2]`` (NaN for an agent never observed: its keys are masked anyway)."""
        p = torch.nan_to_num(last.float())
        d = ((p[:, :, None] - p[:, None]).square().sum(-1) + 1e-12).sqrt()  # [B, A, A]; exportable, unlike cdist
        near = torch.exp(-d[..., None] / self.scales).to(self.mix.weight.dtype)  # [B, A, A, scales]
        return self.mix(near).permute(0, 3, 1, 2).float()  # [B, heads, A, A]


class FactorizedSelfAttention(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.time_layer = _layer(cfg)
        self.agent_layer = _layer(cfg) if cfg.interaction else None

    def forward(self, x: torch.Tensor, agent_mask: torch.Tensor, first_query: int = 0,
                masks: dict | None = None) -> torch.Tensor:
        """As :class:`FullSelfAttention`; its masks are cheap ``[BTM, 1, A]`` key masks, not cached."""
        B, A, T, M, h = x.shape
        Tq = T - first_query
        # time axis: each agent's own steps
        kv = x.permute(0, 1, 3, 2, 4).reshape(B * A * M, T, h)  # [BAM, T, h]
        q = kv[:, first_query:]
        x = self.time_layer(q, kv).view(B, A, M, Tq, h).permute(0, 1, 3, 2, 4)  # [B, A, Tq, M, h]
        if self.agent_layer is None:
            return x
        # agent axis: all agents at the same step
        seq = x.permute(0, 2, 3, 1, 4).reshape(B * Tq * M, A, h)  # [BTM, A, h]
        mask = agent_mask.repeat_interleave(Tq * M, dim=0)[:, None, :]  # [BTM, 1, A]
        y = self.agent_layer(seq, mask=mask)
        return y.view(B, Tq, M, A, h).permute(0, 3, 1, 2, 4)


class ModeSelfAttention(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.layer = _layer(cfg, few_keys=True)  # the keys are the M modes

    def forward(self, x: torch.Tensor, agent_mask: torch.Tensor) -> torch.Tensor:
        B, A, T, M, h = x.shape
        return self.layer(x.reshape(B * A * T, M, h)).view(B, A, T, M, h)
