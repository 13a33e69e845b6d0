"""Constant-velocity baselines behind the :class:`~hstorch.models.registry.Forecaster` interface.

Velocity is the last displacement: the difference of an agent's last two observed history positions,
divided by the steps between them (zero with a single observation). An agent whose last observation is
before the current step is extrapolated from that observation.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..data.dataset import SceneBatch
from ..prediction import Prediction
from .registry import register_model


def last_two_observed(history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """For ``history`` ``[B, A, H, 2]``: last and previous observed positions ``[B, A, 2]`` and their
    step indices ``[B, A]`` (-1 where there is none)."""
    B, A, H, _ = history.shape
    seen = torch.isfinite(history).all(-1)  # [B, A, H]
    t = torch.arange(H, device=history.device).expand(B, A, H)
    last = torch.where(seen, t, -1).max(-1).values  # [B, A]
    prev = torch.where(seen & (t < last[..., None]), t, -1).max(-1).values  # [B, A]
    safe = torch.nan_to_num(history)

    def at(i: torch.Tensor) -> torch.Tensor:
        return safe.gather(2, i.clamp(min=0)[..., None, None].expand(B, A, 1, 2)).squeeze(2)

    return at(last), at(prev), last, prev


def velocity_state(history: torch.Tensor, num_future: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Constant-velocity state of ``history`` ``[B, A, H, 2]``: the last observed position ``[B, A, 2]``,
    the velocity per step ``[B, A, 2]`` and the steps ahead of that position for each future step
    ``[B, A, F]``. Agents never observed get NaN positions."""
    H = history.shape[2]
    p_last, p_prev, last, prev = last_two_observed(history)
    gap = (last - prev).clamp(min=1).to(history.dtype)[..., None]
    vel = torch.where((prev >= 0)[..., None], (p_last - p_prev) / gap, torch.zeros_like(p_last))
    ahead = (H - 1 - last)[..., None] + torch.arange(1, num_future + 1, device=history.device)
    p_last = torch.where((last >= 0)[..., None], p_last, torch.full_like(p_last, math.nan))
    return p_last, vel, ahead.to(history.dtype)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on ``uint64`` values (wrapping arithmetic): nearby keys, far-apart outputs."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def keyed_normals(history: torch.Tensor, num_modes: int, seed: int = 0) -> torch.Tensor:
    """Two standard normal draws per agent and mode, ``[2, B, A, M]`` float64, that are a function of ``seed``
    and the agent's own ``history`` ``[B, A, H, 2]`` (its float32 values, NaN included) alone: a counter-based
    generator keyed by a hash of the track, so that the same agent-window gets the same draws in any batch."""
    x = history.detach().float().cpu()
    x = torch.where(torch.isnan(x), torch.full_like(x, math.nan), x + 0.0)  # one NaN, and -0.0 is 0.0
    with np.errstate(over="ignore"):
        bits = np.ascontiguousarray(x.numpy()).view(np.uint32).astype(np.uint64)
        key = np.full(bits.shape[:2], _mix(np.asarray([seed % 2**64], np.uint64) + _GOLDEN)[0], np.uint64)  # [B, A]
        for v in bits.reshape(*bits.shape[:2], -1).transpose(2, 0, 1):  # each of the H * 2 values
            key = _mix(key ^ (v + _GOLDEN))
        counter = key[..., None] + (np.arange(1, num_modes + 1, dtype=np.uint64) * _GOLDEN)  # [B, A, M]
        u1, u2 = ((((_mix(counter ^ np.uint64(k)) >> np.uint64(11)) + np.uint64(1)) * 2.0 ** -53)
                  for k in (0x5851F42D4C957F2D, 0x14057B7EF767814F))  # uniforms in (0, 1]
    r = np.sqrt(-2.0 * np.log(u1))  # Box-Muller: two independent normals from two uniforms
    return torch.from_numpy(np.stack([r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)]))


def constant_velocity(history: torch.Tensor, num_future: int) -> torch.Tensor:
    """[B, A, F, 2] constant-velocity extrapolation of ``history`` ``[B, A, H, 2]`` to steps H .. H+F-1."""
    p_last, vel, ahead = velocity_state(history, num_future)
    return p_last[:, :, None] + vel[:, :, None] * ahead[..., None]


def _isotropic_tril(shape: torch.Size, dt: float, sigma0: float, sigma_rate: float, dtype: torch.dtype,
                    device: torch.device) -> torch.Tensor:
    """[B, A, F, M, 2, 2] isotropic Cholesky factors whose std grows linearly with lead time."""
    B, A, F, M = shape
    lead = torch.arange(1, F + 1, dtype=dtype, device=device) * dt
    std = sigma0 + sigma_rate * lead  # [F]
    eye = torch.eye(2, dtype=dtype, device=device)
    return (std[:, None, None, None] * eye).expand(B, A, F, M, 2, 2).contiguous()


@register_model("constant-velocity")
class ConstantVelocity:
    """Deterministic constant velocity: one mode, an isotropic Gaussian of std ``sigma0 + sigma_rate * t``."""

    num_modes = 1

    def __init__(self, sigma0: float = 0.05, sigma_rate: float = 0.25) -> None:
        self.sigma0, self.sigma_rate = sigma0, sigma_rate

    def forecast(self, batch: SceneBatch) -> Prediction:
        hist = batch.history()
        means = constant_velocity(hist, batch.num_future).unsqueeze(3)  # [B, A, F, 1, 2]
        means = torch.nan_to_num(means)  # padding agents: any finite value, never scored
        B, A, F = means.shape[:3]
        tril = _isotropic_tril(torch.Size((B, A, F, 1)), batch.dt, self.sigma0, self.sigma_rate,
                               means.dtype, means.device)
        return Prediction(means, tril, torch.zeros(B, 1, dtype=means.dtype, device=means.device))


@register_model("constant-velocity-sampled")
class SampledConstantVelocity:
    """Constant velocity with sampled speed and heading noise: ``num_modes`` equally weighted modes.

    Mode m of agent a moves at ``speed * max(0, 1 + speed_std * e1)`` in the direction turned by
    ``heading_std * e2`` (e1, e2 standard normal per agent and mode, :func:`keyed_normals` of ``seed`` and
    the agent's observed history: an agent-window gets the same draws whatever its batch, its batch's size
    and order or the padding). Defaults were chosen on the ETH/UCY validation splits (docs/baselines.md).
    """

    def __init__(self, num_modes: int = 20, speed_std: float = 0.3, heading_std: float = 0.2,
                 sigma0: float = 0.05, sigma_rate: float = 0.15, seed: int = 0) -> None:
        if num_modes < 1:
            raise ValueError("num_modes must be >= 1")
        self.num_modes, self.speed_std, self.heading_std = num_modes, speed_std, heading_std
        self.sigma0, self.sigma_rate = sigma0, sigma_rate
        self.seed = seed

    def forecast(self, batch: SceneBatch) -> Prediction:
        hist = batch.history()
        B, A, H, _ = hist.shape
        F, M = batch.num_future, self.num_modes
        p_last, vel, ahead = velocity_state(hist, F)  # [B, A, 2], [B, A, 2], [B, A, F]
        e = keyed_normals(hist, M, self.seed).to(hist)  # [2, B, A, M]
        scale = (1 + self.speed_std * e[0]).clamp(min=0)  # [B, A, M]
        ang = self.heading_std * e[1]
        c, s = torch.cos(ang), torch.sin(ang)
        rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # [B, A, M, 2, 2]
        vel_m = torch.einsum("bamij,baj->bami", rot, vel) * scale[..., None]  # [B, A, M, 2]
        means = p_last[:, :, None, None] + vel_m[:, :, None] * ahead[..., None, None]  # [B, A, F, M, 2]
        means = torch.nan_to_num(means)  # padding agents: any finite value, never scored
        tril = _isotropic_tril(torch.Size((B, A, F, M)), batch.dt, self.sigma0, self.sigma_rate,
                               means.dtype, means.device)
        return Prediction(means, tril, torch.zeros(B, M, dtype=means.dtype, device=means.device))
