"""Online prediction for a robot: detections in, frame by frame; a mixture of futures per track out.

    predictor = Predictor.from_pretrained("eth_ucy-zara1")
    for t, frame in stream:                      # frame: {track_id: (x, y)} or a list of Detection
        predictor.update(t, frame)
        out = predictor.predict()                # out[track_id].most_likely: [F, 2] in your frame

The predictor keeps the raw observations of every track in time-sorted ring buffers (one row per track,
shifted in place, so an update allocates nothing per track; rows and columns are doubled when more tracks
or a faster detection rate need them). ``predict`` resamples them onto
the model's time grid, ``t_now - (H-1) dt ... t_now``, all tracks at once: positions are interpolated
linearly between observations at most ``max_gap`` apart, keypoints and head yaw take the nearest
observation within ``dt / 2``; everything else is missing (NaN), as the model expects. A track that is
not seen for longer than the history span is forgotten; one that comes back within it continues its
history, with the gap missing.
"""

from __future__ import annotations

import copy
import datetime
import math
import warnings
from collections.abc import Hashable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from .._summary import count
from ..data.dataset import SceneBatch
from ..data.maps import SPACING, read_map_yaml
from ..data.readers import canonical_column
from ..data.schema import (
    FAR_APART,
    JUMP_DISTANCE,
    JUMP_SPEED,
    KEYPOINT_COLUMNS,
    keypoint_reach_message,
    keypoints_out_of_reach,
)
from ..data.windows import centre_of, nearest_first, within_box
from ..eval.collision import CollisionMap, as_collision_map
from ..eval.online import OnlineCovScale
from ..models.registry import Forecaster
from ..prediction import Prediction
from .risk import CollisionRisk, collision_risk


class DetectionError(ValueError):
    """A detection passed to :meth:`Predictor.update` is malformed."""


@dataclass(frozen=True)
class Detection:
    """One tracked person at one timestamp, in the caller's frame (metres, radians)."""

    track_id: Hashable
    position: Sequence[float] | np.ndarray  # (2,)
    keypoints: np.ndarray | None = None  # (33, 3), NaN = missing
    head_yaw: float | None = None


def mixture_density(points: np.ndarray, means: np.ndarray, covariances: np.ndarray, weights: np.ndarray
                    ) -> np.ndarray:
    """``[S, N]`` density (per square metre) at ``points`` ``[N, 2]`` of the ``S`` 2-D mixtures ``means``
    ``[S, K, 2]``, ``covariances`` ``[S, K, 2, 2]`` with weights ``weights`` ``[K]`` or ``[S, K]`` (which need
    not sum to 1: a sum of several people's mixtures is one).

    Each component's quadratic form is a polynomial in the point's ``x^2, xy, y^2, x, y, 1``, so all
    ``K x N`` forms of a mixture are one matrix product (float64, about the points' centre, so that large
    coordinates lose nothing), then one ``exp`` and one weighted sum."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be [N, 2], got shape {pts.shape}")
    centre = pts.mean(0) if len(pts) else np.zeros(2)
    x = torch.as_tensor(pts - centre)
    mu = torch.as_tensor(np.asarray(means, dtype=np.float64) - centre)  # [S, K, 2]
    cov = torch.as_tensor(np.asarray(covariances, dtype=np.float64))  # [S, K, 2, 2]
    w = torch.as_tensor(np.asarray(weights, dtype=np.float64)).expand(mu.shape[:2])  # [S, K]
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] ** 2  # [S, K]
    a, b, c = cov[..., 1, 1] / det, -cov[..., 0, 1] / det, cov[..., 0, 0] / det  # the inverse: [[a, b], [b, c]]
    mx, my = mu[..., 0], mu[..., 1]
    # q = a (x - mx)^2 + 2 b (x - mx)(y - my) + c (y - my)^2, by the powers of x and y
    poly = torch.stack([a, 2 * b, c, -2 * (a * mx + b * my), -2 * (b * mx + c * my),
                        a * mx * mx + 2 * b * mx * my + c * my * my], -1)  # [S, K, 6]
    feats = torch.stack([x[:, 0] ** 2, x[:, 0] * x[:, 1], x[:, 1] ** 2, x[:, 0], x[:, 1], torch.ones(len(x),
                        dtype=x.dtype)], 0)  # [6, N]
    coef = w / (2 * math.pi * det.sqrt())  # [S, K]
    out = torch.empty(mu.shape[0], len(pts), dtype=torch.float64)
    for i in range(mu.shape[0]):  # one mixture at a time: [K, N] at most in memory
        out[i] = coef[i] @ torch.exp(-0.5 * (poly[i] @ feats).clamp(min=0))  # rounding can dip under 0
    return out.numpy()


GRID_TAIL = 40.0  # components are summed where their quadratic form is below this: exp(-20) of their peak


def grid_density(xs: np.ndarray, ys: np.ndarray, means: np.ndarray, covariances: np.ndarray, weights: np.ndarray
                 ) -> np.ndarray:
    """``[S, len(ys), len(xs)]``: :func:`mixture_density` on the evenly spaced grid ``xs`` x ``ys``, each
    component summed only over the cells of its box (the box around its ellipse of quadratic form
    ``GRID_TAIL``, outside which it is below exp(-20) of its peak). The components are grouped by box
    size (rounded up to a power of two), so each group is one batched evaluation and one scatter-add;
    a box as large as the grid falls back to the dense product."""
    xs, ys = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    for name, v in (("xs", xs), ("ys", ys)):
        if v.ndim != 1 or not len(v):
            raise ValueError(f"{name} must be a non-empty 1-D array of grid coordinates, got shape {v.shape}")
        if len(v) > 1 and not np.allclose(np.diff(v), v[1] - v[0], rtol=1e-6, atol=1e-9 * max(1.0, abs(v).max())):
            raise ValueError(f"{name} must be evenly spaced")
    nx, ny = len(xs), len(ys)
    dx = xs[1] - xs[0] if nx > 1 else 1.0
    dy = ys[1] - ys[0] if ny > 1 else 1.0
    mu = np.asarray(means, dtype=np.float64)  # [S, K, 2]
    cov = np.asarray(covariances, dtype=np.float64)  # [S, K, 2, 2]
    w = np.broadcast_to(np.asarray(weights, dtype=np.float64), mu.shape[:2])  # [S, K]
    out = np.zeros((mu.shape[0], ny * nx))
    root = np.sqrt(GRID_TAIL)
    bx = np.ceil(root * np.sqrt(cov[..., 0, 0]) / abs(dx)).astype(np.int64)  # [S, K] half-box in cells
    by = np.ceil(root * np.sqrt(cov[..., 1, 1]) / abs(dy)).astype(np.int64)
    # rounded up to a power of two: a few sizes, so a few batched evaluations
    bx, by = ((2 ** np.ceil(np.log2(np.maximum(b, 1)))).astype(np.int64) for b in (bx, by))
    cx = np.rint((mu[..., 0] - xs[0]) / dx).astype(np.int64)  # [S, K] the cell nearest each mean
    cy = np.rint((mu[..., 1] - ys[0]) / dy).astype(np.int64)
    inside = (cx + bx >= 0) & (cx - bx < nx) & (cy + by >= 0) & (cy - by < ny)  # the box meets the grid
    for s in range(mu.shape[0]):
        for hx, hy in set(zip(bx[s][inside[s]].tolist(), by[s][inside[s]].tolist(), strict=True)):
            k = np.flatnonzero(inside[s] & (bx[s] == hx) & (by[s] == hy))
            if (2 * hx + 1) * (2 * hy + 1) >= nx * ny:  # as large as the grid: every cell, densely
                gx, gy = np.meshgrid(xs, ys)
                out[s] += mixture_density(np.stack([gx.ravel(), gy.ravel()], -1), mu[s, k][None], cov[s, k][None],
                                          w[s, k][None])[0]
                continue
            ix = cx[s, k][:, None, None] + np.arange(-hx, hx + 1)[None, None, :]  # [k, 1, 2hx + 1]
            iy = cy[s, k][:, None, None] + np.arange(-hy, hy + 1)[None, :, None]  # [k, 2hy + 1, 1]
            ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)  # [k, 2hy + 1, 2hx + 1]
            ddx = xs[np.clip(ix, 0, nx - 1)] - mu[s, k, 0][:, None, None]
            ddy = ys[np.clip(iy, 0, ny - 1)] - mu[s, k, 1][:, None, None]
            c = cov[s, k]
            det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] ** 2  # [k]
            q = (c[:, 1, 1, None, None] * ddx ** 2 - 2 * c[:, 0, 1, None, None] * ddx * ddy
                 + c[:, 0, 0, None, None] * ddy ** 2) / det[:, None, None]
            dens = (w[s, k] / (2 * np.pi * np.sqrt(det)))[:, None, None] * np.exp(-0.5 * q)
            flat = np.clip(iy, 0, ny - 1) * nx + np.clip(ix, 0, nx - 1)  # [k, 2hy + 1, 2hx + 1]
            np.add.at(out[s], flat[ok], dens[ok])
    return out.reshape(mu.shape[0], ny, nx)


@dataclass(frozen=True)
class TrackForecast:
    """The forecast of one track: a Gaussian mixture per future step, weights shared by the scene."""

    track_id: Hashable
    times: np.ndarray  # [F] absolute timestamps of the future steps
    means: np.ndarray  # [F, M, 2]
    covariances: np.ndarray  # [F, M, 2, 2]
    weights: np.ndarray  # [M], sums to 1
    most_likely: np.ndarray  # [F, 2] the means of the most likely mode
    last_seen: float  # timestamp of the track's newest observation

    def density(self, points: np.ndarray) -> np.ndarray:
        """``[F, N]``: the probability density (per square metre) of this person's position at each future
        step, at ``points`` ``[N, 2]`` in the caller's frame."""
        return mixture_density(points, self.means, self.covariances, self.weights)  # [F, N]

    def __repr__(self) -> str:  # a line, not the arrays
        end = self.most_likely[-1] if len(self.most_likely) else (math.nan, math.nan)
        return (f"TrackForecast(track {self.track_id!r}, last seen {self.last_seen:g} s, {_steps(self.times)}, "
                f"{len(self.weights)} modes, most likely ends at ({end[0]:.2f}, {end[1]:.2f}) m)")


def _steps(times: np.ndarray) -> str:
    return f"{len(times)} steps to {times[-1]:g} s" if len(times) else "no steps"


def _ids(ids: Sequence[Hashable], most: int = 8) -> str:
    shown = ", ".join(map(repr, ids[:most]))
    return f"[{shown}{', ...' if len(ids) > most else ''}]"


@dataclass(frozen=True, eq=False)
class Forecast(Mapping[Hashable, TrackForecast]):
    """Everything :meth:`Predictor.predict` returns, as arrays over the predicted tracks ``A``; also a
    read-only mapping ``track_id -> TrackForecast`` (``forecast[i]``, ``keys()``, ``items()``, ``get(i)``)."""

    timestamp: float
    times: np.ndarray  # [F]
    track_ids: list[Hashable]  # [A]
    means: np.ndarray  # [A, F, M, 2]
    covariances: np.ndarray  # [A, F, M, 2, 2]
    weights: np.ndarray  # [M]
    most_likely: np.ndarray  # [A, F, 2]
    last_seen: np.ndarray  # [A]
    collision_map: CollisionMap | None = None  # what collision_probability maps its chances through

    def __len__(self) -> int:
        return len(self.track_ids)

    def __repr__(self) -> str:  # a line, not the arrays
        return (f"Forecast(at {self.timestamp:g} s, {count(len(self), 'track')} {_ids(self.track_ids)}, "
                f"{_steps(self.times)}, {len(self.weights)} modes)")

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self.track_ids)

    def __contains__(self, track_id: object) -> bool:
        return track_id in self.track_ids

    def __getitem__(self, track_id: Hashable) -> TrackForecast:
        try:
            a = self.track_ids.index(track_id)
        except ValueError:
            raise KeyError(f"track {track_id!r} is not in this forecast") from None
        return TrackForecast(track_id, self.times, self.means[a], self.covariances[a], self.weights,
                             self.most_likely[a], float(self.last_seen[a]))

    def likeliest_modes(self, k: int | None = None) -> np.ndarray:
        """The indices of the ``k`` most likely modes (the weights are the scene's), in mode order; all of
        them for ``k`` None or at least M."""
        M = len(self.weights)
        if k is None or k >= M:
            return np.arange(M)
        return np.sort(np.argsort(-self.weights, kind="stable")[:k])

    def to_frame(self, modes: int | None = None) -> pd.DataFrame:
        """The forecast as a table, one row per (track, future step, mode), to log or to save (what ``hst
        replay`` writes): ``timestamp``, ``agent_id``, ``step`` (1..F), ``future_time``, ``mode``, ``weight``,
        ``most_likely`` (the mode of the largest weight), ``mean_x``, ``mean_y``, ``cov_xx``, ``cov_xy``,
        ``cov_yy``. ``modes``: only the rows of the ``modes`` most likely modes (the weights are the scene's,
        so the same modes for every track; their weights as predicted, not renormalised). Empty without
        tracks."""
        A, F, M = self.means.shape[:3]
        if modes is not None and modes < 1:
            raise ValueError(f"modes must be >= 1 (or None: all), got {modes!r}")
        if A == 0:
            return pd.DataFrame()
        best = int(np.argmax(self.weights))
        keep = self.likeliest_modes(modes)
        a, s, m = (i.ravel() for i in np.meshgrid(np.arange(A), np.arange(F), keep, indexing="ij"))
        means, cov = self.means[a, s, m], self.covariances[a, s, m]  # [N, 2], [N, 2, 2]
        return pd.DataFrame({
            "timestamp": self.timestamp, "agent_id": np.asarray(self.track_ids, dtype=object)[a], "step": s + 1,
            "future_time": self.times[s], "mode": m, "weight": self.weights[m], "most_likely": m == best,
            "mean_x": means[:, 0], "mean_y": means[:, 1],
            "cov_xx": cov[:, 0, 0].astype(np.float32), "cov_xy": cov[:, 0, 1].astype(np.float32),
            "cov_yy": cov[:, 1, 1].astype(np.float32),
        })

    def collision_probability(self, robot: np.ndarray, radius: float, times: np.ndarray | None = None, *,
                              raw: bool = False) -> CollisionRisk:
        """The chance that each person, and anyone, is within ``radius`` metres (the robot's radius plus a
        person's) of the robot at each future step: for a planner to score a path, or ``N`` candidate paths
        at once. ``robot``: the robot's position ``[2]`` (standing still), ``[F, 2]`` at the forecast's
        ``times``, or ``[N, F, 2]``; with ``times`` ``[T]``, positions ``[T, 2]`` or ``[N, T, 2]`` at those
        times (a planner's own steps), interpolated onto the forecast's (NaN at steps outside them). The
        caller's frame, as the forecast's. :class:`~hstorch.deploy.risk.CollisionRisk` holds ``per_track``
        ``[N, A, F]``, ``anyone`` ``[N, F]`` and ``worst`` ``[N]`` (without the ``N`` for one path).

        The chances are the mixtures' own: each person's forecast knows nothing of keeping out of a
        stranger's way, and on the ETH/UCY test scenes the shipped models' chances for strangers run 1.9x
        to 34x what happened within 0.5 m, 1.1x to 1.9x within 1 m (docs/deploy.md); ``hst replay
        --collision-radius`` measures them on a robot's own logs. A predictor given a ``collision_map``
        (:class:`~hstorch.eval.collision.CollisionMap`, ``hst calibrate --collision-map``, fitted on
        recordings of the place) maps them through it, and refuses a radius it was not fitted for; ``raw``:
        the mixtures' own chances all the same. Through a map the chance of anyone ran 3% to 19% low on the
        ETH/UCY validation strangers, held out (within 4% low to 7% high on crowds that keep out of the
        robot's way): keep a margin where that matters."""
        return collision_risk(self.times, self.track_ids, self.means, self.covariances, self.weights, robot,
                              radius, times, None if raw else self.collision_map)

    def occupancy(self, xs: np.ndarray, ys: np.ndarray, cells: bool = True,
                  steps: Sequence[int] | None = None) -> np.ndarray:
        """``[F, len(ys), len(xs)]`` (F: the future steps, or the indices ``steps`` of them, in that order):
        the expected number of people per square metre around each point of the grid ``xs`` x ``ys``
        (evenly spaced, metres, the caller's frame) at each future step, summed over the tracks (each
        mode on its own box of cells, :func:`grid_density`): a cost map for a planner; times the cell
        area, the people expected in each cell.

        ``cells``: each mode's standard deviation along each axis made at least half a cell (its variance
        plus spacing^2 / 4), so that the grid's sum keeps the count of people even where a mode is far
        narrower than a cell (the first steps are a few centimetres wide): a blur of half a cell at most;
        ``False``: the density itself at the points."""
        xs, ys = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
        pick = np.arange(len(self.times)) if steps is None else np.asarray(steps, dtype=np.int64)
        F = len(pick)
        if not len(self.track_ids):
            return np.zeros((F, len(ys), len(xs)))
        A, M = len(self.track_ids), len(self.weights)
        means = self.means[:, pick].transpose(1, 0, 2, 3).reshape(F, A * M, 2)  # every person's modes, per step
        cov = self.covariances[:, pick].transpose(1, 0, 2, 3, 4).reshape(F, A * M, 2, 2)
        if cells:
            step = [float(np.diff(v).mean()) if len(v) > 1 else 0.0 for v in (xs, ys)]
            cov = cov + np.diag(np.square(step) / 4)
        return grid_density(xs, ys, means, cov, np.tile(self.weights, A))  # [F, Ny, Nx]


def _frame_items(t: float, frame: pd.DataFrame) -> list[tuple[Hashable, Detection]]:
    """The rows of one frame's table (the columns of a track table: ``agent_id`` or an alias, ``x``, ``y``,
    optionally ``head_yaw`` and the 99 keypoint columns) as detections."""
    df = frame.rename(columns={c: canonical_column(c) for c in frame.columns})
    missing = [c for c in ("agent_id", "x", "y") if c not in df.columns]
    if missing:
        raise DetectionError(f"at t={t:.15g}: a frame's table needs the columns agent_id, x and y; {missing} missing "
                             f"(got {list(frame.columns)})")
    if "timestamp" in df.columns and (n := df["timestamp"].nunique()) > 1:
        raise DetectionError(f"at t={t:.15g}: the frame's table holds {n} timestamps; update() takes one frame "
                             "at a time (df.groupby('timestamp'); hst replay streams a whole log)")
    kp = df[list(KEYPOINT_COLUMNS)].to_numpy(np.float32).reshape(-1, 33, 3) \
        if all(c in df.columns for c in KEYPOINT_COLUMNS) else None
    yaw = df["head_yaw"].to_numpy(np.float64) if "head_yaw" in df.columns else None
    xy = df[["x", "y"]].to_numpy(np.float64)
    return [(i, Detection(i, xy[j], None if kp is None or np.isnan(kp[j]).all() else kp[j],
                          None if yaw is None or np.isnan(yaw[j]) else float(yaw[j])))
            for j, i in enumerate(df["agent_id"].tolist())]


def _seconds(timestamp: Any) -> float:
    """A detection time as seconds: a number, or a ``datetime`` / ``numpy.datetime64`` / pandas
    ``Timestamp`` (seconds since the epoch)."""
    if isinstance(timestamp, datetime.datetime):  # pandas' Timestamp too
        return timestamp.timestamp()
    if isinstance(timestamp, np.datetime64):
        return float(timestamp.astype("datetime64[ns]").astype(np.int64)) / 1e9
    if isinstance(timestamp, np.float32) and (step := float(np.spacing(abs(timestamp)))) > 1e-3:
        raise DetectionError(f"timestamp {timestamp!r} is a float32, which there resolves only {step:g} s: pass "
                             "float64 seconds (or a datetime)")
    try:
        return float(timestamp)
    except (TypeError, ValueError):
        raise DetectionError(f"timestamp {timestamp!r} is neither seconds (a number) nor a datetime") from None


def _model_step(dt: float | None, recorded: float | None, what: str) -> float:
    """The model's step: the one its training recorded; ``dt`` may only repeat it (it is not the rate of the
    detections, which may come at any rate), or give it where none was recorded."""
    if dt is None:
        if recorded is None:
            raise ValueError(f"{what} records no dt; pass dt= (seconds per model step)")
        return float(recorded)
    if recorded is not None and not math.isclose(dt, recorded, rel_tol=1e-6):
        raise ValueError(f"dt={dt:g}: {what} was trained on steps of {recorded:g} s, and dt is that step, not the "
                         "rate of your detections (update() takes them at any rate and resamples); leave dt out")
    return float(dt)


def _load_forecaster(spec: str | Path, dt: float | None) -> tuple[Forecaster, float]:
    """The model ``spec`` names and its step: a pretrained name, a ``.pt2`` package, or a checkpoint (a run
    folder, a checkpoint folder or a model file); ``dt`` may only repeat the step it records."""
    from ..models.hst.pretrained import list_pretrained, load_pretrained, pretrained_dt

    if isinstance(spec, str) and spec in list_pretrained():
        return load_pretrained(spec), _model_step(dt, pretrained_dt(spec), f"pretrained '{spec}'")
    if Path(spec).suffix == ".pt2":
        from .export import AOTIForecaster

        model = AOTIForecaster(spec)
        return model, _model_step(dt, model.dt, str(spec))
    from ..train.checkpoint import load_model, recorded_dt, resolve_weights

    file = resolve_weights(spec)  # a missing path names the pretrained names too
    return load_model(file), _model_step(dt, recorded_dt(file), str(file))


def read_scene_points(path: str | Path, spacing: float = SPACING) -> np.ndarray:
    """Static scene points ``[P, 2]`` from a file: a table (CSV, or Parquet for a ``.parquet`` name) with
    columns ``x`` and ``y`` in metres (others ignored), a ``.npy`` array ``[P, 2]``, or a robot's map, the
    ``.yaml`` ROS's map_saver writes beside its image (its occupied cells, a point per ``spacing`` metres:
    :func:`hstorch.data.maps.read_map_yaml`); checked as :meth:`Predictor.set_scene_points` checks them,
    the errors naming the file."""
    f = Path(path)
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no such file (scene points: a table with x and y columns, a .npy [P, 2] "
                                "or a map's .yaml)")
    map_points = read_map_yaml(f, spacing) if f.suffix in (".yaml", ".yml") else None  # (its errors name it)
    try:
        if map_points is not None:
            pts = map_points
            if not len(pts):
                raise ValueError("the map has no occupied cell")
        elif f.suffix == ".npy":
            pts = np.load(f, allow_pickle=False)
        else:
            table = pd.read_parquet(f) if f.suffix == ".parquet" else pd.read_csv(f)
            if not {"x", "y"} <= set(table.columns):
                raise ValueError(f"needs columns x and y (metres), has {', '.join(map(str, table.columns))}")
            pts = table[["x", "y"]].to_numpy()
        return _checked_points(pts)
    except ValueError as e:
        raise ValueError(f"{f}: {e}") from None


def _checked_points(points: Any) -> np.ndarray:
    """``points`` as a float64 ``[P, 2]`` array of finite metres, P >= 1, or a ValueError saying what is wrong."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("scene_points must be numbers, [P, 2] metres") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or not len(pts):
        raise ValueError(f"scene_points must be [P, 2] metres with P >= 1, got shape {pts.shape}")
    bad = np.flatnonzero(~np.isfinite(pts).all(1))
    if len(bad):
        raise ValueError(f"scene_points row {int(bad[0])} is not finite ({pts[bad[0]].tolist()}); "
                         f"{count(len(bad), 'row')} in all: leave out what is not there")
    return pts


def _refuse_far_apart(t: float, ids: list, xy: np.ndarray) -> None:
    """Refuse a frame with a detection more than ``FAR_APART`` metres from the median of the frame's
    detections: a tracker's placeholder for a lost track (1e9), or another unit. The model works in
    float32 about the scene's mean position, so one such detection takes every other track's precision
    (a person at 1e8 m moved another's 4.8 s prediction by 19 m)."""
    if len(xy) < 2:
        return
    med = np.median(xy, 0)
    d = np.hypot(*(xy - med).T)
    j = int(np.argmax(d))
    if len(xy) == 2 and d[j] > FAR_APART / 2:  # which of the two is wrong, the frame cannot tell
        raise DetectionError(f"at t={t:.15g}: tracks {ids[0]!r} at {xy[0].tolist()} and {ids[1]!r} at "
                             f"{xy[1].tolist()} are {2 * d[j]:.3g} m apart: a tracker's placeholder for a lost "
                             "track? Positions are metres; leave an unseen track out")
    if d[j] > FAR_APART:
        raise DetectionError(f"at t={t:.15g}, track {ids[j]!r}: position {xy[j].tolist()} is {d[j]:.3g} m from the "
                             f"median of this frame's {len(xy)} detections ({med.tolist()}): a tracker's "
                             "placeholder for a lost track? Positions are metres; leave an unseen track out")


def _from_robot_frame(pose: np.ndarray, xy: np.ndarray, kp: np.ndarray | None, yaw: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Detections in the frame of a robot at ``pose`` (x, y, yaw) -> the fixed frame the pose is in."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    turn = np.array([[c, s], [-s, c]])  # row vectors times R^T
    xy = xy @ turn + pose[:2]
    if kp is not None:
        kp = kp.copy()
        kp[..., :2] = kp[..., :2] @ turn.astype(np.float32)
    if yaw is not None:
        yaw = ((yaw + pose[2] + math.pi) % (2 * math.pi) - math.pi).astype(yaw.dtype)
    return xy, kp, yaw


class Predictor:
    """A stateful wrapper of any :class:`~hstorch.Forecaster` for streaming use.

    Args:
        model: an HST (or any forecaster), or where to load one from: a pretrained name
            (:meth:`from_pretrained`), a run folder, checkpoint folder or ``.safetensors`` file
            (:meth:`from_checkpoint`), or a ``.pt2`` package (:meth:`from_aoti`).
        dt: the model's step in seconds (the pretrained ETH/UCY models: 0.4); default: the one a loaded
            model records (``model.dt``), which dt may only repeat.
        num_hist: observed steps the model reads; default: the model's ``cfg.num_hist``.
        num_future: steps to predict; default: the model's ``cfg.num_future``.
        max_agents: at most this many tracks go into one prediction: those closest to the robot.
        max_gap: positions are interpolated across gaps of at most this many seconds (default ``2 dt``).
        buffer: observations kept per track at first; doubled whenever a track's history span (plus
            ``max_gap``) holds more, so that a fast tracker loses no history.
        restart_on_jump: a track that jumps (further than ``JUMP_DISTANCE`` since its last observation,
            faster than ``JUMP_SPEED``: a tracker's id switch) starts a new history there, as a person
            just come into view, instead of handing the model a walk at hundreds of m/s; ``jumps`` counts
            them. False: keep every history as it comes.
        online_cov_scale: scale every mode's covariances at each future step by the factor that has fitted
            this predictor's own past forecasts at that step best (:class:`~hstorch.eval.online.OnlineCovScale`
            over ``num_future`` steps, or pass one with other settings): each forecast (at most one per
            ``dt``) is scored once its steps are past, against the positions seen since, and the forecasts
            after it get the scales of highest likelihood so far. The means and weights stay as
            predicted. ``calibration`` holds it; ``reset()`` keeps it (a new place calls for a new one:
            ``calibration.reset()``).
        scene_points: ``[P, 2]`` static scene points in the caller's frame (walls, a map's occupied cells: what
            the model's recordings held as ``meta["scene_points"]``), for a model with a point-cloud scene
            encoder (``HSTConfig.scene_encoder='points'``), which needs them; ``set_scene_points`` changes them.
        scene_radius: hand the model only the static scene points within this many metres of the box around
            the people it predicts (their observed positions), not all of a large map: the attention to the
            scene costs time in proportion to the points (a crowd's room: 300 points, 20 x 14 m;
            docs/performance.md). None: the model's own (``HSTConfig.scene_radius``, as its training windows
            had them), every point where it has none; 0: every point.
        device: where the model runs.
        bf16: run the forward pass in bfloat16: an HST gets a copy with bf16 weights
            (``to_bfloat16``; the head, positions and sinusoids stay float32), any other forecaster runs
            under bf16 autocast. Faster on CPUs with bf16 matrix units from about ten people on, slower
            for a few (docs/performance.md has the measured speed and accuracy).
        collision_map: a :class:`~hstorch.eval.collision.CollisionMap` or its JSON file (``hst calibrate
            --collision-map``): the forecasts' ``collision_probability`` maps the chances through it. None:
            the mixtures' own chances. A map is fitted on the model's forecasts as they come, at the model's
            own covariance scales: with ``online_cov_scale`` the chances move with the scales learnt, which
            the map knows nothing of.
    """

    def __init__(self, model: Forecaster | str | Path, dt: float | None = None, *, num_hist: int | None = None,
                 num_future: int | None = None, max_agents: int = 64, max_gap: float | None = None, buffer: int = 128,
                 restart_on_jump: bool = True, online_cov_scale: bool | OnlineCovScale = False,
                 scene_points: Any = None, scene_radius: float | None = None, device: str | torch.device = "cpu",
                 bf16: bool = False, collision_map: CollisionMap | str | Path | None = None) -> None:
        if isinstance(model, (str, Path)):
            model, dt = _load_forecaster(model, dt)
        cfg = getattr(model, "cfg", None)
        self.num_hist = int(num_hist or getattr(cfg, "num_hist", 0) or 8)
        self.num_future = int(num_future or getattr(cfg, "num_future", 0) or 12)
        if cfg is not None and self.num_hist != cfg.num_hist:
            raise ValueError(f"num_hist={self.num_hist}: this model reads {cfg.num_hist} history steps of dt; leave "
                             "num_hist out")
        if cfg is not None and self.num_future > cfg.num_future:
            raise ValueError(f"num_future={self.num_future}: this model predicts {cfg.num_future} steps")
        if dt is not None and not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        dt = _model_step(dt, getattr(model, "dt", None), "this model")  # a loaded model knows its step
        if max_agents < 1 or buffer < 2:
            raise ValueError("max_agents must be >= 1 and buffer >= 2")
        self.model, self.dt, self.max_agents, self.buffer = model, float(dt), int(max_agents), int(buffer)
        self.max_gap = 2 * self.dt if max_gap is None else float(max_gap)
        self.restart_on_jump = bool(restart_on_jump)
        self.calibration: OnlineCovScale | None = (
            online_cov_scale if isinstance(online_cov_scale, OnlineCovScale)
            else OnlineCovScale(self.num_future) if online_cov_scale else None)
        if self.calibration is not None and self.calibration.steps not in (1, self.num_future):
            raise ValueError(f"online_cov_scale learns {self.calibration.steps} steps; this predictor predicts "
                             f"{self.num_future}: give it OnlineCovScale({self.num_future}) (or 1 for one scale)")
        self.device = torch.device(device)
        self.bf16 = bool(bf16)
        self._autocast = self.bf16
        if isinstance(model, torch.nn.Module):
            model.to(self.device).eval()
            if self.bf16 and hasattr(model, "to_bfloat16"):  # an HST: bf16 weights, no casts per call
                self.model = copy.deepcopy(model).to_bfloat16()
                self._autocast = False
        self.wants_keypoints = "keypoints" in getattr(cfg, "features", ())
        self.wants_head_yaw = "head_yaw" in getattr(cfg, "features", ())
        # a model with a scene memory (HSTConfig.scene_memory): the cells anyone was seen in, kept here
        self.memory_cell = float(getattr(cfg, "scene_memory", 0.0) or 0.0)
        self.memory_points = int(getattr(cfg, "scene_memory_points", 256))
        if getattr(cfg, "scene_memory_flow", 0.0):
            raise ValueError("the Predictor does not keep a flow-field memory (HSTConfig.scene_memory_flow) yet: "
                             "evaluate such a model with `hst eval`, which builds it from the recordings")
        encoder = getattr(cfg, "scene_encoder", None)
        if encoder not in (None, "points"):
            raise ValueError(f"the Predictor does not feed a scene encoder of kind {encoder!r} (occupancy grids) "
                             "yet, only scene_encoder='points'")
        self.wants_scene_points = encoder == "points"
        self._scene_points: np.ndarray | None = None  # [P, 2] float64, the caller's frame
        if scene_radius is not None and not (scene_radius >= 0 and math.isfinite(scene_radius)):
            raise ValueError(f"scene_radius must be a number of metres >= 0 (or None: every point), got {scene_radius}")
        if scene_radius is None:
            scene_radius = getattr(cfg, "scene_radius", 0.0) or 0.0
        self.scene_radius = float(scene_radius) or None  # None: every point
        if scene_points is not None:
            self.set_scene_points(scene_points)
        self.collision_map = as_collision_map(collision_map)
        self.robot_position = np.zeros(2)
        self._unread_told: set[str] = set()  # inputs given that the model does not read, warned about once
        self.reset()

    def __repr__(self) -> str:
        features = "+".join(getattr(getattr(self.model, "cfg", None), "features", ()) or ("position",))
        at = "no update yet" if self.timestamp is None else f"last update at {self.timestamp:g} s"
        mapped = "" if self.collision_map is None else \
            f", collision map at {', '.join(f'{r:g}' for r in self.collision_map.radii)} m"
        return (f"Predictor({type(self.model).__name__}, dt {self.dt:g} s, {self.num_hist} observed -> "
                f"{self.num_future} predicted, features {features}, {count(len(self._slot_of), 'track')} "
                f"{_ids(list(self._slot_of))}, {at}{mapped})")

    # ------------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, name: str, **kwargs: Any) -> Predictor:
        """A predictor around a shipped model (``hstorch.models.hst.list_pretrained()``)."""
        from ..models.hst.pretrained import list_pretrained

        if name not in list_pretrained():
            from .._summary import did_you_mean

            raise ValueError(f"'{name}' is not a pretrained name ({', '.join(list_pretrained())})"
                             f"{did_you_mean([name], list_pretrained())}")
        return cls(name, **kwargs)

    @classmethod
    def from_checkpoint(cls, path: str | Path, dt: float | None = None, **kwargs: Any) -> Predictor:
        """A predictor around a trained checkpoint (a run folder, a checkpoint folder or a .safetensors
        file). ``dt`` defaults to the one the run recorded."""
        from ..train.checkpoint import resolve_checkpoint

        return cls(resolve_checkpoint(path), dt, **kwargs)

    @classmethod
    def from_aoti(cls, path: str | Path, dt: float | None = None, *, crowd_path: str | Path | None = None,
                  crowd_from: int = 10, **kwargs: Any) -> Predictor:
        """A predictor around a model compiled ahead of time (``hst export --format aoti``, a ``.pt2``
        package): the fastest on a CPU (docs/performance.md). ``dt`` defaults to the one the package records.
        ``crowd_path``: a second package of the same model (e.g. ``hst export --bf16``) used for scenes of
        ``crowd_from`` or more people (:class:`~hstorch.deploy.SizeSwitch`)."""
        from .export import AOTIForecaster, SizeSwitch

        model = AOTIForecaster(path)
        if crowd_path is not None:
            model = SizeSwitch(model, AOTIForecaster(crowd_path), crowd_from)
        return cls(model, dt=_model_step(dt, model.dt, str(path)), **kwargs)

    # ------------------------------------------------------------------------------------------------
    def set_scene_points(self, points: Any) -> None:
        """The static scene points ``[P, 2]`` (metres, the caller's frame) every prediction gets from now
        on, for a model with a point-cloud scene encoder; ``reset()`` keeps them. ``None`` clears them."""
        if points is None:
            self._scene_points = None
            return
        if not self.wants_scene_points:
            raise ValueError("this model reads no scene points (its HSTConfig.scene_encoder is not 'points')")
        self._scene_points = _checked_points(points).copy()

    @property
    def scene_points(self) -> np.ndarray | None:
        """The static scene points ``[P, 2]`` predictions get (a copy), or None."""
        return None if self._scene_points is None else self._scene_points.copy()

    def reset(self) -> None:
        """Forget every track."""
        S, L = 16, self.buffer
        self._times = np.full((S, L), -np.inf)  # [S, L] ascending; -inf = empty
        self._xy = np.full((S, L, 2), np.nan)  # [S, L, 2] float64, the caller's frame
        self._kp: np.ndarray | None = None  # [S, L, 33, 3] float32, made on first use
        self._yaw: np.ndarray | None = None  # [S, L]
        self._slot_of: dict[Hashable, int] = {}
        self._id_of: list[Hashable | None] = [None] * S
        self._used = np.zeros(S, bool)  # [S] slots holding a track
        self._gen = np.zeros(S, np.int64)  # [S] bumped whenever a slot's observations are emptied
        self._mem_cells = np.zeros((0, 2), np.int64)  # [C, 2] scene-memory cells, in the order first seen
        self._mem_times = np.zeros(0)  # [C] when each was first seen
        self.timestamp: float | None = None
        self._frames, self._first_frame = 0, 0.0  # update() calls and the first one's time (the frame rate)
        self.jumps = 0  # histories restarted at a jump (restart_on_jump)
        self._pending: list[_Pending] = []  # forecasts kept for the online calibration, oldest first

    @property
    def track_ids(self) -> list[Hashable]:
        """The tracks held now (seen within the history span)."""
        return list(self._slot_of)

    def update(self, timestamp: float, detections: Mapping[Hashable, Any] | Sequence[Detection] | pd.DataFrame,
               robot_position: Sequence[float] | None = None, robot_pose: Sequence[float] | None = None) -> None:
        """Add one frame of detections taken at ``timestamp`` (seconds, strictly increasing; or a datetime,
        as seconds since the epoch).

        ``detections``: ``{track_id: (x, y)}``, ``{track_id: Detection | dict(position=..., keypoints=...,
        head_yaw=...)}``, a list of :class:`Detection`, or a DataFrame of the frame's rows with the columns
        of a track table (``agent_id``, ``x``, ``y``, optionally ``head_yaw`` and ``kp00_x`` ..
        ``kp32_z``). An empty frame is fine (nobody seen).
        ``robot_position`` ``(x, y)`` in the same frame: who is closest when there are too many people.
        ``robot_pose`` ``(x, y, yaw)``, in place of it: the detections are in the robot's own frame (x
        forward, y left: a tracker's ``base_link``) and this is the robot's pose at ``timestamp`` in a fixed
        frame (odometry, map); positions, head yaw and keypoints are turned into that frame, which the
        forecast then comes back in.
        """
        t = _seconds(timestamp)
        if not math.isfinite(t):
            raise DetectionError(f"timestamp {timestamp!r} is not a finite number")
        if self.timestamp is not None and t <= self.timestamp:
            raise DetectionError(f"time went backwards or stood still: timestamp {t} after {self.timestamp}")
        rp = self.robot_position
        if robot_position is not None and robot_pose is not None:
            raise DetectionError("pass robot_position (detections in a fixed frame) or robot_pose (detections in "
                                 "the robot's frame), not both")
        if robot_position is not None:
            rp = np.asarray(robot_position, dtype=np.float64)
            if rp.shape != (2,) or not np.isfinite(rp).all():
                raise DetectionError(f"robot_position must be a finite (x, y), got {robot_position!r}")
        if robot_pose is not None:
            try:
                pose = np.asarray(robot_pose, dtype=np.float64)
            except (TypeError, ValueError):
                pose = np.empty(0)
            if pose.shape != (3,) or not np.isfinite(pose).all():
                raise DetectionError(f"robot_pose must be a finite (x, y, yaw), got {robot_pose!r}")
            rp = pose[:2]
        ids, xy, kp, yaw = self._parse(t, detections)  # a rejected frame changes nothing
        _refuse_far_apart(t, ids, xy)
        self._tell_unread(kp, yaw)
        if robot_pose is not None:
            xy, kp, yaw = _from_robot_frame(pose, xy, kp, yaw)
        self._check_frame_rate(t)
        self.timestamp, self.robot_position = t, rp
        self._forget(t)
        if not ids:
            return
        slots = np.array([self._slot(i) for i in ids])
        if self.restart_on_jump:
            self._restart_jumps(slots, t, xy, ids)
        # a track seen faster than the buffer holds its history span (a 100 Hz tracker): more columns first
        if (self._times[slots, 0] >= t - self.num_hist * self.dt - self.max_gap).any():
            self._widen()
        if self.memory_cell:
            self._remember(t, xy)
        # shift each seen track's row one place left and write the new observation at the end
        self._times[slots, :-1] = self._times[slots, 1:]
        self._times[slots, -1] = t
        self._xy[slots, :-1] = self._xy[slots, 1:]
        self._xy[slots, -1] = xy
        if kp is not None and self._kp is None:
            self._kp = np.full((*self._times.shape, 33, 3), np.nan, dtype=np.float32)
        if self._kp is not None:
            self._kp[slots, :-1] = self._kp[slots, 1:]
            self._kp[slots, -1] = np.nan if kp is None else kp
        if yaw is not None and self._yaw is None:
            self._yaw = np.full(self._times.shape, np.nan, dtype=np.float32)
        if self._yaw is not None:
            self._yaw[slots, :-1] = self._yaw[slots, 1:]
            self._yaw[slots, -1] = np.nan if yaw is None else yaw

    def _tell_unread(self, kp: np.ndarray | None, yaw: np.ndarray | None) -> None:
        """Warn once for keypoints, and once for head yaw, given to a model that does not read them."""
        unread = [name for name, given, read in (("keypoints", kp, self.wants_keypoints),
                                                  ("head yaw", yaw, self.wants_head_yaw))
                  if not read and name not in self._unread_told and given is not None and np.isfinite(given).any()]
        if unread:
            self._unread_told.update(unread)
            features = ", ".join(getattr(getattr(self.model, "cfg", None), "features", ()) or ("position",))
            verb = "is" if unread == ["head yaw"] else "are"  # "keypoints" is a plural
            warnings.warn(f"this model reads {features}: the {' and '.join(unread)} of the detections "
                          f"{verb} not used "
                          "(a model trained with them reads them: HSTConfig.features, hst train --config jrdb)",
                          stacklevel=3)

    def _restart_jumps(self, slots: np.ndarray, t: float, xy: np.ndarray, ids: list[Hashable]) -> None:
        """Forget the history of each of ``slots`` whose new position ``xy`` jumps from its last observation
        (warned about once)."""
        dist = np.hypot(*(xy - self._xy[slots, -1]).T)  # NaN for a new track
        jump = (dist > JUMP_DISTANCE) & (dist > JUMP_SPEED * (t - self._times[slots, -1]))
        if not jump.any():
            return
        if not self.jumps:
            j = int(np.flatnonzero(jump)[0])
            warnings.warn(f"at t={t:.15g}, track {ids[j]!r} moved {dist[j]:.3g} m in "
                          f"{t - self._times[slots[j], -1]:.3g} s, faster than anyone walks or runs (a tracker's id "
                          "switch?): its history starts again here, as a person just come into view (later jumps "
                          "restart quietly; Predictor.jumps counts them; restart_on_jump=False keeps them)",
                          stacklevel=3)
        self.jumps += int(jump.sum())
        self._clear(slots[jump])

    def _check_frame_rate(self, t: float) -> None:
        """Warn once when frames come further apart than ``max_gap`` (over the first ``RATE_FRAMES``): then
        no position is interpolated between two frames, and most of each track's history is missing."""
        self._frames += 1
        if self._frames == 1:
            self._first_frame = t
        elif self._frames == self.RATE_FRAMES:
            period = (t - self._first_frame) / (self._frames - 1)
            if period > self.max_gap:
                warnings.warn(f"update() came every {period:.3g} s on average over its first {self._frames} "
                              f"frames, more than max_gap={self.max_gap:g} s: no position is interpolated "
                              f"between two frames, so most of the model's {self.num_hist} history steps of "
                              f"{self.dt:g} s stay missing; pass max_gap= (hst replay: --max-gap) about 2.5 "
                              f"times your frame period (here {2.5 * period:.2g})", stacklevel=3)

    RATE_FRAMES = 8
    """Frames over which :meth:`update` measures the detection rate once."""

    def _parse(self, t: float, detections: Mapping[Hashable, Any] | Sequence[Detection] | pd.DataFrame
               ) -> tuple[list[Hashable], np.ndarray, np.ndarray | None, np.ndarray | None]:
        if isinstance(detections, pd.DataFrame):
            items = _frame_items(t, detections)
        elif isinstance(detections, Mapping):
            items = [(k, v) for k, v in detections.items()]
        else:
            items = []
            for d in detections:
                if not isinstance(d, Detection):
                    raise DetectionError(f"at t={t:.15g}: a list of detections must hold Detection objects, got "
                                         f"{type(d).__name__}; or pass a {{track_id: (x, y)}} mapping")
                items.append((d.track_id, d))
        ids: list[Hashable] = []
        n = len(items)
        xy = np.empty((n, 2))
        kp = yaw = None
        seen: set[Hashable] = set()
        for j, (track_id, value) in enumerate(items):
            if track_id is None or (isinstance(track_id, float | np.floating) and math.isnan(track_id)):
                raise DetectionError(f"at t={t:.15g}: a detection with no track id ({track_id!r}); every detection "
                                     "needs the id of its track (leave unassigned ones out)")
            if track_id in seen:
                raise DetectionError(f"at t={t:.15g}: track {track_id!r} appears twice in one frame")
            seen.add(track_id)
            if isinstance(value, Detection):
                if value.track_id != track_id:  # a mapping's key and its Detection disagree: which is it?
                    raise DetectionError(f"at t={t:.15g}: the key {track_id!r} holds a Detection of track "
                                         f"{value.track_id!r}; pass a list of Detections, or key them by their id")
                pos, k, y = value.position, value.keypoints, value.head_yaw
            elif isinstance(value, Mapping):
                unknown = set(value) - {"position", "keypoints", "head_yaw"}
                if unknown or "position" not in value:
                    raise DetectionError(f"at t={t:.15g}, track {track_id!r}: a detection dict needs 'position' and "
                                         f"may have 'keypoints' and 'head_yaw'; got {sorted(map(str, value))}")
                pos, k, y = value["position"], value.get("keypoints"), value.get("head_yaw")
            else:
                pos, k, y = value, None, None
            try:
                p = np.asarray(pos, dtype=np.float64)
            except (TypeError, ValueError):
                raise DetectionError(f"at t={t:.15g}, track {track_id!r}: position {pos!r} is not numeric") from None
            if p.shape != (2,):
                raise DetectionError(f"at t={t:.15g}, track {track_id!r}: position must be (x, y), got shape {p.shape}")
            if not np.isfinite(p).all():
                raise DetectionError(f"at t={t:.15g}, track {track_id!r}: position {p.tolist()} is not finite "
                                     "(leave an unseen track out of the frame instead)")
            xy[j] = p
            if k is not None:
                try:
                    k = np.asarray(k, dtype=np.float32)
                except (TypeError, ValueError):
                    raise DetectionError(f"at t={t:.15g}, track {track_id!r}: keypoints are not numeric") from None
                if k.shape != (33, 3):
                    raise DetectionError(f"at t={t:.15g}, track {track_id!r}: keypoints must be [33, 3] (BlazePose), "
                                         f"got shape {k.shape}")
                if np.isinf(k).any():
                    raise DetectionError(f"at t={t:.15g}, track {track_id!r}: keypoints hold inf (use NaN for missing)")
                if kp is None:
                    kp = np.full((n, 33, 3), np.nan, dtype=np.float32)
                kp[j] = k
            if y is not None:
                try:
                    y = float(y) if isinstance(y, (int, float, np.number)) else \
                        float(np.asarray(y, dtype=np.float64).item())  # a number, or an array of one
                except (TypeError, ValueError):
                    raise DetectionError(f"at t={t:.15g}, track {track_id!r}: head_yaw must be one number (radians), "
                                         f"got {y!r}") from None
                if math.isinf(y):
                    raise DetectionError(f"at t={t:.15g}, track {track_id!r}: head_yaw is inf (use NaN for missing)")
                if yaw is None:
                    yaw = np.full(n, np.nan, dtype=np.float32)
                yaw[j] = y
            ids.append(track_id)
        if kp is not None and (bad := keypoints_out_of_reach(kp)) is not None:  # one check for the frame
            j, lm, dist = bad
            raise DetectionError(f"at t={t:.15g}, track {ids[j]!r}: {keypoint_reach_message(lm, kp[j, lm], dist)}")
        return ids, xy, kp, yaw

    def _slot(self, track_id: Hashable) -> int:
        slot = self._slot_of.get(track_id)
        if slot is not None:
            return slot
        free = np.flatnonzero(~self._used)
        if len(free):
            slot = int(free[0])
        else:  # full: double the capacity (amortised; rows keep their slots)
            slot = len(self._id_of)
            self._grow()
        self._slot_of[track_id] = slot
        self._id_of[slot] = track_id
        self._used[slot] = True
        return slot

    def _grow(self) -> None:
        S = len(self._id_of)

        def more(a: np.ndarray | None, fill: float) -> np.ndarray | None:
            return None if a is None else np.concatenate([a, np.full_like(a, fill)], 0)

        self._times = more(self._times, -np.inf)
        self._xy, self._kp, self._yaw = more(self._xy, np.nan), more(self._kp, np.nan), more(self._yaw, np.nan)
        self._id_of += [None] * S
        self._used = np.concatenate([self._used, np.zeros(S, bool)])
        self._gen = np.concatenate([self._gen, np.zeros(S, np.int64)])

    def _widen(self) -> None:
        """Double the observations kept per track: empty columns on the left (the old end of each row)."""
        L = self._times.shape[1]

        def wider(a: np.ndarray | None, fill: float) -> np.ndarray | None:
            return None if a is None else np.concatenate([np.full_like(a[:, :L], fill), a], 1)

        self._times = wider(self._times, -np.inf)
        self._xy, self._kp, self._yaw = wider(self._xy, np.nan), wider(self._kp, np.nan), wider(self._yaw, np.nan)
        self.buffer = 2 * L

    def _free(self, slots: np.ndarray) -> None:
        for s in slots.tolist():
            del self._slot_of[self._id_of[s]]
            self._id_of[s] = None
        self._used[slots] = False
        self._clear(slots)

    def _clear(self, slots: np.ndarray) -> None:
        """Empty the observations of ``slots`` (a track forgotten, or restarted at a jump)."""
        self._gen[slots] += 1  # what was kept about them (the online calibration's forecasts) is another's
        self._times[slots] = -np.inf
        self._xy[slots] = np.nan
        if self._kp is not None:
            self._kp[slots] = np.nan
        if self._yaw is not None:
            self._yaw[slots] = np.nan

    MEMORY_LIMIT = 1 << 16
    """Scene-memory cells kept at most; the longest-known are dropped first beyond it."""

    def _remember(self, t: float, xy: np.ndarray) -> None:
        cells = np.unique(np.floor(xy / self.memory_cell).astype(np.int64), axis=0)  # [N, 2]
        cells = cells[~np.isin(cells[:, 0] * (1 << 32) + cells[:, 1],
                               self._mem_cells[:, 0] * (1 << 32) + self._mem_cells[:, 1])]  # the new ones
        if len(cells):
            self._mem_cells = np.concatenate([self._mem_cells, cells])[-self.MEMORY_LIMIT:]
            self._mem_times = np.concatenate([self._mem_times, np.full(len(cells), t)])[-self.MEMORY_LIMIT:]

    def memory(self, centre: np.ndarray) -> np.ndarray:
        """[P, 2] the scene memory a prediction now gets (the caller's frame): the centres of the cells where
        anyone was seen before the history span, the ``memory_points`` nearest to ``centre`` first."""
        start = self.timestamp - (self.num_hist - 1) * self.dt - 0.5 * self.dt
        past = (self._mem_cells[self._mem_times < start] + 0.5) * self.memory_cell  # [C, 2]
        return nearest_first(past, centre, self.memory_points)

    def _forget(self, now: float) -> None:
        """Free the tracks whose newest observation can no longer reach the history grid."""
        horizon = now - (self.num_hist - 1) * self.dt - self.max_gap
        stale = np.flatnonzero(self._used & (self._times[:, -1] < horizon))
        if len(stale):
            self._free(stale)

    # ------------------------------------------------------------------------------------------------
    def history(self) -> tuple[list[Hashable], np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The tracks' histories on the model's grid: ids, positions ``[A, H, 2]`` (float64, the caller's
        frame), keypoints ``[A, H, 33, 3]`` and head yaw ``[A, H, 1]`` (None when never given); NaN = missing.
        At most ``max_agents`` tracks, the closest to the robot first."""
        if self.timestamp is None:
            return [], np.zeros((0, self.num_hist, 2)), None, None
        H = self.num_hist
        used = np.flatnonzero(self._used)
        grid = self.timestamp - self.dt * np.arange(H - 1, -1, -1)  # [H]
        eps = 1e-6 * self.dt  # timestamps within eps of a grid time are on it (floating-point sums of dt)
        # only the newest columns can reach the grid (rows are ascending, newest last; -inf = empty): from
        # the last observation more than dt / 2 before its start (an interpolation's left end, or a
        # keypoint's nearest observation, is never earlier) for every track
        times = self._times[used]  # [S, L]
        L = times.shape[1]
        first = int((times < grid[0] - 0.5 * self.dt - eps).sum(1).min(initial=L))
        c0 = max(first - 1, 0)
        times = np.ascontiguousarray(times[:, c0:])  # [S, W]
        pos = self._interpolate(times, self._xy[used, c0:], grid)  # [S, H, 2]
        on_grid = np.isfinite(pos[..., 0])  # [S, H] a position there

        # keypoints and head yaw: the nearest observation that has them, within dt / 2
        kp = yaw = None
        if self._kp is not None or self._yaw is not None:
            dist = np.abs(times[:, None, :] - grid[None, :, None])  # [S, H, W]
            if self._kp is not None:
                k = self._kp[used, c0:]
                kp = self._nearest(k, np.isfinite(k).any((-1, -2)), dist)
            if self._yaw is not None:
                y = self._yaw[used, c0:]
                yaw = self._nearest(y, np.isfinite(y), dist)[..., None]

        # tracks with something on the grid; the closest to the robot when there are too many
        keep = np.flatnonzero(on_grid.any(1))
        if len(keep) > self.max_agents:
            last = self._xy[used[keep], -1]  # newest observation
            order = np.argsort(np.linalg.norm(last - self.robot_position, axis=-1), kind="stable")
            keep = np.sort(keep[order[: self.max_agents]])
        ids = [self._id_of[s] for s in used[keep]]
        self._last_slots = used[keep]
        return (ids, pos[keep], None if kp is None else kp[keep], None if yaw is None else yaw[keep])

    def _interpolate(self, times: np.ndarray, xy: np.ndarray, grid: np.ndarray) -> np.ndarray:
        """Positions ``[S, G, 2]`` of tracks observed at ``times`` ``[S, W]`` (ascending, -inf = empty) at
        ``xy`` ``[S, W, 2]``, at the times ``grid`` ``[G]`` (or ``[S, G]``): an observation there, or a linear
        interpolation between observations at most ``max_gap`` apart; NaN elsewhere."""
        eps = 1e-6 * self.dt  # timestamps within eps of a grid time are on it (floating-point sums of dt)
        S, W = times.shape
        g = grid[None, :] if grid.ndim == 1 else grid  # [S or 1, G]
        hi = (times[:, :, None] <= g[:, None, :] + eps).sum(1)  # [S, G]: first observation after each time
        lo = hi - 1
        row = (np.arange(S) * W)[:, None]  # flat indices into [S, W] (fancy indexing of tiny arrays costs less)
        i_lo, i_hi = row + lo.clip(0), row + hi.clip(max=W - 1)
        t_lo = np.where(lo >= 0, times.ravel()[i_lo], -np.inf)
        t_hi = np.where(hi < W, times.ravel()[i_hi], np.inf)
        exact = np.abs(g - t_lo) <= eps  # an observation on the grid time
        bridge = (t_hi - t_lo <= self.max_gap + eps) & np.isfinite(t_lo)  # both finite: inf - x > max_gap
        flat = xy.reshape(-1, 2)  # [S * W, 2]
        xy_lo, xy_hi = flat[i_lo], flat[i_hi]  # [S, G, 2]
        w = np.divide(g - t_lo, t_hi - t_lo, out=np.zeros_like(t_lo), where=bridge & ~exact)[..., None]
        return np.where((exact | bridge)[..., None], xy_lo + w * (xy_hi - xy_lo), np.nan)

    def _nearest(self, values: np.ndarray, valid: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """values ``[S, L, ...]`` at the valid observation nearest each grid time -> ``[S, H, ...]``."""
        d = np.where(valid[:, None, :], dist, np.inf)  # [S, H, L]
        idx = d.argmin(-1)  # [S, H]
        ok = np.take_along_axis(d, idx[..., None], -1)[..., 0] <= self.dt / 2 + 1e-6 * self.dt
        picked = values[np.arange(len(values))[:, None], idx]  # [S, H, ...]
        return np.where(ok.reshape(*ok.shape, *([1] * (picked.ndim - 2))), picked, np.nan)

    @torch.no_grad()
    def predict(self) -> Forecast:
        """The forecast for every track with an observation in the history span (at most ``max_agents``)."""
        if self.timestamp is None:
            raise RuntimeError("predict() before any update(): there is nothing to predict from")
        ids, pos, kp, yaw = self.history()
        F = self.num_future
        times = self.timestamp + self.dt * np.arange(1, F + 1)
        M = getattr(self.model, "num_modes", 1)
        if not ids:
            return Forecast(self.timestamp, times, [], np.zeros((0, F, M, 2)), np.zeros((0, F, M, 2, 2)),
                            np.full(M, 1.0 / M), np.zeros((0, F, 2)), np.zeros(0), self.collision_map)
        # work relative to a reference point in float64, so that large world coordinates keep their precision
        seen = np.isfinite(pos[:, -1, 0])  # [A] positions are finite in both coordinates or neither
        n_seen = int(seen.sum())
        ref = pos[seen, -1].sum(0) / n_seen if n_seen else np.nanmean(pos.reshape(-1, 2), 0)
        A, H = len(ids), self.num_hist

        def tensor(a: np.ndarray, tail: tuple[int, ...]) -> torch.Tensor:
            full = np.full((1, A, H + F, *tail), np.nan, dtype=np.float32)
            full[0, :, :H] = a
            return torch.from_numpy(full).to(self.device)

        points = None
        if self.wants_scene_points:  # the static points first, then the scene memory (as the training windows)
            if self._scene_points is None and not self.memory_cell:
                raise RuntimeError("this model reads static scene points (HSTConfig.scene_encoder='points'): give "
                                   "them in your frame, Predictor(..., scene_points=[P, 2]) or "
                                   "set_scene_points(...), as its training recordings held them (walls, a map)")
            parts = [] if self._scene_points is None else [self._near(self._scene_points, pos) - ref]
            if self.memory_cell:  # the scene memory around the agents' mean last observed position
                parts.append(self.memory(centre_of(pos, H)) - ref)
            pts = np.concatenate(parts) if parts else np.zeros((0, 2))
            points = torch.full((1, max(len(pts), 1), 2), float("nan"), device=self.device)
            points[0, :len(pts)] = torch.from_numpy(pts.astype(np.float32))
        batch = SceneBatch(tensor(pos - ref, (2,)), torch.ones(1, A, dtype=torch.bool, device=self.device),
                           num_hist=H, dt=self.dt,
                           keypoints=tensor(kp, (33, 3)) if kp is not None and self.wants_keypoints else None,
                           head_yaw=tensor(yaw, (1,)) if yaw is not None and self.wants_head_yaw else None,
                           scene_points=points)
        # inference mode (the outputs go straight to numpy): about 10% faster than no_grad for a few people
        with torch.inference_mode():
            if self._autocast:
                with torch.autocast(self.device.type, dtype=torch.bfloat16):
                    pred: Prediction = self.model.forecast(batch)
            else:
                pred = self.model.forecast(batch)
        means = pred.means[0].double().cpu().numpy() + ref  # [A, F, M, 2]
        tril = pred.scale_tril[0].double().cpu().numpy()  # [A, F, M, 2, 2]
        logits = pred.logits[0].double().cpu().numpy()
        if self.calibration is not None:
            self._keep(times, means, tril, logits)
            tril = tril * self._online_scale()[None, :, None, None, None]
        a, c, d = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]  # L = [[a, 0], [c, d]]: L L^T in closed form
        cov = np.empty_like(tril)  # [A, F, M, 2, 2]
        cov[..., 0, 0] = a * a
        cov[..., 0, 1] = cov[..., 1, 0] = a * c
        cov[..., 1, 1] = c * c + d * d
        weights = np.exp(logits - logits.max())
        weights /= weights.sum()  # [M]
        best = int(weights.argmax())
        last_seen = self._times[self._last_slots, -1]
        return Forecast(self.timestamp, times, ids, means, cov, weights, means[:, :, best], last_seen,
                        self.collision_map)

    def _near(self, points: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """``points`` [P, 2] within ``scene_radius`` of the box around the positions ``pos`` [A, H, 2]."""
        return points if self.scene_radius is None else within_box(points, pos, self.scene_radius)

    def _keep(self, times: np.ndarray, means: np.ndarray, tril: np.ndarray, logits: np.ndarray) -> None:
        """Keep this forecast (unscaled) to score it when its steps are past, and score the kept ones' steps
        that are past: both at most once per ``dt``."""
        if self._pending and self.timestamp - self._pending[-1].made < self.dt * (1 - 1e-6):
            return
        self._score_pending()
        log_w = logits - np.logaddexp.reduce(logits)
        slots = self._last_slots.copy()
        self._pending.append(_Pending(self.timestamp, slots, self._gen[slots], times, means, tril, log_w))

    def _score_pending(self) -> None:
        """Score the kept forecasts' steps that are past (an observation after them can no longer change the
        position there: ``max_gap`` ago) against the positions seen, in the online calibration: one
        interpolation and one likelihood for all of them."""
        due_by = self.timestamp - self.max_gap
        kept, parts = [], []
        for p in self._pending:
            due = np.flatnonzero((p.times <= due_by) & ~p.scored)  # [G]
            if len(due):
                p.scored[due] = True
                alive = np.flatnonzero(self._gen[p.slots] == p.gens)
                if len(alive):  # tracks still as they were (not forgotten, no jump): each with each due step
                    parts.append((p, np.repeat(alive, len(due)), np.tile(due, len(alive))))
            if not p.scored.all():
                kept.append(p)
        self._pending = kept
        if not parts:
            return
        slots = np.concatenate([p.slots[a] for p, a, _ in parts])  # [K]
        when = np.concatenate([p.times[f] for p, _, f in parts])  # [K]
        times = self._times[slots]  # [K, L]; only the columns from just before the earliest due time matter
        c0 = max(int((times < when.min() - self.max_gap - 1e-6 * self.dt).sum(1).min()) - 1, 0)
        truth = self._interpolate(np.ascontiguousarray(times[:, c0:]), self._xy[slots, c0:], when[:, None])[:, 0]
        seen = np.isfinite(truth[:, 0])  # [K]
        if seen.any():
            means = np.concatenate([p.means[a, f] for p, a, f in parts])[seen]
            tril = np.concatenate([p.tril[a, f] for p, a, f in parts])[seen]
            log_w = np.concatenate([np.broadcast_to(p.log_w, (len(a), len(p.log_w))) for p, a, _ in parts])[seen]
            step = np.concatenate([f for _, _, f in parts])[seen]
            if self.calibration.steps == 1:
                step = np.zeros_like(step)
            self.calibration.observe(due_by, *(torch.from_numpy(x) for x in (truth[seen], means, tril, log_w, step)))

    def _online_scale(self) -> np.ndarray:
        """``[F]`` the online covariance scale of each predicted step now."""
        sc = self.calibration.scale
        return np.broadcast_to(sc, self.num_future) if len(sc) == 1 else sc[:self.num_future]


@dataclass
class _Pending:
    """A forecast kept for the online calibration (:meth:`Predictor._keep`)."""

    made: float
    slots: np.ndarray  # [A] the tracks' slots then
    gens: np.ndarray  # [A] and their generations: a slot emptied since holds another track, not scored
    times: np.ndarray  # [F]
    means: np.ndarray  # [A, F, M, 2]
    tril: np.ndarray  # [A, F, M, 2, 2] as predicted, before the online scale
    log_w: np.ndarray  # [M]
    scored: np.ndarray = field(init=False)  # [F] bool: steps scored already

    def __post_init__(self) -> None:
        self.scored = np.zeros(len(self.times), bool)
