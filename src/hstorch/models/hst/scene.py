"""Scene encoders (Figure 3, scene context) and the cross-attention of agent tokens to them.

* :class:`PointCloudEncoder`: the xy of each point (scene frame, centred like the agents), every
  coordinate sinusoidally embedded; no learned weights; one token per point. NaN points are padding. For a
  flow-field memory (``HSTConfig.scene_memory_flow``) the points are arrows, tails then heads, and a small
  learned layer adds each arrow's velocity to its tail's token.
* :class:`GridEncoder`: an occupancy grid ``[B, C, H, W]`` through a small conv stack; one token per
  output cell, plus a sinusoid of the cell centre's xy.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import HSTConfig
from .features import geometric_frequencies, sinusoidal
from .layers import TransformerLayer


class PointCloudEncoder(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.register_buffer("freqs", geometric_frequencies(cfg.hidden // 4, cfg.pos_max_freq, cfg.pos_min_freq),
                             persistent=False)
        self.flow_seconds = float(cfg.scene_memory_flow)
        self.flow = nn.Sequential(nn.Linear(2, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden)) \
            if self.flow_seconds else None

    def forward(self, points: torch.Tensor, origin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points ``[B, P, 2]`` (NaN = padding; with a flow field ``[B, 2P, 2]``, tails then heads), origin
        ``[B, 2]`` -> tokens ``[B, P, h]``, mask ``[B, P]``."""
        heads = None
        if self.flow is not None:
            if points.shape[1] % 2:
                raise ValueError(f"a flow-field memory comes as [B, 2P, 2] arrows, got {tuple(points.shape)}")
            points, heads = points.chunk(2, dim=1)  # [B, P, 2] each
        valid = torch.isfinite(points).all(-1)
        xy = torch.where(valid[..., None], points - origin[:, None], torch.zeros_like(points))
        tokens = sinusoidal(xy.float(), self.freqs.float()).flatten(-2)  # [B, P, 2, h/2] -> [B, P, h]
        if heads is not None:  # each arrow's velocity (m/s; 0 where unknown)
            arrow = torch.nan_to_num(torch.where(valid[..., None], heads - points, 0.0)) / self.flow_seconds
            tokens = tokens + self.flow(arrow.float())  # [B, P, h]
        return tokens, valid


class GridEncoder(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        h = cfg.hidden
        self.conv = nn.Sequential(
            nn.Conv2d(cfg.grid_channels, h // 2, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(h // 2, h, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(h, h, 3, stride=2, padding=1))
        self.register_buffer("freqs", geometric_frequencies(h // 4, cfg.pos_max_freq, cfg.pos_min_freq),
                             persistent=False)

    def forward(self, grid: torch.Tensor, grid_origin: torch.Tensor, resolution: float, origin: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """grid ``[B, C, H, W]`` (row = y, column = x), grid_origin ``[B, 2]``: xy of cell (0, 0)'s corner."""
        feat = self.conv(grid)  # [B, h, H', W']
        B, h, Hp, Wp = feat.shape
        cell = resolution * grid.shape[-1] / Wp, resolution * grid.shape[-2] / Hp
        ys, xs = torch.meshgrid(torch.arange(Hp, device=grid.device), torch.arange(Wp, device=grid.device),
                                indexing="ij")
        centres = torch.stack([(xs + 0.5) * cell[0], (ys + 0.5) * cell[1]], -1).reshape(1, Hp * Wp, 2)
        centres = centres.float() + grid_origin[:, None].float() - origin[:, None].float()  # [B, H'W', 2]
        tokens = feat.flatten(2).transpose(1, 2) + sinusoidal(centres, self.freqs.float()).flatten(-2).to(feat.dtype)
        return tokens, torch.ones(B, Hp * Wp, dtype=torch.bool, device=grid.device)


class SceneCrossAttention(nn.Module):
    """Agent tokens (every agent, step and mode) attend to the scene tokens."""

    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.layer = TransformerLayer(cfg.hidden, cfg.ff, cfg.heads, cfg.stack_head_dim, cfg.dropout,
                                      attn_dropout=cfg.attn_dropout)

    def forward(self, x: torch.Tensor, scene: torch.Tensor, scene_mask: torch.Tensor) -> torch.Tensor:
        B, A, T, M, h = x.shape
        y = self.layer(x.reshape(B, A * T * M, h), scene, scene_mask[:, None, :])
        return y.view(B, A, T, M, h)
