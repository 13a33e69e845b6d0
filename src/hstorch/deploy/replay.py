"""Replay a recording through a :class:`Predictor` frame by frame, the way a robot would see it, and keep
every prediction: a Parquet table, a JSON summary (with the measured predict latency) and a GIF."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from ..data.schema import KEYPOINT_COLUMNS, Recording
from .predictor import Forecast, Predictor


@dataclass
class ReplayResult:
    predictions: Path  # Parquet: one row per (frame, track, future step, mode)
    summary: Path  # JSON
    animation: Path | None  # GIF
    frames: int
    predict_ms: np.ndarray  # [frames] wall time of each predict() call


def frames_of(recording: Recording) -> list[tuple[float, dict]]:
    """The recording as a stream: ``(timestamp, {agent_id: detection})`` per frame, in time order; rows
    without a position are left out (not seen)."""
    df = recording.tracks
    df = df[np.isfinite(df["x"].to_numpy()) & np.isfinite(df["y"].to_numpy())]
    has_kp = all(c in df.columns for c in KEYPOINT_COLUMNS)
    has_yaw = "head_yaw" in df.columns
    out = []
    for t, g in df.groupby("timestamp", sort=True):
        xy = g[["x", "y"]].to_numpy()
        kp = g[list(KEYPOINT_COLUMNS)].to_numpy(np.float32).reshape(-1, 33, 3) if has_kp else None
        yaw = g["head_yaw"].to_numpy() if has_yaw else None
        dets = {}
        for j, agent in enumerate(g["agent_id"].tolist()):
            if kp is None and yaw is None:
                dets[agent] = xy[j]
            else:
                dets[agent] = {"position": xy[j], "keypoints": None if kp is None else kp[j],
                               "head_yaw": None if yaw is None else float(yaw[j])}
        out.append((float(t), dets))
    return out


def forecast_rows(f: Forecast) -> pd.DataFrame:
    """One row per (track, future step, mode) of one forecast."""
    A, F, M = f.means.shape[:3]
    if A == 0:
        return pd.DataFrame()
    best = int(np.argmax(f.weights))
    a, s, m = np.meshgrid(np.arange(A), np.arange(F), np.arange(M), indexing="ij")
    a, s, m = a.ravel(), s.ravel(), m.ravel()
    cov = f.covariances.reshape(-1, 2, 2)
    return pd.DataFrame({
        "timestamp": f.timestamp, "agent_id": np.asarray(f.track_ids, dtype=object)[a], "step": s + 1,
        "future_time": f.times[s], "mode": m, "weight": f.weights[m], "most_likely": m == best,
        "mean_x": f.means.reshape(-1, 2)[:, 0], "mean_y": f.means.reshape(-1, 2)[:, 1],
        "cov_xx": cov[:, 0, 0].astype(np.float32), "cov_xy": cov[:, 0, 1].astype(np.float32),
        "cov_yy": cov[:, 1, 1].astype(np.float32),
    })


def replay(recording: Recording, predictor: Predictor, out: str | Path, every: int = 1, gif_frames: int = 60,
           progress: bool = True, occupancy: float | None = None) -> ReplayResult:
    """Stream ``recording`` through ``predictor`` (an update per frame, a prediction every ``every``
    frames) and write ``out/predictions.parquet``, ``out/summary.json`` and ``out/replay.gif``
    (``gif_frames`` evenly spaced predictions; 0: no GIF; ``occupancy``: a cell size in metres, to draw
    the predicted people per square metre beneath them)."""
    if every < 1:
        raise ValueError("every must be >= 1")
    if occupancy is not None and occupancy <= 0:  # before the replay, not after it
        raise ValueError(f"occupancy is a cell size in metres, > 0; got {occupancy!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    predictor.reset()
    stream = frames_of(recording)
    if not stream:
        raise ValueError(f"recording '{recording.name}' has no observed positions to replay")
    rows, forecasts, ms = [], [], []
    for k, (t, dets) in enumerate(tqdm(stream, desc="replay", unit="frame", disable=not progress)):
        predictor.update(t, dets)
        if k % every:
            continue
        t0 = time.perf_counter()
        f = predictor.predict()
        ms.append((time.perf_counter() - t0) * 1000)
        forecasts.append(f)
        rows.append(forecast_rows(f))
    table = pd.concat([r for r in rows if len(r)], ignore_index=True) if any(len(r) for r in rows) else \
        pd.DataFrame()
    if len(table):
        table["agent_id"] = table["agent_id"].astype(recording.tracks["agent_id"].dtype)
    pred_path = out / "predictions.parquet"
    table.to_parquet(pred_path, index=False)
    predict_ms = np.asarray(ms)
    gif = None
    if gif_frames:
        from ..viz import animate_forecasts

        pick = np.unique(np.linspace(0, len(forecasts) - 1, min(gif_frames, len(forecasts))).astype(int))
        gif = animate_forecasts(recording, [forecasts[i] for i in pick], out / "replay.gif",
                                num_hist=predictor.num_hist, dt=predictor.dt, occupancy=occupancy)
    summary = {
        "recording": recording.name, "frames": len(stream), "predictions": len(forecasts),
        "dt_model": predictor.dt, "dt_recording": recording.dt,
        "tracks_per_prediction": {"mean": float(np.mean([len(f) for f in forecasts])),
                                  "max": int(max(len(f) for f in forecasts))},
        "predict_ms": {"median": float(np.median(predict_ms)), "p95": float(np.percentile(predict_ms, 95)),
                       "max": float(predict_ms.max())},
    }
    sum_path = out / "summary.json"
    sum_path.write_text(json.dumps(summary, indent=2) + "\n")
    return ReplayResult(pred_path, sum_path, gif, len(stream), predict_ms)
