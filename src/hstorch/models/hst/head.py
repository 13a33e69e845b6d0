"""Prediction head: one linear layer per (agent, step, mode) to a 2-D mean and a lower-triangular 2 x 2
Cholesky factor whose diagonal is ``elu(x) + 1 + 1e-6``, bounded to [min_std, max_std], with each mode's
fixed trajectory added to its means (``mode_anchors``); and the rotation of such Gaussians out of an
agent's heading frame (``head_frame='heading'``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import HSTConfig


class PredictionHead(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.proj = nn.Linear(cfg.hidden, 5)
        if cfg.motion_prior:  # the means start as the motion prior's trajectories, unchanged
            with torch.no_grad():
                self.proj.weight[:2].zero_()
                self.proj.bias[:2].zero_()
        self.min_std, self.max_std = cfg.min_std, cfg.max_std
        # each mode's own trajectory [F, M, 2] (hstorch.train.anchors fits it before training), or none
        self.mode_anchors: torch.Tensor | None
        self.register_buffer("mode_anchors", torch.zeros(cfg.num_future, cfg.num_modes, 2)
                             if cfg.mode_anchors else None)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x ``[B, A, F, M, h]`` -> mean ``[B, A, F, M, 2]`` and Cholesky factor ``[B, A, F, M, 2, 2]``."""
        with torch.autocast(x.device.type, enabled=False):  # float32 even under bf16 autocast: metres need it
            out = self.proj(x.float())
        mean = out[..., :2]
        if self.mode_anchors is not None:
            mean = mean + self.mode_anchors  # [B, A, F, M, 2] + [F, M, 2]
        d1, off, d2 = out[..., 2], out[..., 3], out[..., 4]
        d1 = (F.elu(d1) + 1 + 1e-6).clamp(self.min_std, self.max_std)
        d2 = (F.elu(d2) + 1 + 1e-6).clamp(self.min_std, self.max_std)
        off = off.clamp(-self.max_std, self.max_std)
        zero = torch.zeros_like(d1)
        tril = torch.stack([torch.stack([d1, zero], -1), torch.stack([off, d2], -1)], -2)
        return mean, tril


def rotate_gaussians(mean: torch.Tensor, tril: torch.Tensor,
                     direction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians given in frames whose x axis points along ``direction``, in the outer frame.

    mean ``[B, A, F, M, 2]``, tril ``[B, A, F, M, 2, 2]`` (lower-triangular Cholesky factors), direction
    ``[B, A, 2]`` unit vectors (cos, sin). Returns the rotated means and the lower-triangular Cholesky
    factor of the rotated covariance R L L^T R^T, in closed form: for N = R L, l11 = |row 0 of N|,
    l21 = <row 1, row 0> / l11, l22 = det(L) / l11.
    """
    c, s = (direction[:, :, None, None, i] for i in (0, 1))  # [B, A, 1, 1]
    mx, my = mean[..., 0], mean[..., 1]
    mean = torch.stack([c * mx - s * my, s * mx + c * my], -1)
    d1, off, d2 = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]
    n00, n01 = c * d1 - s * off, -s * d2  # N = R L
    n10, n11 = s * d1 + c * off, c * d2
    l11 = torch.sqrt(n00 * n00 + n01 * n01)
    l21 = (n10 * n00 + n11 * n01) / l11
    l22 = d1 * d2 / l11
    zero = torch.zeros_like(l11)
    tril = torch.stack([torch.stack([l11, zero], -1), torch.stack([l21, l22], -1)], -2)
    return mean, tril
