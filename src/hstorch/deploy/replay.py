"""Replay a recording through a :class:`Predictor` frame by frame, the way a robot would see it, and keep
every prediction: a Parquet table, a JSON summary (with the measured predict latency) and a GIF."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ..data.schema import KEYPOINT_COLUMNS, Recording
from ..viz_html import frame_record, write_replay_html
from .markerbag import FORECAST_TOPIC, PEOPLE_TOPIC, MarkerBag, remove_bag
from .predictor import Predictor

CHUNK_ROWS = 1 << 20  # prediction rows held before they go to disk as one row group (about 80 MB)


@dataclass
class ReplayResult:
    predictions: Path  # Parquet: one row per (frame, track, future step, mode)
    summary: Path  # JSON
    animation: Path | None  # GIF
    frames: int
    predict_ms: np.ndarray  # [frames] wall time of each predict() call
    cov_scales: Path | None = None  # CSV: the online covariance scale of each future step at each prediction
    cov_scale_plot: Path | None = None  # PNG: those scales over the replay
    bag: Path | None = None  # the forecasts and people as MarkerArrays (a rosbag2 folder or a ROS 1 .bag)
    page: Path | None = None  # HTML: every prediction (or html_frames of them), to scrub through in a browser
    collisions: Path | None = None  # CSV: the chance of a collision on the robot's own path, and what happened
    collision_plot: Path | None = None  # PNG: that chance against how often it happened (a reliability diagram)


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


def robot_positions(recording: Recording, times: np.ndarray) -> np.ndarray | None:
    """``[len(times), 2]``: the robot's position at each time, interpolated linearly on the path the
    recording carries (``meta["robot"]``: timestamps, x, y; held at its ends); None without one."""
    robot = recording.meta.get("robot") if isinstance(recording.meta, dict) else None
    if not robot or not len(robot.get("timestamp", ())):
        return None
    rt = np.asarray(robot["timestamp"], np.float64)
    order = np.argsort(rt, kind="stable")
    return np.stack([np.interp(times, rt[order], np.asarray(robot[c], np.float64)[order]) for c in ("x", "y")], -1)


def robot_path_at(recording: Recording, times: np.ndarray) -> np.ndarray | None:
    """:func:`robot_positions` at ``times``, NaN outside the path's own time span (not held at its ends)."""
    at = robot_positions(recording, times)
    if at is None:
        return None
    rt = np.asarray(recording.meta["robot"]["timestamp"], np.float64)
    at[(times < rt.min() - 1e-9) | (times > rt.max() + 1e-9)] = np.nan
    return at


class TrackTruth:
    """Every track's true position at any time: interpolated between its observations at most ``max_gap``
    seconds apart, NaN elsewhere (what a replay scores its forecasts' collisions against)."""

    def __init__(self, recording: Recording, max_gap: float) -> None:
        df = recording.tracks
        df = df[np.isfinite(df["x"].to_numpy()) & np.isfinite(df["y"].to_numpy())].sort_values("timestamp")
        self.max_gap = max_gap
        self.tracks = {a: (g["timestamp"].to_numpy(np.float64), g[["x", "y"]].to_numpy(np.float64))
                       for a, g in df.groupby("agent_id", sort=False)}

    def at(self, track_ids: list, times: np.ndarray) -> np.ndarray:
        """``[len(track_ids), len(times), 2]``."""
        out = np.full((len(track_ids), len(times), 2), np.nan)
        for i, a in enumerate(track_ids):
            if a not in self.tracks:
                continue
            t, xy = self.tracks[a]
            j = np.searchsorted(t, times)  # the observation at or after each time
            lo, hi = np.clip(j - 1, 0, len(t) - 1), np.clip(j, 0, len(t) - 1)
            exact = (hi < len(t)) & (np.abs(t[hi] - times) < 1e-9)
            ok = exact | ((j > 0) & (j < len(t)) & (t[hi] - t[lo] <= self.max_gap + 1e-9))
            out[i, ok] = np.stack([np.interp(times[ok], t, xy[:, c]) for c in range(2)], -1)
        return out


def collision_rows(forecast: object, robot: np.ndarray, truth: np.ndarray, radius: float) -> dict[str, np.ndarray]:
    """One prediction of a replay: at each future step, the chance that anyone whose true position is then
    known (``truth`` ``[A, F, 2]``) is within ``radius`` of the robot's own position (``robot`` ``[F, 2]``,
    NaN where the log's path ends), their modes weighted as the scene's (:func:`hstorch.eval.collision.
    anyone_within`; mapped through the forecast's ``collision_map`` where it has one); whether anyone was; the
    nearest of them; how many were known."""
    from ..eval.collision import anyone_within, chances_around

    p, dist, known = chances_around(forecast.means, forecast.covariances, truth, robot, radius)  # [A, F, M], [A, F]
    if getattr(forecast, "collision_map", None) is not None:
        p = forecast.collision_map.per_mode(p, forecast.weights, radius)
    chance = anyone_within(p, forecast.weights, axis=0) if len(p) else np.zeros(len(robot))  # [F]
    nearest = dist.min(0) if len(dist) else np.full(len(robot), np.inf)
    unknown = ~np.isfinite(robot).all(-1)
    return {"chance": np.where(unknown, np.nan, chance), "happened": np.where(unknown, np.nan, nearest <= radius),
            "nearest": np.where(np.isfinite(nearest) & ~unknown, nearest, np.nan), "tracks_known": known.sum(0)}


def prediction_frames(times: np.ndarray, every: int = 1, period: float | None = None) -> np.ndarray:
    """Indices of the frames (at sorted ``times``) to predict at: every ``every``-th frame, or, with
    ``period``, the first frame and then the first one at least ``period`` seconds after the last
    prediction (a robot's planning cycle, for a log stamped detection by detection)."""
    if period is None:
        return np.arange(0, len(times), every)
    out, last = [], -np.inf
    for k, t in enumerate(times):
        if t - last >= period * (1 - 1e-9):
            out.append(k)
            last = t
    return np.asarray(out, dtype=np.int64)


def replay(recording: Recording, predictor: Predictor, out: str | Path, every: int = 1, gif_frames: int = 60,
           progress: bool = True, occupancy: float | None = None, period: float | None = None,
           modes: int | None = None, model_name: str | None = None, bag: str | None = None,
           frame_id: str | None = None, html_frames: int = 0, collision_radius: float | None = None) -> ReplayResult:
    """Stream ``recording`` through ``predictor`` (an update per frame, with the robot's position where the
    recording carries its path, a prediction every ``every`` frames, or every ``period`` seconds:
    :func:`prediction_frames`) and write ``out/predictions.parquet``,
    ``out/summary.json`` and ``out/replay.gif`` (``gif_frames`` evenly spaced predictions; 0: no GIF;
    ``occupancy``: a cell size in metres, to draw the predicted people per square metre beneath them;
    ``modes``: the table keeps the rows of each prediction's ``modes`` most likely modes only, a smaller
    file; the GIF and the summary still see every mode; ``model_name``: what the summary says ran).

    ``bag``: ``"ros2"`` (``out/markers``, a rosbag2 folder with MCAP storage) or ``"ros1"``
    (``out/markers.bag``): every forecast on ``/hst/forecast`` and the tracked people at every frame on
    ``/hst/people`` as MarkerArrays (:class:`hstorch.deploy.markerbag.MarkerBag`; ``modes`` of them per
    person, default 3), in ``frame_id`` (default: the recording's frame where it names one, else
    ``map``), for RViz or Foxglove.

    ``html_frames``: also ``out/replay.html``, a page of that many evenly spaced predictions (all when there
    are fewer) to scrub through, play, pan and zoom in a browser (:mod:`hstorch.viz_html`; ``modes`` of
    each, default 5); 0: none.

    A model with a point-cloud scene encoder gets the recording's static scene points
    (``meta["scene_points"]``; without them, those the predictor already holds).

    ``collision_radius`` (metres; for a recording that carries the robot's path): ``out/collisions.csv``,
    a row per prediction and future step: ``timestamp``, ``step``, ``future_time``, ``chance`` (that anyone
    whose true position is then known comes within the radius of the robot's own position then, from the
    forecast: :func:`collision_rows`), ``happened`` (whether anyone did), ``nearest`` (metres) and
    ``tracks_known``; the summary's ``collision`` holds their means, the Brier score and its skill over
    always predicting the rate observed: how far the forecast's chances held on this robot's log."""
    if every < 1:
        raise ValueError("every must be >= 1")
    if period is not None and (not period > 0 or every != 1):
        raise ValueError(f"period is seconds between predictions, > 0, instead of every; got {period!r}, "
                         f"every={every}")
    if modes is not None and modes < 1:
        raise ValueError(f"modes must be >= 1 (or None: all), got {modes!r}")
    if occupancy is not None and occupancy <= 0:  # before the replay, not after it
        raise ValueError(f"occupancy is a cell size in metres, > 0; got {occupancy!r}")
    if html_frames < 0:
        raise ValueError(f"html_frames must be >= 0 (0: no page), got {html_frames!r}")
    if bag not in (None, "ros1", "ros2"):
        raise ValueError(f"bag is 'ros2' or 'ros1' (or None), got {bag!r}")
    if collision_radius is not None:
        from ..eval.collision import check_radius

        check_radius(collision_radius)
        if getattr(predictor, "collision_map", None) is not None:
            predictor.collision_map.coefficients(collision_radius)  # (a radius it was not fitted for: refused now)
        if robot_positions(recording, np.zeros(1)) is None:
            raise ValueError(f"recording '{recording.name}' carries no robot path (meta robot), which the chance of "
                             "a collision is scored on: a ROS bag converted with --robot-frame, a JRDB scene or "
                             "hst data synth's crowd carry one")
    if getattr(predictor, "wants_scene_points", False):  # a model that sees the scene: the recording's points
        points = recording.scene_points()
        if points is not None:
            predictor.set_scene_points(points)
        elif predictor.scene_points is None and not predictor.memory_cell:
            raise ValueError(f"recording '{recording.name}' holds no static scene points (meta scene_points), "
                             "and this model reads them: give them (hst replay --scene-points FILE, --map-topic "
                             "TOPIC for a bag's map, or predictor.set_scene_points([P, 2]) before replay())")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    predictor.reset()
    stream = frames_of(recording)
    if not stream:
        raise ValueError(f"recording '{recording.name}' has no observed positions to replay")
    times = np.array([t for t, _ in stream])
    predict_at = prediction_frames(times, every, period)
    robot = robot_positions(recording, times)  # who is closest, as on the robot, when a path comes with it
    n_pred = len(predict_at)
    pick = set(np.linspace(0, n_pred - 1, min(gif_frames, n_pred)).astype(int).tolist()) if gif_frames else set()
    page_pick = set(np.linspace(0, n_pred - 1, min(html_frames, n_pred)).astype(int).tolist()) if html_frames else set()
    page_frames: list[dict] = []
    order = {k: i for i, k in enumerate(predict_at.tolist())}  # frame -> its prediction's index
    pred_path = out / "predictions.parquet"
    tmp = pred_path.with_name(pred_path.name + ".tmp")
    # the table goes to disk a row group at a time, and only the GIF's forecasts stay in memory: an hour of
    # a busy log is gigabytes of rows
    writer: pq.ParquetWriter | None = None
    pending: list[pd.DataFrame] = []
    held = 0
    id_dtype = recording.tracks["agent_id"].dtype

    def flush() -> None:
        nonlocal writer, held
        if not pending:
            return
        table = pd.concat(pending, ignore_index=True)
        table["agent_id"] = table["agent_id"].astype(id_dtype)
        arrow = pa.Table.from_pandas(table, preserve_index=False)
        if writer is None:
            writer = pq.ParquetWriter(tmp, arrow.schema)
        writer.write_table(arrow.cast(writer.schema))
        pending.clear()
        held = 0

    shown, ms, tracks = [], [], []
    bag_path = {"ros2": out / "markers", "ros1": out / "markers.bag"}
    markers = None
    if bag is not None:  # (rosbags, the ros extra, is imported then)
        meta = recording.meta if isinstance(recording.meta, dict) else {}
        markers = MarkerBag(bag_path[bag], ros1=bag == "ros1", frame_id=frame_id or meta.get("frame") or "map",
                            modes=modes or 3)
    scale_log: list[tuple[float, np.ndarray, np.ndarray]] = []  # (time, scales [F], positions [F]) a prediction
    truth = TrackTruth(recording, predictor.max_gap) if collision_radius is not None else None
    collided: list[pd.DataFrame] = []
    try:
        for k, (t, dets) in enumerate(tqdm(stream, desc="replay", unit="frame", disable=not progress)):
            predictor.update(t, dets, robot_position=None if robot is None else robot[k])
            if markers is not None:
                ids, positions, _, _ = predictor.history()
                markers.people(t, ids, positions, poses={agent: (d["keypoints"], d["head_yaw"]) for agent, d in
                                                         dets.items() if isinstance(d, dict)},
                               robot=None if robot is None else robot[k])
            i = order.get(k)
            if i is None:
                continue
            t0 = time.perf_counter()
            f = predictor.predict()
            ms.append((time.perf_counter() - t0) * 1000)
            if markers is not None:
                markers.forecast(t, f)
            tracks.append(len(f))
            if predictor.calibration is not None:  # the scales this prediction was served
                scale_log.append((t, predictor.calibration.scale.copy(), predictor.calibration.points.copy()))
            if truth is not None:
                rows = collision_rows(f, robot_path_at(recording, f.times), truth.at(f.track_ids, f.times),
                                      collision_radius)
                collided.append(pd.DataFrame({"timestamp": t, "step": np.arange(1, len(f.times) + 1),
                                              "future_time": f.times, **rows}))
            if i in pick:
                shown.append(f)
            if i in page_pick:
                page_frames.append(frame_record(f, modes or 5, None if robot is None else robot[k]))
            rows = f.to_frame(modes)
            if len(rows):
                pending.append(rows)
                held += len(rows)
                if held >= CHUNK_ROWS:
                    flush()
        flush()
    except BaseException:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)  # no half-written table left behind
        if markers is not None:
            markers.abort()
        raise
    if writer is None:  # nobody was ever predicted
        pd.DataFrame().to_parquet(tmp, index=False)
    else:
        writer.close()
    tmp.replace(pred_path)
    written = markers.close() if markers is not None else None
    for kind, path in bag_path.items():  # an earlier replay's bag of another kind, or when none is asked for
        if kind != bag:
            remove_bag(path)
    predict_ms = np.asarray(ms)
    gif = None
    if gif_frames:
        from ..viz import animate_forecasts

        gif = animate_forecasts(recording, shown, out / "replay.gif", num_hist=predictor.num_hist,
                                dt=predictor.dt, occupancy=occupancy, progress=progress)
    else:  # no GIF this time: an earlier replay's in the same folder would pass for this one's
        (out / "replay.gif").unlink(missing_ok=True)
    page = None
    if html_frames:
        page = write_replay_html(recording, page_frames, out / "replay.html", num_hist=predictor.num_hist,
                                 dt=predictor.dt, horizon=predictor.num_future * predictor.dt)
    else:  # likewise an earlier replay's page
        (out / "replay.html").unlink(missing_ok=True)
    scales_csv = scales_png = None
    if scale_log:
        scales_csv, scales_png = _write_scales(scale_log, out, predictor.dt)
    else:  # likewise an earlier replay's scales
        for name in ("cov_scales.csv", "cov_scales.png"):
            (out / name).unlink(missing_ok=True)
    collisions_csv, collision, collision_png = None, None, None
    (out / "collisions.png").unlink(missing_ok=True)  # (an earlier replay's: this one draws its own, or none)
    if truth is not None:
        collisions_csv, collision = _write_collisions(collided, out, collision_radius)
        collision["mapped"] = getattr(predictor, "collision_map", None) is not None
        collision_png = _plot_collisions(collisions_csv, out / "collisions.png", collision_radius, recording.name,
                                         collision["mapped"])
    else:  # likewise an earlier replay's
        (out / "collisions.csv").unlink(missing_ok=True)
    summary = {
        "recording": recording.name, "model": model_name, "frames": len(stream), "predictions": len(ms),
        "bag": None if written is None else {"path": written.name, "frame_id": markers.frame_id,
                                             "topics": [FORECAST_TOPIC, PEOPLE_TOPIC]},
        "dt_model": predictor.dt, "dt_recording": recording.dt,
        "tracks_per_prediction": {"mean": float(np.mean(tracks)), "max": int(max(tracks))},
        "predict_ms": {"median": float(np.median(predict_ms)), "p95": float(np.percentile(predict_ms, 95)),
                       "max": float(predict_ms.max())},
        "jumps": predictor.jumps,  # histories restarted where a track jumped (Predictor.restart_on_jump)
        # the online covariance scale of each future step at the end (Predictor(online_cov_scale=True))
        "cov_scale_online": None if predictor.calibration is None else predictor.calibration.scale.tolist(),
        # all it learnt (OnlineCovScale.load_state_dict picks it up; hst calibrate --from-online bakes it in)
        "cov_scale_online_state": None if predictor.calibration is None else predictor.calibration.state_dict(),
        "collision": collision,
    }
    sum_path = out / "summary.json"
    sum_path.write_text(json.dumps(summary, indent=2) + "\n")
    return ReplayResult(pred_path, sum_path, gif, len(stream), predict_ms, scales_csv, scales_png, written, page,
                        collisions_csv, collision_png)


def _write_collisions(parts: list[pd.DataFrame], out: Path, radius: float) -> tuple[Path, dict]:
    """``out/collisions.csv`` and the summary's ``collision``: over the rows where the robot's path is
    known, the mean chance, the rate it happened, the Brier score and its skill."""
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(
        columns=["timestamp", "step", "future_time", "chance", "happened", "nearest", "tracks_known"])
    path = out / "collisions.csv"
    table.to_csv(path, index=False)
    scored = table.dropna(subset=["chance"])
    p, o = scored["chance"].to_numpy(np.float64), scored["happened"].to_numpy(np.float64)
    from ..eval.collision import brier_skill

    figures = {"predicted": None, "observed": None, "brier": None, "skill": None}
    if len(o):
        rate, brier = float(o.mean()), float(np.mean((p - o) ** 2))
        figures = {"predicted": float(p.mean()), "observed": rate, "brier": brier, "skill": brier_skill(rate, brier)}
    return path, {"radius": float(radius), "steps": int(len(o)), **figures}  # (None, not NaN: JSON holds no NaN)


def _plot_collisions(table_path: Path, path: Path, radius: float, name: str, mapped: bool) -> Path | None:
    """``out/collisions.png``: the chance of anyone within ``radius`` of the robot, by bins of it, against
    how often anyone was (:func:`hstorch.viz.plot_collision_map`); None where no bin holds 30 steps."""
    from ..eval.collision import binned
    from ..viz import plot_collision_map

    table = pd.read_csv(table_path).dropna(subset=["chance"])
    rows = {"mapped" if mapped else "as forecast": binned(table["chance"].to_numpy(), table["happened"].to_numpy())}
    try:
        return plot_collision_map({f"within {radius:g} m": rows}, path, title=f"{name}: the robot on its own path",
                                  xlabel="predicted chance that anyone comes within the radius of the robot",
                                  ylabel="share of those prediction steps where anyone did")
    except ValueError:  # too few steps for a bin of 30
        return None


def _write_scales(log: list[tuple[float, np.ndarray, np.ndarray]], out: Path, dt: float) -> tuple[Path, Path]:
    """``out/cov_scales.csv`` (a row per prediction and future step: ``timestamp``, ``step``, ``horizon_s``,
    ``scale``, ``positions``, the scored positions behind it) and its plot, ``out/cov_scales.png``."""
    from ..viz import plot_cov_scales

    times = np.array([t for t, _, _ in log])
    scales, points = np.stack([s for _, s, _ in log]), np.stack([p for _, _, p in log])  # [P, F]
    P, F = scales.shape
    table = pd.DataFrame({"timestamp": np.repeat(times, F), "step": np.tile(np.arange(1, F + 1), P),
                          "horizon_s": np.tile(np.arange(1, F + 1) * dt, P), "scale": scales.ravel(),
                          "positions": points.ravel()})
    csv = out / "cov_scales.csv"
    table.to_csv(csv, index=False)
    return csv, plot_cov_scales(times, scales, out / "cov_scales.png", dt=dt)
