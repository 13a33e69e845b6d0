"""The chance that a person comes within a distance of the robot, from a forecast's mixtures: what a
planner needs to score its candidate paths (:meth:`hstorch.deploy.Forecast.collision_probability`).

One person's position at one future step, under one mode, is a 2-D Gaussian; the chance it lies within
``radius`` of the robot's position is the Gaussian's mass on that disc, which has no closed form unless the
Gaussian is round. :func:`disc_probability` computes it as a one-dimensional integral: in the Gaussian's
own axes, the coordinate along its narrow axis is integrated numerically, and for each value of it the mass
along the wide axis inside the disc's chord is a difference of two normal CDFs. Where the chord holds all
of that mass (to 8.5 standard deviations), the integral is itself a difference of CDFs; only the two bands
where the chord's ends cross the wide axis's mass are left to Gauss-Legendre quadrature (48 nodes each,
after a sine substitution that smooths the square root at the disc's edge). Against the exact mass of a
round Gaussian (a non-central chi-square CDF) the error is below 1e-7 from 0.1 mm to 100 m of spread."""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np
import torch

NODES = 48  # Gauss-Legendre nodes per band
REACH = 8.5  # standard deviations beyond which a Gaussian's mass is taken as none (below 1e-16)
CHUNK = 1 << 14  # Gaussians per pass of the quadrature: [CHUNK, NODES] arrays (6 MiB each)
_X, _W = np.polynomial.legendre.leggauss(NODES)
_THETA, _WEIGHT = _X * np.pi / 2, _W * np.pi / 2  # nodes on (-pi/2, pi/2) for the sine substitution
_SIN = torch.from_numpy(np.sin(_THETA))
_WEIGHT_COS = torch.from_numpy(_WEIGHT * np.cos(_THETA) / np.sqrt(2 * np.pi))  # with the normal density's constant


def disc_probability(means: np.ndarray, covariances: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """``[...]``: the probability that ``X ~ N(mean, covariance)`` lies within ``radius`` metres of
    ``centre``, for ``means`` ``[..., 2]``, ``covariances`` ``[..., 2, 2]`` and ``centres`` ``[..., 2]``
    broadcast against each other. NaN where a mean, a covariance or a centre is NaN."""
    check_radius(radius)
    mu, cov, c = (np.asarray(v, dtype=np.float64) for v in (means, covariances, centres))
    if mu.shape[-1:] != (2,) or c.shape[-1:] != (2,) or cov.shape[-2:] != (2, 2):
        raise ValueError(f"means and centres must be [..., 2] and covariances [..., 2, 2], got {mu.shape}, "
                         f"{c.shape} and {cov.shape}")
    shape = np.broadcast_shapes(mu.shape[:-1], c.shape[:-1], cov.shape[:-2])
    d = np.broadcast_to(mu - c, (*shape, 2)).reshape(-1, 2)  # the person's offset from the centre
    cov = np.broadcast_to(cov, (*shape, 2, 2)).reshape(-1, 2, 2)
    a, b, cc = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    known = np.isfinite(d).all(1) & np.isfinite(cov).all((1, 2))
    if (bad := known & ~((a >= 0) & (cc >= 0) & (a * cc - b * b >= -1e-12 * (a * cc + 1e-300)))).any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"covariance {cov[i].tolist()} is not positive semi-definite")
    # the Gaussian's axes: wide (the larger variance) and narrow
    half, diff = (a + cc) / 2, np.hypot((a - cc) / 2, b)
    wide, narrow = np.sqrt(np.maximum(half + diff, 1e-18)), np.sqrt(np.maximum(half - diff, 1e-18))
    angle = 0.5 * np.arctan2(2 * b, a - cc)
    co, si = np.cos(angle), np.sin(angle)
    dw = np.abs(d[:, 0] * co + d[:, 1] * si)  # offset along the wide axis (its sign does not matter)
    dn = -d[:, 0] * si + d[:, 1] * co  # and along the narrow one
    out = np.where(known, 0.0, np.nan)
    # the disc lies in the half-plane within ``radius`` of its centre towards the mean, whose mass is
    # Phi((radius - |d|) / s) with ``s`` the spread along d: beyond REACH of those, none
    dist = np.hypot(d[:, 0], d[:, 1])
    along = np.sqrt(np.maximum(a * d[:, 0] ** 2 + 2 * b * d[:, 0] * d[:, 1] + cc * d[:, 1] ** 2, 0)) / np.maximum(
        dist, 1e-300)
    near = np.flatnonzero(known & ~(dist - radius > REACH * np.maximum(along, 1e-9)))
    for start in range(0, len(near), CHUNK):
        k = near[start:start + CHUNK]
        out[k] = _near(dw[k], dn[k], wide[k], narrow[k], radius)
    return np.clip(out, 0.0, 1.0).reshape(shape)


def _near(dw: np.ndarray, dn: np.ndarray, sw: np.ndarray, sn: np.ndarray, r: float) -> np.ndarray:
    """The disc's mass for Gaussians of standard deviations ``sw`` >= ``sn`` along their axes, whose means
    lie ``dw`` >= 0 and ``dn`` from the disc's centre along them. Along the narrow axis, at ``u`` from the
    centre, the disc's chord is ``|v| <= s = sqrt(r^2 - u^2)``: it holds all the wide axis's mass for ``|u|
    < ua``, none of it for ``|u| > ub``, and part of it in the bands between. (torch's normal CDF, float64:
    4x scipy's on this CPU.)"""
    dw, dn, sw, sn = (torch.from_numpy(np.ascontiguousarray(v)) for v in (dw, dn, sw, sn))
    ua = (r * r - (dw + REACH * sw) ** 2).clamp(min=0).sqrt()
    ub = (r * r - (dw - REACH * sw).clamp(min=0) ** 2).clamp(min=0).sqrt()
    ndtr = torch.special.ndtr
    total = torch.where(ua > 0, ndtr((ua - dn) / sn) - ndtr((-ua - dn) / sn), 0.0)  # the chords holding it all
    dw, dn, sw, sn = dw[:, None], dn[:, None], sw[:, None], sn[:, None]
    for u0, u1 in ((ua, ub), (-ub, -ua)):  # the two bands, in the narrow axis's standard units
        lo = ((u0[:, None] - dn) / sn).clamp(-REACH, REACH)
        hi = ((u1[:, None] - dn) / sn).clamp(-REACH, REACH)
        half = (hi - lo) / 2
        z = (lo + hi) / 2 + half * _SIN  # [n, NODES]
        u = dn + sn * z
        s = (r * r - u * u).clamp(min=0).sqrt()
        chord = ndtr((s - dw) / sw) - ndtr((-s - dw) / sw)
        total = total + ((-0.5 * z * z).exp() * chord) @ _WEIGHT_COS * half[:, 0]
    return total.numpy()


@dataclass(frozen=True, eq=False)
class CollisionRisk:
    """The chance of each person, and of anyone, coming within ``radius`` of the robot at each future step
    of a forecast, for one robot path or ``N`` candidates (the leading ``[N]`` below, absent for one)."""

    radius: float
    times: np.ndarray  # [F] the forecast's future steps
    track_ids: list[Hashable]  # [A]
    per_track: np.ndarray  # [N, A, F] each person's chance (its mixture, the modes weighted)
    anyone: np.ndarray  # [N, F] the chance of at least one person: the scene's modes weighted, people
    # independent within a mode (the joint distribution of a model whose mode weights are the scene's)

    @property
    def worst(self) -> np.ndarray:
        """``[N]`` (a number for one path): the largest of ``anyone`` over the steps: a lower bound on the
        chance of a collision somewhere along the path (the steps are not independent, so no more than
        that can be said from a mixture per step). NaN where no step of the path is known."""
        known = np.isfinite(self.anyone).any(-1)
        peak = np.where(known, np.nanmax(np.where(np.isfinite(self.anyone), self.anyone, -1.0), -1), np.nan)
        return peak if peak.ndim else float(peak)

    def __repr__(self) -> str:  # a line, not the arrays
        worst = np.atleast_1d(self.worst)
        paths = f"{len(worst)} paths, worst {np.nanmin(worst):.3g} to {np.nanmax(worst):.3g}" \
            if self.anyone.ndim > 1 else f"worst {worst[0]:.3g}"
        return (f"CollisionRisk(radius {self.radius:g} m, {len(self.track_ids)} tracks, "
                f"{len(self.times)} steps, {paths})")


def collision_risk(times: np.ndarray, track_ids: list[Hashable], means: np.ndarray, covariances: np.ndarray,
                   weights: np.ndarray, robot: np.ndarray, radius: float, robot_times: np.ndarray | None = None
                   ) -> CollisionRisk:
    """:class:`CollisionRisk` of a forecast (``times`` ``[F]``, ``means`` ``[A, F, M, 2]``, ``covariances``
    ``[A, F, M, 2, 2]``, ``weights`` ``[M]``) for the robot at ``robot``: ``[2]`` (standing), ``[F, 2]``
    (at the forecast's steps) or ``[N, F, 2]`` (N candidate paths); with ``robot_times`` ``[T]``, the
    positions are ``[T, 2]`` or ``[N, T, 2]`` at those times, interpolated linearly onto the forecast's
    steps (NaN at steps outside them: a plan shorter than the forecast)."""
    times = np.asarray(times, dtype=np.float64)
    check_radius(radius)
    paths, one = robot_paths(times, robot, robot_times)  # [N, F, 2]
    mu = np.asarray(means, dtype=np.float64)  # [A, F, M, 2]
    w = np.asarray(weights, dtype=np.float64)  # [M]
    A = mu.shape[0]
    p = disc_probability(mu[None], np.asarray(covariances)[None], paths[:, None, :, None], radius)  # [N, A, F, M]
    per_track = p @ w  # [N, A, F]
    anyone = (1.0 - np.prod(1.0 - p, axis=1)) @ w if A else np.zeros(paths.shape[:2])  # [N, F]
    unknown = np.isnan(paths).any(-1)  # [N, F]
    per_track[np.broadcast_to(unknown[:, None], per_track.shape)] = np.nan
    anyone[unknown] = np.nan
    if one:
        per_track, anyone = per_track[0], anyone[0]
    return CollisionRisk(float(radius), times, list(track_ids), per_track, anyone)


def check_radius(radius: object) -> None:
    if isinstance(radius, bool) or not isinstance(radius, int | float | np.floating | np.integer) \
            or not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number of metres, got {radius!r}")


def robot_paths(times: np.ndarray, robot: np.ndarray, robot_times: np.ndarray | None = None
                ) -> tuple[np.ndarray, bool]:
    """``[N, F, 2]``: the robot's positions at the ``F`` ``times`` (see :func:`collision_risk`), checked, and
    whether ``robot`` was one path (or a position) rather than ``N``."""
    F = len(times)
    pos = np.asarray(robot, dtype=np.float64)
    if robot_times is not None:
        rt = np.asarray(robot_times, dtype=np.float64)
        if rt.ndim != 1 or len(rt) < 1 or not np.isfinite(rt).all() or (np.diff(rt) <= 0).any():
            raise ValueError("robot_times must be [T] finite times in increasing order")
        if pos.ndim not in (2, 3) or pos.shape[-2:] != (len(rt), 2):
            raise ValueError(f"with robot_times of {len(rt)} times, robot must be [{len(rt)}, 2] or "
                             f"[N, {len(rt)}, 2], got shape {pos.shape}")
        flat = pos.reshape(-1, len(rt), 2)
        inside = (times >= rt[0] - 1e-9) & (times <= rt[-1] + 1e-9)
        at = np.stack([np.stack([np.interp(times, rt, p[:, j]) for j in range(2)], -1) for p in flat])
        at[:, ~inside] = np.nan
        pos = at.reshape(*pos.shape[:-2], F, 2)
    if pos.shape == (2,):
        pos = np.broadcast_to(pos, (F, 2))
    if pos.ndim not in (2, 3) or pos.shape[-2:] != (F, 2):
        raise ValueError(f"robot must be [2] (x, y), [{F}, 2] (the forecast's {F} steps) or [N, {F}, 2] "
                         f"(N paths), or positions at robot_times; got shape {pos.shape}")
    if np.isinf(pos).any():
        raise ValueError("robot positions must be finite metres (NaN: a step the path does not reach)")
    return pos.reshape(-1, F, 2), pos.ndim == 2
