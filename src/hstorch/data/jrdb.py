"""JRDB readers: the files of the JRDB release and of the HST authors' preprocessing, read into tables.

Formats as recorded in ``docs/jrdb.md`` (from the JRDB toolkit and the authors' code). Each reader checks
what it reads and fails with a :class:`~hstorch.data.schema.DataFormatError` that names the file, the frame
key (or line) and the field. Where the format is inferred rather than documented, the reader is tolerant:
extra keys are ignored, frame keys may end in ``.pcd``, ``.pcb`` or ``.jpg`` (only the number counts).

Frames: JRDB's "base" frame is x forward, y left, z up (metres); the lower velodyne sits 0.13511 m below
it. Leaderboard tracker files use KITTI camera axes (x right, y down, z forward).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .schema import DataFormatError, keypoint_reach_message, keypoints_out_of_reach

LOWER_VELODYNE_BELOW_BASE = 0.13511  # m, the JRDB calibration
DETECTION_SENSOR_HEIGHT = 0.606982  # m: the authors shift detection boxes by this into the sensor frame
BOX_FIELDS = ("cx", "cy", "cz", "l", "w", "h", "rot_z")
_FRAME_KEY = re.compile(r"^(\d+)(\.\w+)?$")
_LABEL_ID = re.compile(r"^([A-Za-z_]+):(-?\d+)$")


def _load_json(path: Path, top: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise
    except json.JSONDecodeError as e:
        raise DataFormatError(f"not valid JSON ({e.msg})", path=path, line=e.lineno) from None
    if not isinstance(data, dict) or not isinstance(data.get(top), dict):
        raise DataFormatError(f"expected an object with a '{top}' object at the top level", path=path)
    return data[top]


def frame_number(key: str, path: Path) -> int:
    """``"000123.pcd"`` -> 123."""
    m = _FRAME_KEY.match(str(key))
    if not m:
        raise DataFormatError(f"frame key '{key}' is not a frame number such as '000123.pcd'", path=path)
    return int(m.group(1))


def check_label_id(label_id: Any, path: Path, where: str) -> str:
    if not isinstance(label_id, str) or not _LABEL_ID.match(label_id):
        raise DataFormatError(f"{where}: unknown label id {label_id!r} (expected 'pedestrian:<number>')",
                              path=path, column="label_id")
    return label_id


def _entries(path: Path, top: str, what: str):  # noqa: ANN202
    """Every (frame, entry, where) of a ``{top: {frame_key: [entry, ...]}}`` file, checked to be objects."""
    for key, entries in _load_json(path, top).items():
        frame = frame_number(key, path)
        if not isinstance(entries, list):
            raise DataFormatError(f"frame '{key}': expected a list of {what}s", path=path)
        for j, e in enumerate(entries):
            where = f"frame '{key}', {what} {j}"
            if not isinstance(e, dict):
                raise DataFormatError(f"{where}: expected an object", path=path)
            yield frame, e, where


def _box(entry: dict, path: Path, where: str) -> list[float]:
    box = entry.get("box")
    if not isinstance(box, dict):
        raise DataFormatError(f"{where}: no 'box' object", path=path, column="box")
    out = []
    for f in BOX_FIELDS:
        v = box.get(f)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise DataFormatError(f"{where}: box field '{f}' is {v!r}, not a finite number", path=path,
                                  column=f"box.{f}")
        out.append(float(v))
    return out


def read_labels_3d(path: str | Path) -> pd.DataFrame:
    """``labels_3d/<scene>.json`` (or the authors' ``labels_detections_3d``): one row per (frame, box), with
    ``frame``, ``agent_id`` (the whole label id), the box (``cx`` .. ``rot_z``) and ``distance``."""
    path = Path(path)
    rows, frames = [], []
    for key, entries in _load_json(path, "labels").items():
        frame = frame_number(key, path)
        frames.append(frame)
        if not isinstance(entries, list):
            raise DataFormatError(f"frame '{key}': expected a list of boxes", path=path)
        seen: set[str] = set()
        for j, e in enumerate(entries):
            where = f"frame '{key}', box {j}"
            if not isinstance(e, dict):
                raise DataFormatError(f"{where}: expected an object", path=path)
            label = check_label_id(e.get("label_id"), path, where)
            if label in seen:
                raise DataFormatError(f"{where}: label id '{label}' twice in one frame", path=path,
                                      column="label_id")
            seen.add(label)
            attrs = e.get("attributes") if isinstance(e.get("attributes"), dict) else {}
            dist = attrs.get("distance")
            rows.append((frame, label, *_box(e, path, where),
                         float(dist) if isinstance(dist, (int, float)) else math.nan))
    df = pd.DataFrame(rows, columns=["frame", "agent_id", *BOX_FIELDS, "distance"])
    df = df.sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)
    df.attrs["frames"] = sorted(frames)  # every frame key of the file, empty ones included
    return df


def read_detections_3d(path: str | Path) -> pd.DataFrame:
    """``detections_3d/<scene>.json`` (the JRDB 2019 train detections): ``frame``, the box, ``score``."""
    path = Path(path)
    rows = []
    for frame, e, where in _entries(path, "detections", "detection"):
        score = e.get("score", math.nan)
        if not isinstance(score, (int, float)):
            raise DataFormatError(f"{where}: score {score!r} is not a number", path=path, column="score")
        rows.append((frame, *_box(e, path, where), float(score)))
    df = pd.DataFrame(rows, columns=["frame", *BOX_FIELDS, "score"])
    return df.sort_values("frame", kind="stable").reset_index(drop=True)


TRACKER_COLUMNS = ("frame", "track_id", "type", "truncated", "occluded", "alpha", "bb_left", "bb_top",
                   "bb_width", "bb_height", "x", "y", "z", "l", "h", "w", "rotation_y", "score")


def read_tracker_txt(path: str | Path) -> pd.DataFrame:
    """A leaderboard tracker file (KITTI tracking style, space separated, no header, 18 columns; the
    dimensions in the order l, h, w as the JRDB toolkit's reader takes them). Positions stay in the
    camera axes; :func:`camera_to_sensor` moves them."""
    path = Path(path)
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 18:
            raise DataFormatError(f"expected 18 space-separated fields, got {len(parts)}", path=path, line=n)
        try:
            frame, track = int(parts[0]), int(parts[1])
        except ValueError:
            raise DataFormatError("frame and track id must be integers", path=path, line=n,
                                  column="frame" if not parts[0].lstrip("-").isdigit() else "track_id") from None
        values = []
        for name, v in zip(TRACKER_COLUMNS[3:], parts[3:], strict=True):
            try:
                values.append(float(v))
            except ValueError:
                raise DataFormatError(f"'{v}' is not a number", path=path, line=n, column=name) from None
        if frame < 0:
            raise DataFormatError(f"negative frame {frame}", path=path, line=n, column="frame")
        rows.append((frame, track, parts[2], *values))
    df = pd.DataFrame(rows, columns=list(TRACKER_COLUMNS))
    dup = df.duplicated(["frame", "track_id"])
    if dup.any():
        i = int(np.flatnonzero(dup.to_numpy())[0])
        raise DataFormatError(f"track {df.track_id[i]} twice in frame {df.frame[i]}", path=path, column="track_id")
    return df


def camera_to_sensor(xyz_cam: np.ndarray) -> np.ndarray:
    """KITTI camera axes (x right, y down, z forward; y at the bottom of the box) -> the lower-velodyne
    frame (x forward, y left, z up) as the authors convert tracker output: ``(z, -x, -y + 0.13511)``."""
    xyz_cam = np.asarray(xyz_cam, dtype=np.float64)
    x, y, z = xyz_cam[..., 0], xyz_cam[..., 1], xyz_cam[..., 2]
    return np.stack([z, -x, -y + LOWER_VELODYNE_BELOW_BASE], -1)


def read_odometry(path: str | Path) -> pd.DataFrame:
    """``odometry/<scene>.json``: the robot pose per frame (``x, y, z``, quaternion ``qx, qy, qz, qw``),
    dense from frame 0 (the authors index it by position, so a gap would shift every later pose)."""
    path = Path(path)
    rows = []
    for key, e in _load_json(path, "odometry").items():
        frame = frame_number(key, path)
        where = f"frame '{key}'"
        pos, ori = (e or {}).get("position"), (e or {}).get("orientation")
        if not isinstance(pos, dict) or not isinstance(ori, dict):
            raise DataFormatError(f"{where}: needs 'position' {{x, y, z}} and 'orientation' {{x, y, z, w}}", path=path)
        vals = []
        for obj, fields, name in ((pos, "xyz", "position"), (ori, "xyzw", "orientation")):
            for f in fields:
                v = obj.get(f)
                if not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise DataFormatError(f"{where}: {name}.{f} is {v!r}, not a finite number", path=path,
                                          column=f"{name}.{f}")
                vals.append(float(v))
        q = np.array(vals[3:])
        if not 0.9 < np.linalg.norm(q) < 1.1:
            raise DataFormatError(f"{where}: orientation is not a unit quaternion (norm {np.linalg.norm(q):.3f})",
                                  path=path, column="orientation")
        rows.append((frame, *vals))
    df = pd.DataFrame(rows, columns=["frame", "x", "y", "z", "qx", "qy", "qz", "qw"]).sort_values("frame")
    df = df.reset_index(drop=True)
    expected = np.arange(len(df))
    if len(df) and not np.array_equal(df["frame"].to_numpy(), expected):
        first = int(np.flatnonzero(df["frame"].to_numpy() != expected)[0])
        raise DataFormatError(f"frames are not contiguous from 0: frame {first} is missing (found "
                              f"{int(df['frame'].iloc[first])} next)", path=path, column="frame")
    return df


def check_odometry_covers(odometry: pd.DataFrame, frames: np.ndarray, path: str | Path, what: str) -> None:
    """Every frame of ``what`` must have a robot pose."""
    missing = np.setdiff1d(np.unique(frames), odometry["frame"].to_numpy())
    if len(missing):
        raise DataFormatError(f"no odometry for frame {int(missing[0])} of {what} "
                              f"({len(missing)} frame(s) missing; the file has 0..{len(odometry) - 1})", path=path)


def read_keypoints(path: str | Path, known_ids: set[str] | None = None) -> pd.DataFrame:
    """The authors' per-scene keypoints JSON: ``frame``, ``agent_id`` and ``keypoints`` (an array [33, 3]
    per row; NaN = missing). With ``known_ids``, a label id that is not among them is an error."""
    path = Path(path)
    rows = []
    for frame, e, where in _entries(path, "labels", "entry"):
        label = check_label_id(e.get("label_id"), path, where)
        if known_ids is not None and label not in known_ids:
            raise DataFormatError(f"{where}: unknown label id '{label}' (not a track of this scene)",
                                  path=path, column="label_id")
        kp = e.get("keypoints")
        try:
            arr = np.array([math.nan if v is None else v for v in kp], dtype=np.float32)
        except (TypeError, ValueError):
            raise DataFormatError(f"{where}: keypoints must be 99 numbers (NaN = missing)", path=path,
                                  column="keypoints") from None
        if arr.shape != (99,):
            raise DataFormatError(f"{where}: keypoints must be 99 numbers, got {arr.size}", path=path,
                                  column="keypoints")
        if np.isinf(arr).any():
            raise DataFormatError(f"{where}: keypoints hold inf", path=path, column="keypoints")
        if (bad := keypoints_out_of_reach(arr.reshape(1, 33, 3))) is not None:
            _, lm, dist = bad
            raise DataFormatError(f"{where}: {keypoint_reach_message(lm, arr.reshape(33, 3)[lm], dist)}", path=path,
                                  column="keypoints")
        rows.append((frame, label, arr.reshape(33, 3)))
    return pd.DataFrame(rows, columns=["frame", "agent_id", "keypoints"])


def quaternion_yaw(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Rotation about +z of xyzw quaternions (the z Euler angle, radians)."""
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def quaternion_matrix(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices of (normalised) xyzw quaternions."""
    q = np.stack([qx, qy, qz, qw], -1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def odometry_poses(frames: np.ndarray, odometry: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """``T_or(t) = T_wr(0)^-1 T_wr(t)`` at the given frames: rotations ``[N, 3, 3]`` and translations ``[N, 3]``
    into the fixed frame of the first robot pose."""
    o = odometry.set_index("frame")
    p = o.loc[frames, ["x", "y", "z"]].to_numpy()
    R = quaternion_matrix(*(o.loc[frames, c].to_numpy() for c in ("qx", "qy", "qz", "qw")))
    first = odometry.iloc[0]
    R0 = quaternion_matrix(*(np.asarray(first[c]) for c in ("qx", "qy", "qz", "qw")))
    p0 = first[["x", "y", "z"]].to_numpy(dtype=np.float64)
    return R0.T @ R, (R0.T @ (p - p0).T).T


def to_odometry_frame(frames: np.ndarray, xyz: np.ndarray, odometry: pd.DataFrame,
                      keypoints: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Robot-frame points at the given frames -> the fixed frame of the first robot pose
    (``T_or(t) = T_wr(0)^-1 T_wr(t)``). Keypoints (offsets, [..., 33, 3]) are rotated only."""
    R_or, t_or = odometry_poses(frames, odometry)  # [N, 3, 3], [N, 3]
    out = (R_or @ np.asarray(xyz, dtype=np.float64)[..., None])[..., 0] + t_or
    kp = None
    if keypoints is not None:
        kp = np.einsum("nij,nkj->nki", R_or, np.asarray(keypoints, dtype=np.float64)).astype(np.float32)
    return out, kp


def read_pcd(path: str | Path) -> np.ndarray:
    """A lidar scan (``pointclouds/lower_velodyne/<scene>/NNNNNN.pcd``; ascii, binary or binary_compressed)
    -> ``[N, 3]`` float32 x, y, z in the sensor frame; points with a non-finite coordinate are dropped.
    Needs the ``jrdb`` extra (pypcd4)."""
    path = Path(path)
    try:
        from pypcd4 import PointCloud
    except ImportError:
        raise ImportError("reading JRDB point clouds needs pypcd4: pip install 'hstorch[jrdb]'") from None
    try:
        cloud = PointCloud.from_path(path)
    except Exception as err:  # the library raises several kinds on a malformed header or body
        raise DataFormatError(f"not a readable PCD file: {err}", path=path) from None
    missing = [c for c in ("x", "y", "z") if c not in cloud.fields]
    if missing:
        raise DataFormatError(f"the point cloud has no field {missing[0]!r} (fields: {list(cloud.fields)})",
                              path=path, column=missing[0])
    xyz = np.asarray(cloud.numpy(("x", "y", "z")), dtype=np.float32).reshape(-1, 3)
    return xyz[np.isfinite(xyz).all(axis=1)]
