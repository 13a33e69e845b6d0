"""Motion prior (``HSTConfig.motion_prior``, ours): per agent, one trajectory per mode from its own history.

A small MLP reads an agent's observed positions relative to its last observed one, in its heading frame
(zero where missing, with the presence of each step), and gives every mode a trajectory of its own,
``[F, M, 2]`` metres from the anchor in the heading frame. ``hstorch.train.prior`` fits it before the
network is trained (winner-takes-all on the distance to the training futures) and it stays fixed after:
the rest of the network learns each mode's correction for what the prior cannot see (the other agents,
the scene), and the mode weights. Where the fixed mode anchors give every agent the same fan of ways to
deviate from walking straight on, the prior bends, stretches and turns the fan with the agent's own
recent motion. With ``prior_neighbours`` K > 0 it also reads the K agents nearest to the agent at their
last observed positions: each one's position and velocity relative to the agent's, in the agent's heading
frame (clipped to +-20 m and +-20 m per step), and a flag that it is there (fewer agents than K leave zeros);
with ``prior_neighbours_max_seen`` n, only agents with at most n observed history steps read them (zeros
for the others), so that a whole history is read as without neighbours.
Not the paper's model.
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


NEIGHBOUR_CLIP = 20.0  # metres (positions) and metres per step (velocities)


def nearest_neighbours(last: torch.Tensor, velocity: torch.Tensor, direction: torch.Tensor, k: int) -> torch.Tensor:
    """``[B, A, k, 5]``: per agent, the ``k`` other agents nearest to its last observed position ``last``
    ``[B, A, 2]`` (NaN: never observed, never a neighbour), nearest first: their position and velocity
    (``velocity`` ``[B, A, 2]``, per step) relative to the agent's in its heading frame ``direction``
    ``[B, A, 2]``, clipped to +-NEIGHBOUR_CLIP, then 1; zeros where there are fewer than ``k`` (all zeros
    for an agent never observed)."""
    B, A = last.shape[:2]
    seen = torch.isfinite(last).all(-1)  # [B, A]
    pos = torch.where(seen[..., None], last, torch.zeros_like(last))
    vel = torch.nan_to_num(velocity)
    rel = pos[:, None, :, :] - pos[:, :, None, :]  # [B, A, A, 2]: agent j seen from agent i
    far = torch.full((), 1e9, dtype=last.dtype, device=last.device)
    self_ = torch.eye(A, dtype=torch.bool, device=last.device)
    dist = torch.where(seen[:, None, :] & ~self_, torch.linalg.vector_norm(rel, dim=-1), far)  # [B, A, A]
    # k far dummies after the agents, so that top-k always has k to choose from, whatever A is
    dist = torch.cat([dist, far.expand(B, A, k)], -1)  # [B, A, A + k]
    d, idx = torch.topk(dist, k, dim=-1, largest=False)  # [B, A, k], nearest first
    there = ((d < 1e8) & seen[..., None])[..., None]  # [B, A, k, 1]; an agent never seen has none
    zeros = torch.zeros(B, A, k, 2, dtype=last.dtype, device=last.device)
    rel = torch.cat([rel, zeros], 2)  # [B, A, A + k, 2]
    others = torch.cat([vel[:, None].expand(B, A, A, 2), zeros], 2)  # [B, A, A + k, 2]
    pick = idx[..., None].expand(B, A, k, 2)
    r_pos = heading_turn(torch.gather(rel, 2, pick), direction)  # [B, A, k, 2]
    r_vel = heading_turn(torch.gather(others, 2, pick) - vel[:, :, None], direction)  # [B, A, k, 2]
    feats = torch.cat([r_pos.clamp(-NEIGHBOUR_CLIP, NEIGHBOUR_CLIP), r_vel.clamp(-NEIGHBOUR_CLIP, NEIGHBOUR_CLIP),
                       torch.ones_like(r_pos[..., :1])], -1)  # [B, A, k, 5]
    return torch.where(there, feats, torch.zeros_like(feats))


class MotionPrior(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        H, F, M, w = cfg.num_hist, cfg.num_future, cfg.num_modes, cfg.prior_width
        self.num_future, self.num_modes, self.neighbours = F, M, cfg.prior_neighbours
        self.neighbours_max_seen = cfg.prior_neighbours_max_seen
        self.net = nn.Sequential(nn.Linear(3 * H + 5 * self.neighbours, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(),
                                 nn.Linear(w, F * M * 2))
        self.requires_grad_(False)  # fitted before training (hstorch.train.prior), then held fixed
        # mirroring a scene across an agent's heading flips the y of every input position and velocity
        sign = [1.0, -1.0] * H + [1.0] * H + [1.0, -1.0, 1.0, -1.0, 1.0] * self.neighbours
        self.register_buffer("mirror_sign", torch.tensor(sign), persistent=False)  # [3H + 5K]

    def inputs(self, history: torch.Tensor, last: torch.Tensor, direction: torch.Tensor,
               velocity: torch.Tensor) -> torch.Tensor:
        """``[B, A, 3H + 5K]``: the observed positions ``history`` ``[B, A, H, 2]`` relative to ``last``
        ``[B, A, 2]`` in the heading frame ``direction`` ``[B, A, 2]``, zero where missing, then each step's
        presence, then the K nearest agents (:func:`nearest_neighbours`; ``velocity`` ``[B, A, 2]`` per step;
        zeros for agents with more than ``prior_neighbours_max_seen`` observed steps)."""
        seen = torch.isfinite(history).all(-1)  # [B, A, H]
        rel = heading_turn(torch.nan_to_num(history - torch.nan_to_num(last)[:, :, None]), direction)
        rel = torch.where(seen[..., None], rel, torch.zeros_like(rel))  # [B, A, H, 2]
        parts = [rel.flatten(2), seen.to(rel.dtype)]
        if self.neighbours:
            near = nearest_neighbours(last, velocity, direction, self.neighbours)  # [B, A, K, 5]
            if self.neighbours_max_seen is not None:  # only people with short histories read them
                short = seen.sum(-1) <= self.neighbours_max_seen  # [B, A]
                near = torch.where(short[..., None, None], near, torch.zeros_like(near))
            parts.append(near.flatten(2))  # [B, A, 5K]
        return torch.cat(parts, -1)

    def forward(self, history: torch.Tensor, last: torch.Tensor, direction: torch.Tensor,
                velocity: torch.Tensor) -> torch.Tensor:
        """Each mode's trajectory ``[B, A, F, M, 2]`` in the heading frame, metres from the anchor."""
        B, A = history.shape[:2]
        x = self.inputs(history.float(), last.float(), direction.float(), velocity.float())  # [B, A, 3H + 5K]
        with torch.autocast(x.device.type, enabled=False):  # metres in float32, as the head's
            out = self.net(x)
        return out.view(B, A, self.num_modes, self.num_future, 2).transpose(2, 3)  # [B, A, F, M, 2]
