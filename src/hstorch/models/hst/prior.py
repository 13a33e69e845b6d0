"""Motion prior (``HSTConfig.motion_prior``, ours): per agent, one trajectory per mode from its own history.

A small MLP reads an agent's observed positions relative to its last observed one, in its heading frame
(zero where missing, with the presence of each step), and gives every mode a trajectory of its own,
``[F, M, 2]`` metres from the anchor in the heading frame. ``hstorch.train.prior`` fits it before the
network is trained (winner-takes-all on the distance to the training futures) and it stays fixed after:
the rest of the network learns each mode's correction for what the prior cannot see (the other agents,
the scene), and the mode weights. Where the fixed mode anchors give every agent the same fan of ways to
deviate from walking straight on, the prior bends, stretches and turns the fan with the agent's own
recent motion. Not the paper's model.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import HSTConfig


def heading_turn(v: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """``v`` ``[B, A, ..., 2]`` in the frame whose x axis points along ``direction`` ``[B, A, 2]`` (unit)."""
    shape = (*direction.shape[:2],) + (1,) * (v.dim() - 3)
    c, s = direction[..., 0].reshape(shape), direction[..., 1].reshape(shape)
    return torch.stack([c * v[..., 0] + s * v[..., 1], c * v[..., 1] - s * v[..., 0]], -1)


class MotionPrior(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        H, F, M, w = cfg.num_hist, cfg.num_future, cfg.num_modes, cfg.prior_width
        self.num_future, self.num_modes = F, M
        self.net = nn.Sequential(nn.Linear(3 * H, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(), nn.Linear(w, F * M * 2))
        self.requires_grad_(False)  # fitted before training (hstorch.train.prior), then held fixed

    @staticmethod
    def inputs(history: torch.Tensor, last: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        """``[B, A, 3H]``: the observed positions ``history`` ``[B, A, H, 2]`` relative to ``last`` ``[B, A, 2]``
        in the heading frame ``direction`` ``[B, A, 2]``, zero where missing, then each step's presence."""
        seen = torch.isfinite(history).all(-1)  # [B, A, H]
        rel = heading_turn(torch.nan_to_num(history - torch.nan_to_num(last)[:, :, None]), direction)
        rel = torch.where(seen[..., None], rel, torch.zeros_like(rel))  # [B, A, H, 2]
        return torch.cat([rel.flatten(2), seen.to(rel.dtype)], -1)

    def forward(self, history: torch.Tensor, last: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        """Each mode's trajectory ``[B, A, F, M, 2]`` in the heading frame, metres from the anchor."""
        B, A = history.shape[:2]
        x = self.inputs(history.float(), last.float(), direction.float())  # [B, A, 3H]
        with torch.autocast(x.device.type, enabled=False):  # metres in float32, as the head's
            out = self.net(x)
        return out.view(B, A, self.num_modes, self.num_future, 2).transpose(2, 3)  # [B, A, F, M, 2]
