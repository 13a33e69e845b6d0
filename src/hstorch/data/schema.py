"""The canonical track table: the one data form every reader converts into.

A :class:`Recording` is one table with a row per agent per frame, plus the time step ``dt`` of its
frame grid. Columns (NaN = missing):

==============  =========  ========================================================================
column          dtype      meaning
==============  =========  ========================================================================
``timestamp``   float64    seconds; on the grid ``t0 + k * dt`` to cut windows (``resample.to_grid``)
``frame``       int64      frame number as the source numbered it (kept for traceability)
``agent_id``    int64/str  track id, unique per frame
``x``, ``y``    float64    position in metres, world frame (NaN: position not observed)
``z``           float64    optional; height in metres
``head_yaw``    float64    optional; head orientation about +z in radians, world frame
``kp00_x`` ...  float32    optional; the 33 BlazePose keypoints x/y/z (``kp00_x`` .. ``kp32_z``,
                           99 columns) in metres, body-centred, axes aligned with the world frame
==============  =========  ========================================================================

Stored as Parquet; the recording's name, ``dt`` and source travel in the file's key-value metadata.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .._summary import count

NUM_KEYPOINTS = 33
REQUIRED_COLUMNS = ("timestamp", "frame", "agent_id", "x", "y")
KEYPOINT_COLUMNS = tuple(f"kp{i:02d}_{c}" for i in range(NUM_KEYPOINTS) for c in "xyz")
OPTIONAL_COLUMNS = ("z", "head_yaw", *KEYPOINT_COLUMNS)
ALL_COLUMNS = (*REQUIRED_COLUMNS, *OPTIONAL_COLUMNS)
_METADATA_KEY = b"hstorch"
GRID_TOLERANCE = 1e-3  # fraction of dt a timestamp may sit off its grid point


class DataFormatError(ValueError):
    """Bad input data. The message names the file, line and column where it can."""

    def __init__(self, message: str, *, path: str | Path | None = None, line: int | None = None,
                 column: str | None = None) -> None:
        where = []
        if path is not None:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if column is not None:
            where.append(f"column '{column}'")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)
        self.path, self.line, self.column = path, line, column


def unknown_dt(rec: Recording) -> ValueError:
    """The error for a recording whose step could not be inferred (fewer than two timestamps)."""
    return ValueError(f"{rec.source or rec.name}: its step (dt) is unknown: it has fewer than two timestamps to "
                      "infer it from; pass --dt SECONDS (in Python: read_recording(..., dt=...))")


@dataclass
class Recording:
    """One recording in canonical form: ``tracks`` (see module docstring) and its frame step ``dt``."""

    tracks: pd.DataFrame
    dt: float | None
    name: str = "recording"
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = [c for c in REQUIRED_COLUMNS if c not in self.tracks.columns]
        if missing:
            raise DataFormatError(f"canonical table lacks columns {missing}", path=self.source or None)
        unknown = [c for c in self.tracks.columns if c not in ALL_COLUMNS]
        if unknown:
            raise DataFormatError(f"unknown columns {unknown}; allowed: {list(REQUIRED_COLUMNS)} + "
                                  "z, head_yaw, kp00_x..kp32_z", path=self.source or None)
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt}")

    def __repr__(self) -> str:  # a line, not the table
        t = self.tracks["timestamp"]
        span = f", {float(t.max() - t.min()):g} s" if len(t) else ""
        extras = "".join(f", {what}" for what, has in (("keypoints", self.has_keypoints),
                                                       ("head_yaw", self.has_head_yaw)) if has)
        dt = "dt unknown" if self.dt is None else f"dt {self.dt:g} s"
        return (f"Recording({self.name!r}, {dt}, {count(len(self.tracks), 'row')}, "
                f"{count(self.tracks['agent_id'].nunique(), 'track')}{span}{extras}"
                + (f", from {self.source!r}" if self.source else "") + ")")

    # -- views ---------------------------------------------------------------------------------------
    @property
    def num_rows(self) -> int:
        return len(self.tracks)

    @property
    def has_keypoints(self) -> bool:
        return KEYPOINT_COLUMNS[0] in self.tracks.columns

    @property
    def has_head_yaw(self) -> bool:
        return "head_yaw" in self.tracks.columns

    def agent_ids(self) -> np.ndarray:
        return pd.unique(self.tracks["agent_id"])

    def steps(self) -> np.ndarray:
        """Integer step index of every row on the grid ``t0 + k * dt`` (``t0`` = first timestamp)."""
        if self.dt is None:
            raise unknown_dt(self)
        t = self.tracks["timestamp"].to_numpy(np.float64)
        if t.size == 0:
            return np.zeros(0, np.int64)
        k = (t - t.min()) / self.dt
        steps = np.rint(k).astype(np.int64)
        off = _off_grid(t, self.dt)
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise DataFormatError(
                f"timestamp {t[i]} is not on the dt={self.dt:g} s grid; put the recording on one: "
                f"`hst data convert {self.source or self.name} --resample {self.dt:g}`, `--resample DT` of hst "
                "train / eval / calibrate, or hstorch.data.resample.to_grid",
                path=self.source or self.name, column="timestamp")
        return steps

    def on_grid(self) -> bool:
        """Whether every timestamp lies on the grid ``t0 + k * dt`` (False when ``dt`` is unknown)."""
        return self.dt is not None and on_grid(self.tracks["timestamp"].to_numpy(np.float64), self.dt)

    def keypoints(self) -> np.ndarray | None:
        """Keypoints as ``[rows, 33, 3]`` float32, or None when the table has none."""
        if not self.has_keypoints:
            return None
        return self.tracks[list(KEYPOINT_COLUMNS)].to_numpy(np.float32).reshape(-1, NUM_KEYPOINTS, 3)

    def scene_points(self) -> np.ndarray | None:
        """The static scene (walls, a lidar map) the recording carries in ``meta["scene_points"]`` (``x`` and
        ``y`` lists, metres, the tracks' frame) as ``[P, 2]`` float64, or None without one."""
        points = self.meta.get("scene_points") if isinstance(self.meta, dict) else None
        if not points:
            return None
        where = self.source or self.name
        try:
            x, y = (np.asarray(points[c], np.float64).reshape(-1) for c in ("x", "y"))
        except (KeyError, TypeError, ValueError):
            raise DataFormatError("meta scene_points must be {'x': [...], 'y': [...]} in metres",
                                  path=where, column="meta.scene_points") from None
        if len(x) != len(y):
            raise DataFormatError(f"meta scene_points has {len(x)} x and {len(y)} y values",
                                  path=where, column="meta.scene_points")
        return np.stack([x, y], -1)

    # -- storage -------------------------------------------------------------------------------------
    def to_parquet(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_pandas(self.tracks, preserve_index=False)
        meta = {"name": self.name, "dt": self.dt, "source": self.source, "meta": self.meta}
        table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                               _METADATA_KEY: json.dumps(meta).encode()})
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(table, tmp)
        tmp.replace(path)
        return path

    @staticmethod
    def recorded_dt(path: str | Path) -> float | None:
        """The ``dt`` a Parquet file written by :meth:`to_parquet` records (None for any other file)."""
        raw = (pq.read_schema(path).metadata or {}).get(_METADATA_KEY)
        dt = json.loads(raw).get("dt") if raw else None
        return float(dt) if isinstance(dt, int | float) and dt > 0 else None

    @staticmethod
    def recorded_meta(path: str | Path) -> dict[str, Any]:
        """The ``meta`` a Parquet file written by :meth:`to_parquet` records (the robot's path, scene points,
        ...; empty for any other file)."""
        raw = (pq.read_schema(path).metadata or {}).get(_METADATA_KEY)
        meta = json.loads(raw).get("meta") if raw else None
        return meta if isinstance(meta, dict) else {}

    @classmethod
    def from_parquet(cls, path: str | Path) -> Recording:
        table = pq.read_table(path)
        raw = (table.schema.metadata or {}).get(_METADATA_KEY)
        meta = json.loads(raw) if raw else {}
        return cls(tracks=table.to_pandas(), dt=meta.get("dt"), name=meta.get("name", Path(path).stem),
                   source=meta.get("source", str(path)), meta=meta.get("meta", {}))


def _off_grid(t: np.ndarray, dt: float) -> np.ndarray:
    """Which timestamps lie off ``t0 + k * dt`` (``t0`` the first) by more than ``GRID_TOLERANCE * dt``."""
    if t.size == 0:
        return np.zeros(0, bool)
    k = (t - t.min()) / dt
    return np.abs(k - np.rint(k)) > GRID_TOLERANCE


def on_grid(timestamps: np.ndarray, dt: float) -> bool:
    """Whether every timestamp lies on ``t0 + k * dt`` (``t0`` the first), within ``GRID_TOLERANCE * dt``."""
    return not _off_grid(np.asarray(timestamps, np.float64), dt).any()


def _track_steps(tracks: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Time gaps ``[K]`` and displacements ``[K, 2]`` between consecutive observations of one track at
    distinct times, over all tracks."""
    t = tracks["timestamp"].to_numpy(np.float64)
    ids = pd.factorize(tracks["agent_id"])[0]
    order = np.lexsort((t, ids))
    t, ids = t[order], ids[order]
    gaps = np.diff(t)
    same = (np.diff(ids) == 0) & (gaps > 0)
    return gaps[same], np.diff(tracks[["x", "y"]].to_numpy(np.float64)[order], axis=0)[same]


FAR_APART = 1e5
"""Metres: people seen at one time further apart than this are an error (a tracker's placeholder such as 1e9
for a lost track, or another unit). The model works in float32 about the scene's mean position, so one such
agent takes the precision of every other's prediction."""


JUMP_SPEED = 10.0
"""m/s: no one walks or runs faster than this between two observations (the ETH/UCY files peak at 6.5)."""

JUMP_DISTANCE = 1.5
"""Metres: a track that moves further than this between two of its observations, faster than ``JUMP_SPEED``,
jumps: a tracker's id switch (the id passed to another person) or a lost track taken up elsewhere. Below
this distance a fast step is detection noise over a short gap (0.5 m in 1/15 s is 7.5 m/s)."""


def track_jumps(tracks: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Row indices ``(before, after)`` ``[K]`` of each jump of ``tracks``: consecutive observations (finite
    positions, distinct times) of one track more than ``JUMP_DISTANCE`` metres apart at more than
    ``JUMP_SPEED``, in the order of their ``after`` rows."""
    xy = tracks[["x", "y"]].to_numpy(np.float64)
    t = tracks["timestamp"].to_numpy(np.float64)
    codes = pd.factorize(tracks["agent_id"])[0]
    rows = np.flatnonzero(np.isfinite(xy).all(1))
    order = rows[np.lexsort((t[rows], codes[rows]))]  # each track's observations in time order
    same = np.diff(codes[order]) == 0
    gap = np.diff(t[order])
    dist = np.hypot(*np.diff(xy[order], axis=0).T)
    jump = same & (gap > 0) & (dist > JUMP_DISTANCE) & (dist > JUMP_SPEED * gap)
    before, after = order[:-1][jump], order[1:][jump]
    first = np.argsort(after, kind="stable")
    return before[first], after[first]


def split_at_jumps(tracks: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """``tracks`` with each track cut at its jumps (``track_jumps``): the rows from the k-th jump on get the
    id ``"<id>~k"`` (ids become strings when any track is cut), and the number of cuts. Rows keep their
    order; a table without jumps comes back as it is."""
    _, after = track_jumps(tracks)
    if not after.size:
        return tracks, 0
    t = tracks["timestamp"].to_numpy(np.float64)
    codes = pd.factorize(tracks["agent_id"])[0]
    order = np.lexsort((np.arange(len(t)), t, codes))  # each track's rows in time order
    starts = np.zeros(len(t), np.int64)
    starts[after] = 1
    k = np.empty(len(t), np.int64)
    k[order] = pd.Series(starts[order]).groupby(codes[order]).cumsum().to_numpy()  # cuts so far in the track
    names = tracks["agent_id"].astype(str)
    out = tracks.copy()
    out["agent_id"] = names.where(k == 0, names + "~" + pd.Series(k, index=names.index).astype(str))
    return out, int(after.size)


KEYPOINT_REACH = 3.0
"""Metres: no keypoint of a body lies this far from its mid-hip centre (a raised hand is about 1.4 m from
it). A keypoint further out is in another frame or unit: world or camera coordinates, millimetres, pixels."""


def beyond_reach(keypoints: np.ndarray) -> np.ndarray:
    """``[N, 33]`` bool: which keypoints of ``[N, 33, 3]`` (NaN = missing, never beyond) lie more than
    ``KEYPOINT_REACH`` metres from the body centre."""
    kp = np.asarray(keypoints, dtype=np.float32)
    return np.einsum("nkc,nkc->nk", kp, kp) > KEYPOINT_REACH**2  # squared distances; NaN compares False


def keypoints_out_of_reach(keypoints: np.ndarray) -> tuple[int, int, float] | None:
    """The first ``(row, landmark, distance)`` of ``keypoints`` ``[N, 33, 3]`` (NaN = missing) more than
    ``KEYPOINT_REACH`` metres from the body centre, or None."""
    kp = np.asarray(keypoints, dtype=np.float32)
    far = np.argwhere(beyond_reach(kp))
    if not len(far):
        return None
    row, lm = (int(v) for v in far[0])
    return row, lm, float(np.linalg.norm(kp[row, lm].astype(np.float64)))


def keypoint_reach_message(landmark: int, point: np.ndarray, distance: float, where: str = "") -> str:
    """Why a keypoint more than ``KEYPOINT_REACH`` from the body centre is refused, naming it (and ``where``,
    e.g. " (row 2)", after the finding)."""
    from ..pose.skeleton import LANDMARKS

    x, y, z = (float(v) for v in point)
    return (f"keypoint kp{landmark:02d} ({LANDMARKS[landmark]}) is at ({x:.4g}, {y:.4g}, {z:.4g}), {distance:.3g} m "
            f"from the body centre{where}, and no body reaches {KEYPOINT_REACH:g} m: keypoints are metres centred on "
            "the mid-hip point, in the world's axes (docs/pose.md). World or camera coordinates? Subtract the "
            "mid-hip point. Millimetres or pixels? Give metres")


def track_step(tracks: pd.DataFrame) -> float | None:
    """The step of a log whose tracks are timestamped one by one: the median gap between consecutive
    observations of one track, over all tracks, taken over the gaps of a single step only (None when no
    track has two distinct timestamps).

    A tracker that misses detections leaves gaps of two or three steps, which pull the plain median up
    (a 3 Hz log with a fifth of its detections dropped reads 0.34 s): the median is taken again over the
    gaps under 1.5 times the last one until it settles, which keeps one step's gaps alone while at most
    about half the detections are missing; then the sum of the gaps of one to four steps over their
    number of steps."""
    gaps, _ = _track_steps(tracks)
    if not gaps.size:
        return None
    step = float(np.median(gaps))
    for _ in range(20):
        single = gaps[gaps < 1.5 * step]
        new = float(np.median(single)) if single.size else step
        if new == step:
            break
        step = new
    # then made precise by the gaps of one to four steps together: consecutive gaps share a timestamp, so
    # their sum over a track is good to two stamps' jitter, where the median of n gaps is good to 1/sqrt(n)
    # of one gap's (1/15 s against 0.066 s with a fifth of a step's jitter and a quarter missed)
    for _ in range(2):
        k = np.round(gaps / step)
        use = (k >= 1) & (k <= 4)  # not chosen by how near a whole step each is: that would bias the sum
        if not use.any():
            break
        step = float(gaps[use].sum() / k[use].sum())
    return step


def round_step(step: float) -> float:
    """A measured step (seconds) put on the round value it stands for: the step of a whole or half rate
    in Hz up to 60 Hz when one lies within 1% of it (1/15 s for 0.0667, 1/3 s for 0.334, 1/7.5 s for
    0.1332), else ``step`` to two significant digits (0.34, 0.012), so that a jittered 15 Hz log gets
    15 Hz, not 0.067 s."""
    if not step > 0:
        raise ValueError(f"a step must be positive, got {step}")
    rates = [n / 2 for n in range(1, 121)]  # 0.5 .. 60 Hz by halves
    rate = min(rates, key=lambda r: abs(1 / r - step))
    return 1 / rate if abs(1 / rate - step) <= 0.01 * step else float(f"{step:.2g}")


def median_speed(tracks: pd.DataFrame) -> float:
    """The median speed (m/s) between consecutive observations of one track, over all tracks (0 when no
    track has two observations at distinct times)."""
    gaps, moves = _track_steps(tracks)
    speed = np.hypot(moves[:, 0], moves[:, 1]) / gaps
    return float(np.nanmedian(speed)) if np.isfinite(speed).any() else 0.0


def infer_step(tracks: pd.DataFrame) -> tuple[float | None, str]:
    """The ``dt`` of a track table, and how it was found: the most common gap between timestamps when
    every row lies on that grid; else (a log stamped detection by detection) the median gap within
    tracks (:func:`track_step`) on its round value (:func:`round_step`: 0.1 for a jittered 10 Hz log,
    1/15 s for a 15 Hz one)."""
    t = tracks["timestamp"].to_numpy(np.float64)
    dt = infer_dt(t)
    if dt is None or on_grid(t, dt):
        return dt, "inferred: most common gap between timestamps"
    step = track_step(tracks)
    dt = round_step(step) if step else dt
    return dt, (f"inferred: the timestamps lie on no grid; {dt:g} s ({1 / dt:g} Hz) is the median gap within "
                f"tracks (of one step), {step:.4g} s, on its round value (resample "
                "before cutting windows: --resample DT)")


def infer_dt(timestamps: np.ndarray) -> float | None:
    """The most common gap between consecutive distinct timestamps (None with fewer than two), made precise
    by the whole span: timestamps since the epoch (1.7e9 s) carry only about 2e-7 s, so one gap of a 10 Hz
    log reads 0.0999999 or 0.1000001, while the span over its n steps gives 0.1 to 1e-9."""
    u = np.unique(np.asarray(timestamps, np.float64))
    if u.size < 2:
        return None
    gaps = np.round(np.diff(u), 9)
    values, counts = np.unique(gaps, return_counts=True)
    gap = float(values[np.argmax(counts)])
    span = float(u[-1] - u[0])
    n = max(round(span / gap), 1)
    # the digits the span can tell: its ends are good to about a float's spacing at their magnitude
    resolution = 4 * float(np.spacing(max(abs(u[0]), abs(u[-1])))) / n
    fine = round(span / n, int(np.clip(np.floor(-np.log10(resolution)), 0, 12)))
    return fine if abs(fine - gap) <= GRID_TOLERANCE * gap else gap
