"""Keypoints from a robot's own camera: the people of a ROS bag, seen in its images (``hst pose --bag``).

A robot that tracks people with a laser or a depth camera rarely logs a box per person, but it does log
its camera (``sensor_msgs/Image`` or ``CompressedImage``, with ``CameraInfo``) and ``/tf``. That is enough
to find each tracked person in an image:

1. The people are read as :func:`hstorch.data.rosbag.read_rosbag` reads them (positions in the fixed
   frame, one row per person per message); each row takes the image nearest its stamp, within
   ``max_offset`` seconds.
2. The camera's pose at the image's stamp comes from ``/tf`` (the image's ``frame_id`` is its optical
   frame: x right, y down, z forward, as REP 103 has it). Each person is an upright cylinder
   (``person_height`` tall, ``person_radius`` wide) standing on the ground (the z of ``base_footprint``
   when the tree has one, else the fixed frame's z = 0); its outline projected with the camera matrix
   is the person's box.
3. A person behind the camera, with less than ``MIN_IN_VIEW`` of the box in the image, a box under
   ``min_box_height`` pixels tall (too far for the estimator), or a box covered more than ``OCCLUDED``
   by a nearer person's box (whose pose that would be) gets no crop.
4. BlazePose runs on the crops (:mod:`hstorch.pose.extract`), each turned onto its viewing ray and into
   the fixed frame with the camera's rotation at that image's stamp.

With several image topics (cameras), each row takes the one where its person's box is largest, the
nearest and best-seen view. The projection uses the camera matrix alone (no lens distortion: boxes of a
raw, distorted image are a few pixels off at its edges, which the box margin covers).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..data.resample import nearest_within
from ..data.rosbag import (
    CHANNELS,
    TF_REACH,
    TfTree,
    _any_reader,
    _frame,
    _progress,
    _stamp,
    decode_image,
    info_topic,
    read_rosbag_tf,
)
from ..data.schema import KEYPOINT_COLUMNS, DataFormatError, Recording
from .skeleton import head_yaw_from_keypoints
from .tracks import PoseFrame, read_camera, run_pose

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
MIN_IN_VIEW = 0.6
"""The fraction of a person's box that must lie in the image for a crop."""
OCCLUDED = 0.5
"""A box covered by more than this fraction by a nearer person's box gets no crop (the pose would be theirs)."""
def camera_matrix(info: Any) -> np.ndarray | None:
    """The 3 x 3 camera matrix of a ``CameraInfo`` (ROS 1 ``K`` or ROS 2 ``k``); None when unset (zeros)."""
    k = getattr(info, "k", None)
    if k is None:
        k = getattr(info, "K", None)
    if k is None:
        return None
    k = np.asarray(k, np.float64).reshape(3, 3)
    return k if k[0, 0] > 0 and k[1, 1] > 0 and np.isfinite(k).all() else None


def person_boxes(xy: np.ndarray, ground: float, cam_rot: np.ndarray, cam_pos: np.ndarray, intrinsics: np.ndarray,
                 size: tuple[int, int], height: float = 1.8, radius: float = 0.3,
                 min_box_height: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """The image boxes of people standing at ``xy`` ``[P, 2]`` (fixed frame, on the ground at z ``ground``),
    seen by a camera whose optical frame has rotation ``cam_rot`` [3, 3] and origin ``cam_pos`` [3] in the
    fixed frame: ``(boxes [P, 4]`` (u0, v0, u1, v1, clipped to the ``size`` = (width, height) image),
    ``why [P]``), ``why`` "" for a person to crop, else "behind", "outside", "small" or "occluded"."""
    p = len(xy)
    ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], -1)  # [16, 2]
    pts = np.concatenate([
        np.concatenate([xy[:, None] + ring[None], np.full((p, 16, 1), z)], -1) for z in (ground, ground + height)
    ], 1)  # [P, 32, 3] the cylinder's outline in the fixed frame
    cam = (pts - cam_pos) @ cam_rot  # [P, 32, 3] in the optical frame (rows: R^T (x - t))
    why = np.full(p, "", object)
    behind = (cam[..., 2] < 0.1).any(1)
    why[behind] = "behind"
    z = np.where(cam[..., 2:3] > 0.1, cam[..., 2:3], 1.0)
    uv = (cam[..., :2] / z) @ intrinsics[:2, :2].T + intrinsics[:2, 2]  # [P, 32, 2] pixels
    box = np.concatenate([uv.min(1), uv.max(1)], -1)  # [P, 4]
    w, h = size
    clipped = np.stack([np.clip(box[:, 0], 0, w), np.clip(box[:, 1], 0, h), np.clip(box[:, 2], 0, w),
                        np.clip(box[:, 3], 0, h)], -1)
    area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    seen = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    why[(why == "") & (seen < MIN_IN_VIEW * np.maximum(area, 1e-9))] = "outside"
    why[(why == "") & (clipped[:, 3] - clipped[:, 1] < min_box_height)] = "small"
    depth = np.linalg.norm(xy - cam_pos[:2], axis=-1)  # [P] along the ground
    in_view = why != "outside"  # a nearer person in front hides one whatever else is wrong with their own box
    for i in np.flatnonzero(why == ""):
        for j in np.flatnonzero(in_view & ~behind & (depth < depth[i])):
            iw = min(clipped[i, 2], clipped[j, 2]) - max(clipped[i, 0], clipped[j, 0])
            ih = min(clipped[i, 3], clipped[j, 3]) - max(clipped[i, 1], clipped[j, 1])
            if iw > 0 and ih > 0 and iw * ih > OCCLUDED * seen[i]:
                why[i] = "occluded"
                break
    return clipped, why


@dataclass
class _Images:
    """The image topic's messages: bag order, header stamps, frames."""

    msgtype: str
    stamps: np.ndarray  # [I] seconds, in bag order
    frames: list[str]
    sizes: list[tuple[int, int]]  # (width, height); (0, 0) for a compressed image PIL cannot read


def _image_index(reader: Any, path: Path, topic: str) -> _Images:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        images = [f"{c.topic} ({c.msgtype})" for c in reader.connections if c.msgtype in IMAGE_TYPES]
        raise DataFormatError(f"no topic {topic} in the bag; its image topics: {', '.join(images) or 'none'}",
                              path=path)
    msgtype = conns[0].msgtype
    if msgtype not in IMAGE_TYPES:
        raise DataFormatError(f"topic {topic} holds {msgtype}, not images ({' or '.join(IMAGE_TYPES)})", path=path)
    stamps, frames, sizes = [], [], []
    for k, (con, t_ns, raw) in enumerate(_progress(reader.messages(connections=conns), conns, path, "images")):
        msg = reader.deserialize(raw, con.msgtype)
        stamps.append(_stamp(msg.header) or t_ns * 1e-9)
        frames.append(_frame(msg.header))
        if msgtype.endswith("CompressedImage"):  # the size from the file's header, without decoding it
            from PIL import Image

            try:
                with Image.open(io.BytesIO(bytes(msg.data))) as im:
                    sizes.append(im.size)
                    mode = im.mode
            except (OSError, ValueError):
                sizes.append((0, 0))  # said when it is decoded
                mode = ""
            if k == 0 and ("depth" in str(msg.format).lower() or mode in ("I", "I;16", "F")):
                raise DataFormatError(f"topic {topic} holds depth or 16-bit images ({msg.format!r}); name the "
                                      "colour camera's topic", path=path)
        else:
            if k == 0 and str(msg.encoding).lower() not in CHANNELS:
                raise DataFormatError(f"topic {topic}: image encoding {msg.encoding!r} is not read (a depth or "
                                      "16-bit image? name the colour topic); encodings read: "
                                      f"{', '.join(sorted(CHANNELS))}, and compressed images", path=path)
            sizes.append((int(msg.width), int(msg.height)))
    return _Images(msgtype, np.asarray(stamps, np.float64), frames, sizes)


def _intrinsics(reader: Any, path: Path, topic: str | None, image_topic: str) -> np.ndarray | None:
    """The first set camera matrix on the camera-info topic (named, or the image topic's sibling)."""
    name = topic or info_topic(image_topic)
    conns = [c for c in reader.connections if c.topic == name and c.msgtype == INFO_TYPE]
    if not conns:
        if topic is not None:
            raise DataFormatError(f"no CameraInfo topic {topic} in the bag", path=path)
        return None
    first, varies = None, False
    for con, _, raw in reader.messages(connections=conns):
        k = camera_matrix(reader.deserialize(raw, con.msgtype))
        if k is None:
            continue
        if first is None:
            first = k
        elif not np.allclose(k, first, rtol=1e-4):
            varies = True
            break
    if varies:
        log.warning("%s: the camera matrix on %s changes during the bag; its first one is used", path, name)
    return first


REASONS = ("occluded", "small", "outside", "behind", "no tf", "no image")
"""Why a row has no crop, the nearest miss first: with several cameras a row is told the first that one of
them gives."""


@dataclass
class CameraPlan:
    """One camera's view of the bag's people: each row's image and box there."""

    topic: str
    images: _Images
    intrinsics: np.ndarray  # [3, 3]
    cam_rot: np.ndarray  # [I, 3, 3] the optical frame in the fixed frame at each image (NaN: unused or no tf)
    image_of: np.ndarray  # [N] bag index of each row's image (-1: none within max_offset)
    boxes: np.ndarray  # [N, 4] u0, v0, u1, v1 clipped to the image (NaN: none; a row that shares a crop has none)
    why: np.ndarray  # [N] "" for a row with a crop here (or sharing one), else one of REASONS
    copy_of: np.ndarray  # [N] the row whose crop in the same image a row shares (itself for most)

    def area(self) -> np.ndarray:
        """[N] the pixels of the crop each row would take here (0 for none)."""
        b = self.boxes[self.copy_of]
        a = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        return np.where(self.why == "", np.nan_to_num(a, nan=0.0), 0.0)


@dataclass
class CropPlan:
    """Where each row of a bag's people is cropped: :func:`plan_crops`' answer, before any pose is run. With
    several cameras a row takes the one where the person's box is largest (the nearest, best seen view)."""

    path: Path
    rec: Recording  # the bag's people
    cameras: list[CameraPlan]
    camera_of: np.ndarray  # [N] the camera a row's pose comes from (-1: none)
    source: np.ndarray  # [N] the row whose crop (in that camera's image) it takes
    why: np.ndarray  # [N] "" for a row with a crop, else the nearest miss over the cameras (REASONS)
    settings: dict[str, float]

    @property
    def jobs(self) -> list[tuple[int, int, int]]:
        """The crops to estimate: ``(camera, bag index of its image, row)``, camera by camera in bag order."""
        pairs = {(int(c), int(s)) for c, s in zip(self.camera_of, self.source, strict=True) if c >= 0}
        return sorted((c, int(self.cameras[c].image_of[s]), s) for c, s in pairs)

    def without_crop(self) -> dict[str, int]:
        return {r: int((self.why == r).sum()) for r in reversed(REASONS)}


def _plan_camera(reader: Any, path: Path, topic: str, info: str | None, own_k: np.ndarray | None, rec: Recording,
                 tree: TfTree, settings: dict[str, float], camera_frame: str | None = None) -> CameraPlan:
    fixed = rec.meta["frame"]
    images = _image_index(reader, path, topic)
    if camera_frame is not None:
        images.frames = [camera_frame.lstrip("/")] * len(images.frames)
    else:
        for f in sorted(set(images.frames)):
            optical = [c for c, e in tree.edges.items() if e.parent == f and "optical" in c]
            if "optical" not in f and optical:
                log.warning("%s: the images of %s are in frame %s, but its child %s looks like the optical frame "
                            "(x right, y down, z forward) the projection needs: if the boxes miss the people "
                            "(--preview), name it, --camera-frame %s", path, topic, f, optical[0], optical[0])
    k = own_k if own_k is not None else _intrinsics(reader, path, info, topic)
    if k is None:
        raise DataFormatError(f"no camera matrix for {topic}: the bag has no CameraInfo on "
                              f"{info or info_topic(topic)}; name its topic (--camera-info-topic) or give one: "
                              "--camera camera.json with 'intrinsics'", path=path)
    if not len(images.stamps):
        raise DataFormatError(f"topic {topic} holds no images", path=path)
    cam_frames = sorted(set(images.frames))
    for f in cam_frames:
        if f != fixed and f not in tree:
            raise DataFormatError(f"the images of {topic} are in frame {f!r}, which the bag's /tf does not know: "
                                  f"the camera's pose in {fixed!r} is needed (record /tf_static too)", path=path)
    df = rec.tracks
    n = len(df)
    t_row = df["timestamp"].to_numpy(np.float64)
    xy_row = df[["x", "y"]].to_numpy(np.float64)
    order = np.argsort(images.stamps, kind="stable")
    nearest = nearest_within(images.stamps[order], order.astype(np.float64), np.ones(len(order), bool), t_row,
                             settings["max_offset"])  # [N] bag index of the image nearest each row, NaN: none near
    image_of = np.nan_to_num(nearest, nan=-1.0).astype(np.int64)

    # the camera's pose at each used image's stamp, in the fixed frame
    used = np.unique(image_of[image_of >= 0])
    cam_rot = np.full((len(images.stamps), 3, 3), np.nan)
    cam_pos = np.full((len(images.stamps), 3), np.nan)
    for f in cam_frames:
        idx = used[[images.frames[i] == f for i in used]]
        if len(idx):
            R, p, ok = tree.transform(f, fixed, images.stamps[idx])
            cam_rot[idx[ok]], cam_pos[idx[ok]] = R[ok], p[ok]
    ground = np.zeros(len(images.stamps))
    if "base_footprint" in tree and tree.chain("base_footprint")[-1] == tree.chain(fixed)[-1] and len(used):
        _, p, ok = tree.transform("base_footprint", fixed, images.stamps[used])
        ground[used[ok]] = p[ok, 2]

    why = np.full(n, "", object)
    why[image_of < 0] = "no image"
    boxes = np.full((n, 4), np.nan)
    copy_of = np.arange(n)  # a row whose person already has a crop in that image takes its pose
    agents = df["agent_id"].to_numpy()
    for i in used:
        rows = np.flatnonzero(image_of == i)
        if not np.isfinite(cam_rot[i]).all():
            why[rows] = "no tf"
            continue
        # one crop per person per image: the row nearest the image's stamp
        ids = agents[rows]
        best = pd.Series(np.abs(t_row[rows] - images.stamps[i])).groupby(ids).idxmin()
        keep = rows[best.to_numpy()]
        copy_of[rows] = rows[best.loc[ids].to_numpy()]
        b, reason = person_boxes(xy_row[keep], ground[i], cam_rot[i], cam_pos[i], k, images.sizes[i],
                                 settings["person_height"], settings["person_radius"], settings["min_box_height"])
        boxes[keep], why[keep] = b, reason
    shared = copy_of != np.arange(n)
    why[shared] = why[copy_of[shared]]
    return CameraPlan(topic, images, k, cam_rot, image_of, boxes, why, copy_of)


def plan_crops(path: str | Path, image_topic: str | Sequence[str], topic: str | None = None,
               frame: str | None = None, robot_frame: str | None = None, marker_ns: str | None = None,
               camera_info_topic: str | Sequence[str | None] | None = None, camera: str | Path | None = None,
               person_height: float = 1.8, person_radius: float = 0.3, min_box_height: float = 40.0,
               max_offset: float = 0.1, dt: float | None = None,
               camera_frame: str | Sequence[str | None] | None = None) -> CropPlan:
    """Each row's camera, image and box (steps 1 to 3 of the module docstring); the arguments as
    :func:`add_keypoints_from_bag` has them. ``camera_frame``: the optical frame of each image topic, for
    images whose ``frame_id`` is not it (default: their ``frame_id``). Needs only the ros extra."""
    path = Path(path)
    if max_offset <= 0 or person_height <= 0 or person_radius <= 0:
        raise ValueError("max_offset, person_height and person_radius must be positive")
    topics = [image_topic] if isinstance(image_topic, str) else list(image_topic)
    if not topics or len(set(topics)) != len(topics):
        raise ValueError(f"name each image topic once, at least one: got {topics}")
    infos = ([camera_info_topic] if camera_info_topic is None or isinstance(camera_info_topic, str)
             else list(camera_info_topic))
    if len(infos) == 1 and infos[0] is None:
        infos = infos * len(topics)
    if len(infos) != len(topics):
        raise ValueError(f"one camera-info topic per image topic: {len(infos)} for {len(topics)}")
    optical = ([camera_frame] * len(topics) if camera_frame is None or isinstance(camera_frame, str)
               else list(camera_frame))
    if len(optical) != len(topics):
        raise ValueError(f"one camera frame per image topic: {len(optical)} for {len(topics)}")
    own_k = None
    if camera is not None:
        own_k, to_world = read_camera(camera)
        if to_world is not None:
            raise DataFormatError("for a bag the camera's pose comes from /tf: give only 'intrinsics'", path=camera,
                                  column="camera_to_world")
    settings = {"person_height": person_height, "person_radius": person_radius, "min_box_height": min_box_height,
                "max_offset": max_offset}
    rec, tree = read_rosbag_tf(path, topic=topic, frame=frame, robot_frame=robot_frame, marker_ns=marker_ns, dt=dt)
    with _any_reader()([path]) as reader:
        cams = [_plan_camera(reader, path, t, info, own_k, rec, tree, settings, f)
                for t, info, f in zip(topics, infos, optical, strict=True)]
    n = rec.num_rows
    area = np.stack([c.area() for c in cams])  # [C, N]
    camera_of = np.where(area.max(0) > 0, area.argmax(0), -1)
    source = np.array([cams[c].copy_of[r] if c >= 0 else r for r, c in enumerate(camera_of)], np.int64)
    why = np.full(n, "", object)
    rank = np.array([[REASONS.index(w) if w else -1 for w in c.why] for c in cams])  # [C, N]
    missed = camera_of < 0
    why[missed] = np.asarray(REASONS, object)[rank[:, missed].min(0)] if missed.any() else why[missed]
    return CropPlan(path, rec, cams, camera_of, source, why, settings)


def _image_stream(plan: CropPlan, camera: int, wanted: set[int]) -> Iterator[tuple[int, Callable[[], np.ndarray]]]:
    """``(bag index, load)`` of the ``wanted`` images of a camera's topic, in bag order; ``load()`` decodes
    it (a DataFormatError naming the image for one that cannot be read)."""
    topic = plan.cameras[camera].topic
    with _any_reader()([plan.path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for b, (con, _, raw) in enumerate(reader.messages(connections=conns)):
            if b not in wanted:
                continue

            def load(raw: bytes = raw, b: int = b, msgtype: str = con.msgtype) -> np.ndarray:
                try:
                    return decode_image(reader.deserialize(raw, msgtype), msgtype)
                except ValueError as e:
                    raise DataFormatError(f"topic {topic}, image {b}: {e}", path=plan.path) from None

            yield b, load


def preview_crops(plan: CropPlan, out: str | Path, count: int = 6, found: np.ndarray | None = None) -> list[Path]:
    """``count`` of the bag's images, evenly spread over those with a crop (else over those with people
    near their stamp), with each person's box drawn: a crop (with ``found`` ``[N]``: whether a pose was
    found), occluded, too small, or partly out of view (with several cameras, "other camera" where the
    row's pose comes from another's view); the title counts the people behind the camera or out of its
    view. To check the cameras and /tf before a long run: the boxes should sit on the people. PNGs
    ``out/<topic>-<bag index>.png``; returns them."""
    from ..viz import plot_image_boxes

    jobs = plan.jobs
    pool = sorted({(c, b) for c, b, _ in jobs}) or sorted(
        {(c, int(b)) for c, cam in enumerate(plan.cameras) for b in cam.image_of[cam.image_of >= 0]})
    if not pool or count <= 0:
        return []
    picked = sorted({pool[int(round(j))] for j in np.linspace(0, len(pool) - 1, min(count, len(pool)))})
    df = plan.rec.tracks
    n = len(df)
    ids = df["agent_id"].to_numpy()
    cropped = {(c, s) for c, _, s in jobs}
    found_at = {} if found is None else {(int(plan.camera_of[r]), int(plan.source[r])): bool(found[r])
                                         for r in range(n) if plan.camera_of[r] >= 0}
    t0 = min(float(c.images.stamps.min()) for c in plan.cameras)
    written = []
    for c, cam in enumerate(plan.cameras):
        wanted = {b for cc, b in picked if cc == c}
        if not wanted:
            continue
        name = cam.topic.strip("/").replace("/", "_") or "image"
        for b, load in _image_stream(plan, c, wanted):
            rows = np.flatnonzero((cam.image_of == b) & (cam.copy_of == np.arange(n)))
            drawn = []
            for r in rows:
                if not np.isfinite(cam.boxes[r]).all() or cam.why[r] in ("behind", "no tf"):
                    continue
                kind = cam.why[r] or ("crop" if (c, r) in cropped else "other camera")
                if kind == "crop" and found is not None:
                    kind = "pose" if found_at.get((c, int(r))) else "no pose"
                drawn.append((cam.boxes[r], str(ids[r]), kind))
            counts = pd.Series(cam.why[rows]).replace("", "in view").value_counts()
            said = ", ".join(f"{k} {w}" for w, k in counts.items())
            title = (f"{cam.topic} image {b}, {cam.images.stamps[b] - t0:.2f} s: {len(rows)} "
                     f"{'person' if len(rows) == 1 else 'people'} ({said})")
            written.append(plot_image_boxes(load(), drawn, Path(out) / f"{name}-{b:06d}.png", title))
    return written


def add_keypoints_from_bag(path: str | Path, image_topic: str | Sequence[str], topic: str | None = None,
                           frame: str | None = None, robot_frame: str | None = None, marker_ns: str | None = None,
                           camera_info_topic: str | Sequence[str | None] | None = None,
                           camera: str | Path | None = None, min_confidence: float = 0.5, box_margin: float = 0.1,
                           person_height: float = 1.8, person_radius: float = 0.3, min_box_height: float = 40.0,
                           max_offset: float = 0.1, dt: float | None = None, progress: bool = True,
                           resume: str | Path | None = None, estimator: Any = None,
                           camera_frame: str | Sequence[str | None] | None = None,
                           plan: CropPlan | None = None) -> Recording:
    """The bag's people (as :func:`hstorch.data.rosbag.read_rosbag` reads them) with keypoints and head yaw
    estimated from the images on ``image_topic`` (one topic, or several cameras': a row takes the camera
    where the person's box is largest; see the module docstring).

    ``camera_info_topic``: default each image topic's sibling ``camera_info`` (one per image topic when
    given); ``camera``: a camera JSON whose ``intrinsics`` stand in for (or override) every camera's.
    ``max_offset``: seconds between a row's stamp and its image at most. ``dt`` as
    :func:`~hstorch.data.rosbag.read_rosbag` has it; ``camera_frame`` as :func:`plan_crops` has it.
    ``resume`` and ``estimator`` as
    :func:`hstorch.pose.tracks.run_pose` has them; ``plan``: :func:`plan_crops`' answer for the same
    arguments, made already (then the bag's people and boxes are not worked out again).
    ``meta["pose"]`` counts the rows with a crop, a pose, and without a crop by reason."""
    if not 0 <= box_margin <= 1:
        raise ValueError(f"box_margin is a fraction of the box, 0 to 1; got {box_margin!r}")
    if plan is None:
        plan = plan_crops(path, image_topic, topic=topic, frame=frame, robot_frame=robot_frame, marker_ns=marker_ns,
                          camera_info_topic=camera_info_topic, camera=camera, person_height=person_height,
                          person_radius=person_radius, min_box_height=min_box_height, max_offset=max_offset, dt=dt,
                          camera_frame=camera_frame)
    path, rec = plan.path, plan.rec
    n = rec.num_rows
    jobs = plan.jobs
    job_of = {(c, s): j for j, (c, _, s) in enumerate(jobs)}
    fingerprint = hashlib.sha256(json.dumps(
        [str(path.resolve()), [c.topic for c in plan.cameras], jobs,
         [np.round(plan.cameras[c].boxes[s], 3).tolist() for c, _, s in jobs],
         [c.intrinsics.tolist() for c in plan.cameras], min_confidence, box_margin]).encode()).hexdigest()

    def frames() -> Iterator[PoseFrame]:
        for c, cam in enumerate(plan.cameras):
            per_image: dict[int, list[int]] = {}
            for cc, b, s in jobs:
                if cc == c:
                    per_image.setdefault(b, []).append(s)
            for b, load in _image_stream(plan, c, set(per_image)):
                rows = per_image[b]
                yield PoseFrame(jobs=[job_of[(c, s)] for s in rows], boxes=[cam.boxes[s] for s in rows], load=load,
                                to_world=cam.cam_rot[b], intrinsics=cam.intrinsics)

    kp = np.full((n, 33, 3), np.nan, np.float32)
    sent = np.zeros(len(jobs), bool)
    if jobs:
        job_kp, sent = run_pose(frames(), len(jobs), fingerprint, min_confidence=min_confidence,
                                box_margin=box_margin, resume=Path(resume) if resume is not None else None,
                                progress=progress, estimator=estimator)
        has = plan.camera_of >= 0
        kp[has] = job_kp[[job_of[(int(c), int(s))] for c, s in zip(plan.camera_of[has], plan.source[has],
                                                                     strict=True)]]
    found = np.isfinite(kp[:, 0, 0])
    df = rec.tracks
    out = df.drop(columns=[c for c in (*KEYPOINT_COLUMNS, "head_yaw") if c in df.columns]).reset_index(drop=True)
    out["head_yaw"] = head_yaw_from_keypoints(kp).astype(np.float64)
    out = pd.concat([out, pd.DataFrame(kp.reshape(n, -1), columns=list(KEYPOINT_COLUMNS))], axis=1)
    per_camera = {cam.topic: {"crops": int(sum(sent[j] for j, (c, _, _) in enumerate(jobs) if c == k)),
                              "images": len({b for c, b, _ in jobs if c == k}),
                              "rows": int((plan.camera_of == k).sum())} for k, cam in enumerate(plan.cameras)}
    meta = {**rec.meta, "pose": {"image_topics": [c.topic for c in plan.cameras], "cameras": per_camera,
                                 "images": len({(c, b) for c, b, _ in jobs}), "crops": int(sent.sum()), "rows": n,
                                 "found": int(found.sum()), "without_crop": plan.without_crop(),
                                 "min_confidence": min_confidence, **plan.settings, "tf_reach": TF_REACH}}
    return Recording(out, dt=rec.dt, name=rec.name, source=str(path), meta=meta)


__all__ = ["CropPlan", "add_keypoints_from_bag", "camera_matrix", "decode_image", "info_topic", "person_boxes",
           "plan_crops", "preview_crops"]
