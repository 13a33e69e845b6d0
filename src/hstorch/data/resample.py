"""Put a recording on another time grid: ``resample(rec, dt)``, or ``to_grid(rec, dt)`` (also for a log with
no grid of its own, and a no-op for a recording already on the grid).

Positions are interpolated linearly within each track, across gaps of at most ``max_gap`` seconds (a
longer gap stays a gap). Keypoints and head yaw come from the nearest observation of the track that has
them, within half a new step (postures are not blended), as :class:`hstorch.Predictor` reads them online:
a model trained on resampled logs sees them as often as it will on the robot. The new grid starts at the
recording's first timestamp.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .schema import KEYPOINT_COLUMNS, Recording, track_step, unknown_dt


def resample(rec: Recording, dt: float, max_gap: float | None = None) -> Recording:
    """``rec`` on the grid ``t0 + k * dt``; ``max_gap`` defaults to twice the old step."""
    if rec.dt is None:
        raise unknown_dt(rec)
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    old = float(rec.dt)
    max_gap = 2 * old if max_gap is None else max_gap
    t_all = rec.tracks["timestamp"].to_numpy(np.float64)
    t0 = float(t_all.min()) if len(t_all) else 0.0
    has_yaw, has_kp = rec.has_head_yaw, rec.has_keypoints
    out = []
    for agent, g in rec.tracks.groupby("agent_id", sort=False):
        g = g[np.isfinite(g["x"].to_numpy()) & np.isfinite(g["y"].to_numpy())].sort_values("timestamp")
        if g.empty:
            continue
        t = g["timestamp"].to_numpy(np.float64)
        k0, k1 = int(np.ceil((t[0] - t0) / dt - 1e-9)), int(np.floor((t[-1] - t0) / dt + 1e-9))
        if k1 < k0:
            continue
        tn = t0 + np.arange(k0, k1 + 1) * dt
        j = np.clip(np.searchsorted(t, tn, side="right") - 1, 0, len(t) - 1)  # the row at or before
        j2 = np.minimum(j + 1, len(t) - 1)
        span = t[j2] - t[j]
        exact = np.abs(tn - t[j]) < 1e-9 * max(dt, 1.0)
        ok = exact | ((span > 0) & (span <= max_gap + 1e-9))
        w = np.where(span > 0, (tn - t[j]) / np.where(span > 0, span, 1.0), 0.0)
        w = np.where(exact, 0.0, w)
        cols = {"timestamp": tn, "frame": np.arange(k0, k1 + 1, dtype=np.int64), "agent_id": agent}
        for c in ("x", "y", *(("z",) if "z" in g.columns else ())):
            v = g[c].to_numpy(np.float64)
            cols[c] = np.where(ok, v[j] + w * (v[j2] - v[j]), np.nan)
        if has_yaw:
            a = g["head_yaw"].to_numpy(np.float64)
            cols["head_yaw"] = nearest_within(t, a, np.isfinite(a), tn, dt / 2)
        frame = pd.DataFrame(cols)[ok]
        if has_kp:
            k = g[list(KEYPOINT_COLUMNS)].to_numpy(np.float32)
            kp = nearest_within(t, k, np.isfinite(k).any(1), tn, dt / 2)
            frame = pd.concat([frame.reset_index(drop=True),
                               pd.DataFrame(kp[ok], columns=list(KEYPOINT_COLUMNS))], axis=1)
        out.append(frame)
    columns = [c for c in rec.tracks.columns]
    table = (pd.concat(out, ignore_index=True) if out else rec.tracks.iloc[:0].copy())[columns]
    table = table.sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)
    meta = {**rec.meta, "resampled_from_dt": old}
    return Recording(table, dt=dt, name=rec.name, source=rec.source, meta=meta)


def nearest_within(t: np.ndarray, values: np.ndarray, valid: np.ndarray, tn: np.ndarray, reach: float
                   ) -> np.ndarray:
    """``values`` (rows at sorted times ``t``) at the valid row nearest each time ``tn``, NaN where none
    lies within ``reach`` seconds (the earlier row on a tie)."""
    out = np.full((len(tn), *values.shape[1:]), np.nan, values.dtype)
    tv, vv = t[valid], values[valid]
    if not len(tv):
        return out
    right = np.clip(np.searchsorted(tv, tn), 0, len(tv) - 1)
    left = np.maximum(right - 1, 0)
    near = np.where(np.abs(tn - tv[left]) <= np.abs(tv[right] - tn), left, right)
    close = np.abs(tv[near] - tn) <= reach * (1 + 1e-6)
    out[close] = vv[near[close]]
    return out


def to_grid(rec: Recording, dt: float | None = None, max_gap: float | None = None) -> Recording:
    """``rec`` on a grid of ``dt`` seconds (default: its own ``dt``): ``rec`` itself when it already lies
    on that grid, else resampled onto it (:func:`resample`). A log timestamped detection by detection (no
    common grid; the ``table`` reader then sets ``dt`` to the log's step, ``schema.infer_step``) is resampled the
    same way. Gaps in a track of at most ``max_gap`` seconds are bridged, by default up to twice the
    source step or one new step, whichever is longer (downsampling bridges the dropouts shorter than a
    new step); for a log with no grid, half a source step more, so that one missed detection is bridged
    whatever the jitter of the two around it (up to a quarter step each: before 2026-12-23 half of
    them were not, and a jittered 3 Hz log with a fifth of its detections missing came out with fewer
    rows than it went in with)."""
    new = rec.dt if dt is None else float(dt)
    if new is None:
        raise unknown_dt(rec)
    if rec.dt is not None and np.isclose(rec.dt, new, rtol=1e-9, atol=0.0) and rec.on_grid():
        # already there; a dt that differs in its last bits is relabelled (the same rows)
        return rec if rec.dt == new else Recording(rec.tracks, dt=new, name=rec.name, source=rec.source,
                                                   meta=rec.meta)
    old = rec.dt if rec.dt is not None else track_step(rec.tracks)
    if old is None:  # one observation per track: nothing to interpolate, every row snaps to the grid
        old = new
    jitter = 0.0 if rec.dt is not None and rec.on_grid() else 0.5 * old
    gap = max(2 * old, new) + jitter if max_gap is None else max_gap
    return resample(Recording(rec.tracks, dt=old, name=rec.name, source=rec.source, meta=rec.meta), new, gap)


def stretch_time(rec: Recording, factor: float) -> Recording:
    """``rec`` resampled to steps of ``factor * dt`` of real time but still labelled ``dt``.

    This is what the standard ``biwi_eth`` file is (factor about 1.67: steps of 0.67 s labelled 0.4 s).
    Per step, people then move ``factor`` times as far and turn about ``factor`` times as much. Used to
    build a validation set shaped like such a test file, and as training augmentation (``time_scales``).
    """
    if not factor > 0:
        raise ValueError(f"time stretch factor must be positive, got {factor}")
    if factor == 1.0:
        return rec
    out = resample(rec, float(rec.dt) * factor)
    t_all = rec.tracks["timestamp"].to_numpy(np.float64)
    t0 = float(t_all.min()) if len(t_all) else 0.0
    tracks = out.tracks.copy()
    tracks["timestamp"] = t0 + tracks["frame"].to_numpy(np.float64) * float(rec.dt)  # real t0 + k f dt
    meta = {**out.meta, "time_stretch": factor}
    robot = meta.get("robot")
    if robot:  # the robot's clock is relabelled the same way
        meta["robot"] = {**robot, "timestamp": (t0 + (np.asarray(robot["timestamp"], np.float64) - t0) / factor
                                                ).tolist()}
    return Recording(tracks, dt=rec.dt, name=f"{rec.name}@x{factor:g}", source=rec.source, meta=meta)


def reverse_time(rec: Recording) -> Recording:
    """``rec`` played backwards: the row at time ``t`` moves to ``t0 + t1 - t`` on the same grid.

    Every path is walked the other way, on the same ground, at the same speeds: arrivals become
    departures, slowing down becomes speeding up. Used as training augmentation (``time_reverse``).
    Only the positions are kept: keypoints and head yaw are dropped, since a walk played backwards is a
    walk backwards (the body faces away from where it goes). The robot's clock in ``meta["robot"]`` is
    mirrored the same way; a simulator's per-frame ``meta["truth"]`` is dropped.
    """
    t_all = rec.tracks["timestamp"].to_numpy(np.float64)
    if not len(t_all):
        return rec
    t0, t1 = float(t_all.min()), float(t_all.max())
    f_all = rec.tracks["frame"].to_numpy(np.int64)
    f0, f1 = int(f_all.min()), int(f_all.max())
    tracks = rec.tracks.drop(columns=[c for c in ("head_yaw", *KEYPOINT_COLUMNS) if c in rec.tracks.columns])
    tracks = tracks.assign(timestamp=t0 + t1 - t_all, frame=f0 + f1 - f_all)
    tracks = tracks.sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)
    meta = {k: v for k, v in rec.meta.items() if k != "truth"}  # a simulator's per-frame truth no longer fits
    meta["time_reversed"] = True
    robot = meta.get("robot")
    if robot:
        ts = t0 + t1 - np.asarray(robot["timestamp"], np.float64)
        order = np.argsort(ts, kind="stable")
        meta["robot"] = {k: (np.asarray(v)[order].tolist() if isinstance(v, list | tuple | np.ndarray)
                             and len(v) == len(ts) else v) for k, v in robot.items()}
        meta["robot"]["timestamp"] = ts[order].tolist()
    return Recording(tracks, dt=rec.dt, name=f"{rec.name}@reversed", source=rec.source, meta=meta)
