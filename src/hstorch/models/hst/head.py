"""Prediction head: one linear layer per (agent, step, mode) to a 2-D mean and a lower-triangular 2 x 2
Cholesky factor whose diagonal is ``elu(x) + 1 + 1e-6``, bounded to [min_std, max_std]."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import HSTConfig


class PredictionHead(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.proj = nn.Linear(cfg.hidden, 5)
        self.min_std, self.max_std = cfg.min_std, cfg.max_std

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x ``[..., h]`` -> mean ``[..., 2]`` and Cholesky factor ``[..., 2, 2]``."""
        with torch.autocast(x.device.type, enabled=False):  # float32 even under bf16 autocast: metres need it
            out = self.proj(x.float())
        mean = out[..., :2]
        d1, off, d2 = out[..., 2], out[..., 3], out[..., 4]
        d1 = (F.elu(d1) + 1 + 1e-6).clamp(self.min_std, self.max_std)
        d2 = (F.elu(d2) + 1 + 1e-6).clamp(self.min_std, self.max_std)
        off = off.clamp(-self.max_std, self.max_std)
        zero = torch.zeros_like(d1)
        tril = torch.stack([torch.stack([d1, zero], -1), torch.stack([off, d2], -1)], -2)
        return mean, tril
