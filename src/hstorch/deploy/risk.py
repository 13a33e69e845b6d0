"""What a planner asks of a forecast: the chance of each person, and of anyone, within a radius of the robot
on its path (:meth:`hstorch.deploy.Forecast.collision_probability`); the Gaussians' masses on a disc are
:func:`hstorch.eval.collision.disc_probability`'s."""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np

from ..eval.collision import CollisionMap, anyone_within, check_radius, disc_probability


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
    mapped: bool = False  # the chances went through a CollisionMap (hst calibrate --collision-map)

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
                f"{len(self.times)} steps, {paths}{', mapped' if self.mapped else ''})")


def collision_risk(times: np.ndarray, track_ids: list[Hashable], means: np.ndarray, covariances: np.ndarray,
                   weights: np.ndarray, robot: np.ndarray, radius: float, robot_times: np.ndarray | None = None,
                   collision_map: CollisionMap | None = None) -> CollisionRisk:
    """:class:`CollisionRisk` of a forecast (``times`` ``[F]``, ``means`` ``[A, F, M, 2]``, ``covariances``
    ``[A, F, M, 2, 2]``, ``weights`` ``[M]``) for the robot at ``robot``: ``[2]`` (standing), ``[F, 2]``
    (at the forecast's steps) or ``[N, F, 2]`` (N candidate paths); with ``robot_times`` ``[T]``, the
    positions are ``[T, 2]`` or ``[N, T, 2]`` at those times, interpolated linearly onto the forecast's
    steps (NaN at steps outside them: a plan shorter than the forecast). With a ``collision_map``, each
    person's chances go through it (:meth:`~hstorch.eval.collision.CollisionMap.per_mode`)."""
    times = np.asarray(times, dtype=np.float64)
    check_radius(radius)
    if collision_map is not None:
        collision_map.coefficients(radius)  # (a radius it was not fitted for is refused here)
    paths, one = robot_paths(times, robot, robot_times)  # [N, F, 2]
    mu = np.asarray(means, dtype=np.float64)  # [A, F, M, 2]
    w = np.asarray(weights, dtype=np.float64)  # [M]
    A = mu.shape[0]
    p = disc_probability(mu[None], np.asarray(covariances)[None], paths[:, None, :, None], radius)  # [N, A, F, M]
    if collision_map is not None:
        p = collision_map.per_mode(p, w, radius)
    per_track = p @ w  # [N, A, F]
    anyone = anyone_within(p, w, axis=1) if A else np.zeros(paths.shape[:2])  # [N, F]
    unknown = np.isnan(paths).any(-1)  # [N, F]
    per_track[np.broadcast_to(unknown[:, None], per_track.shape)] = np.nan
    anyone[unknown] = np.nan
    if one:
        per_track, anyone = per_track[0], anyone[0]
    return CollisionRisk(float(radius), times, list(track_ids), per_track, anyone, collision_map is not None)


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
