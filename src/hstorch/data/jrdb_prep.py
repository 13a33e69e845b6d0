"""The HST authors' adaptation of JRDB for prediction, one documented function per step (docs/jrdb.md).

1. :func:`match_detections`: training tracks from the 2019 detections, matched to the hand-labelled boxes
   by Hungarian matching on 1 - bird's-eye-view IoU (the hand-labelled tracks are over-smoothed);
2. :func:`~hstorch.data.jrdb.camera_to_sensor` for the test tracker's output;
3. :func:`~hstorch.data.jrdb.to_odometry_frame`: everything into the fixed frame of the first robot pose;
4. :func:`within_distance`: the 15 m preprocessing filter (the 7 m rule applies per window);
5. :func:`phase_streams`: 15 Hz -> 3 Hz, all five phase offsets kept as separate streams;
6. (optional) :func:`scene_points`: the lower-velodyne scans as one static point set per scene.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import shapely
from scipy.optimize import linear_sum_assignment

from .jrdb import BOX_FIELDS, DETECTION_SENSOR_HEIGHT, odometry_poses


def bev_polygons(boxes: np.ndarray) -> np.ndarray:
    """Rotated rectangles from ``[N, 5]`` boxes ``(cx, cy, l, w, rot_z)``: length along the box's x axis,
    turned by ``rot_z`` about +z. Returns N shapely polygons."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    cx, cy, length, width, yaw = boxes.T
    corners = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # [4, 2] in box units
    local = corners[None] * np.stack([length, width], -1)[:, None]  # [N, 4, 2]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1] + cx[:, None]
    y = s * local[..., 0] + c * local[..., 1] + cy[:, None]
    return shapely.polygons(np.stack([x, y], -1))


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[N, M]`` intersection over union of rotated boxes ``a [N, 5]`` and ``b [M, 5]`` seen from above."""
    pa, pb = bev_polygons(a), bev_polygons(b)
    if len(pa) == 0 or len(pb) == 0:
        return np.zeros((len(pa), len(pb)))
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def match_detections(labels: pd.DataFrame, detections: pd.DataFrame) -> pd.DataFrame:
    """Training tracks from detections: in every frame that has hand-labelled boxes, each box is paired
    with at most one detection by the Hungarian algorithm on ``1 - BEV IoU``; pairs that do not overlap
    are dropped. A matched box keeps its ``agent_id`` and takes the detection's box, with ``cz`` moved
    into the sensor frame (``- 0.606982``) and ``distance`` the norm of that centre, as the authors do.
    All detections count, whatever their score."""
    out = []
    det_by_frame = dict(tuple(detections.groupby("frame", sort=False)))
    for frame, gt in labels.groupby("frame", sort=True):
        det = det_by_frame.get(frame)
        if det is None or not len(det):
            continue
        iou = bev_iou(gt[["cx", "cy", "l", "w", "rot_z"]].to_numpy(), det[["cx", "cy", "l", "w", "rot_z"]].to_numpy())
        rows, cols = linear_sum_assignment(1.0 - iou)
        keep = iou[rows, cols] > 0
        rows, cols = rows[keep], cols[keep]
        matched = det.iloc[cols][list(BOX_FIELDS)].reset_index(drop=True)
        matched["cz"] = matched["cz"] - DETECTION_SENSOR_HEIGHT
        matched.insert(0, "agent_id", gt["agent_id"].to_numpy()[rows])
        matched.insert(0, "frame", frame)
        matched["distance"] = np.linalg.norm(matched[["cx", "cy", "cz"]].to_numpy(), axis=1)
        matched["iou"] = iou[rows, cols]
        out.append(matched)
    cols = ["frame", "agent_id", *BOX_FIELDS, "distance", "iou"]
    if not out:
        return pd.DataFrame(columns=cols)
    return pd.concat(out, ignore_index=True).sort_values(["frame", "agent_id"], kind="stable")[cols] \
        .reset_index(drop=True)


def within_distance(df: pd.DataFrame, max_distance: float = 15.0) -> pd.DataFrame:
    """Rows whose distance to the robot is at most ``max_distance`` m (the ``distance`` column where it is
    given, else the norm of the box centre in the robot frame)."""
    d = df["distance"].to_numpy(dtype=np.float64) if "distance" in df else np.full(len(df), np.nan)
    centre = np.linalg.norm(df[["cx", "cy", "cz"]].to_numpy(dtype=np.float64), axis=1) \
        if {"cx", "cy", "cz"} <= set(df.columns) else np.full(len(df), np.nan)
    d = np.where(np.isfinite(d), d, centre)
    return df[d <= max_distance].reset_index(drop=True)


def phase_streams(frames: np.ndarray, subsample: int = 5) -> list[np.ndarray]:
    """15 Hz -> 15/subsample Hz keeping every phase: stream ``k`` holds the frames ``f`` with
    ``f % subsample == k``, in order. Each stream is a separate recording (the authors' offsets)."""
    frames = np.unique(np.asarray(frames, dtype=np.int64))
    return [frames[frames % subsample == k] for k in range(subsample)]


def inside_boxes(xy: np.ndarray, boxes: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """``[N]`` whether each point ``xy [N, 2]`` lies inside any box ``(cx, cy, l, w, rot_z) [M, 5]`` seen from
    above, with length and width multiplied by ``scale``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if not len(boxes) or not len(xy):
        return np.zeros(len(xy), bool)
    d = xy[:, None] - boxes[None, :, :2]  # [N, M, 2]
    c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])  # into each box's axes: rotate by -rot_z
    u, v = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    return ((np.abs(u) <= scale * boxes[:, 2] / 2) & (np.abs(v) <= scale * boxes[:, 3] / 2)).any(axis=1)


def scene_points(clouds: dict[int, np.ndarray], boxes: pd.DataFrame, odometry: pd.DataFrame,
                 max_distance: float = 10.0, z_range: tuple[float, float] = (-0.2, 0.5), box_scale: float = 1.5,
                 voxel: float = 0.1, max_points: int | None = 20_000, seed: int = 0) -> np.ndarray:
    """The static scene from lidar scans: ``[P, 3]`` points in the fixed odometry frame.

    Per scan (``clouds``: frame -> ``[N, 3]`` sensor-frame points), as the authors do: drop the points inside
    that frame's people boxes (``boxes``: ``frame, cx, cy, l, w, rot_z``) with length and width x1.5 (seen
    from above), move the rest by the full pose ``T_or(t)``, keep odometry-frame ``z`` in ``z_range`` and
    points within ``max_distance`` m of the robot. Then (ours) the scans are merged into one set (to the mm):
    one point per ``voxel``-metre cell of the ground plane (the first seen), at most ``max_points`` (a seeded random
    choice). The authors keep per-timestep clouds of 4096 points instead.
    """
    keep = []
    by_frame = {f: g[["cx", "cy", "l", "w", "rot_z"]].to_numpy() for f, g in boxes.groupby("frame")}
    frames = sorted(clouds)
    R, t = odometry_poses(np.array(frames, np.int64), odometry)  # [F, 3, 3], [F, 3], one lookup for all scans
    for i, frame in enumerate(frames):
        pts = np.asarray(clouds[frame], dtype=np.float64).reshape(-1, 3)
        pts = pts[~inside_boxes(pts[:, :2], by_frame.get(frame, np.zeros((0, 5))), box_scale)]
        if not len(pts):
            continue
        world = pts @ R[i].T + t[i]  # [N, 3]; t is also where the robot is
        near = np.linalg.norm(world[:, :2] - t[i, :2], axis=1) <= max_distance
        band = (world[:, 2] > z_range[0]) & (world[:, 2] < z_range[1])
        keep.append(world[near & band])
    pts = np.round(np.concatenate(keep), 3) if keep else np.zeros((0, 3))  # mm: one scan's point = another's
    if voxel and len(pts):
        _, first = np.unique(np.floor(pts[:, :2] / voxel).astype(np.int64), axis=0, return_index=True)
        pts = pts[np.sort(first)]
    if max_points is not None and len(pts) > max_points:
        pts = pts[np.sort(np.random.default_rng(seed).choice(len(pts), max_points, replace=False))]
    return pts.astype(np.float32)
