"""Robot logs: the people a tracker published, read from a ROS 1 bag or a ROS 2 bag folder.

``read_rosbag(path)`` turns one topic of tracked people into a canonical :class:`Recording` (one row per
person per message), in a fixed frame, with the robot's own path in ``meta["robot"]``. It needs the
``ros`` extra (``pip install 'hstorch[ros]'``: the pure-Python `rosbags` library; no ROS install).

Which messages: any type that holds a list of people (a field ``people``, ``persons``, ``tracks``,
``agents``, ``detections``, ``objects`` or ``markers``), each with an id (``track_id``, ``tracking_id``,
``object_id``, ``id`` or ``name``) and a position (``position``, ``pos``, ``pose.position``,
``pose.pose.position``, ``bbox.center.position`` or ``center.position``): ``people_msgs/People``,
spencer's ``TrackedPersons``, ``visualization_msgs/MarkerArray`` (markers other than ADD are skipped,
ids are ``ns/id``), ``derived_object_msgs/ObjectArray``, ``vision_msgs/Detection3DArray`` and the like.
A ROS 1 bag carries its message definitions, and so does a ROS 2 bag written since Iron; for an older
ROS 2 bag the types must be among the standard ones.

Times are the messages' header stamps (the bag's receive time where a stamp is zero). Frames: positions
are put into ``frame`` through the bag's ``/tf`` and ``/tf_static`` (interpolated between transforms, a
detection more than ``TF_REACH`` seconds from any transform of a moving link is left out, with a count);
by default the root of the tf tree when the detections' frame moves in it (``map`` or ``odom``: a track
in ``base_link`` would carry the robot's own motion), else the detections' own frame.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .maps import OCCUPIED, SPACING, occupied_points
from .schema import DataFormatError, Recording

log = logging.getLogger(__name__)

LIST_FIELDS = ("people", "persons", "tracks", "agents", "detections", "objects", "markers")
ID_FIELDS = ("track_id", "tracking_id", "object_id", "id", "name")
POSITION_PATHS = (("position",), ("pos",), ("pose", "position"), ("pose", "pose", "position"),
                  ("bbox", "center", "position"), ("center", "position"))
ROBOT_FRAMES = ("base_footprint", "base_link")
TOPIC_HINT = "hst data convert BAG --topic T (read_rosbag(topic=...))"
TF_REACH = 0.5
"""Seconds: how far from a moving link's nearest transform a detection may lie and still be put through it."""


def is_rosbag(path: str | Path) -> bool:
    """A ROS 1 bag file (``.bag``) or a ROS 2 bag folder (one with a ``metadata.yaml``)."""
    path = Path(path)
    return (path.is_file() and path.suffix.lower() == ".bag") or (path.is_dir() and (path / "metadata.yaml").is_file())


def _any_reader():  # noqa: ANN202
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise ImportError("reading ROS bags needs the ros extra: pip install 'hstorch[ros]' (the rosbags "
                          "library, pure Python; no ROS install)") from None
    return AnyReader


# ------------------------------------------------------------------------------------------------ messages
def _get(obj: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        obj = getattr(obj, name, None)
        if obj is None:
            return None
    return obj


def _stamp(header: Any) -> float:
    """Seconds of a header's stamp (0 when unset or absent): ROS 2's and the bag reader's ``sec`` and
    ``nanosec``, or ROS 1's ``secs`` and ``nsecs`` (a live rospy message)."""
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return 0.0
    if hasattr(stamp, "sec"):
        return float(stamp.sec) + float(stamp.nanosec) * 1e-9
    return float(getattr(stamp, "secs", 0)) + float(getattr(stamp, "nsecs", 0)) * 1e-9


def _frame(header: Any) -> str:
    return str(getattr(header, "frame_id", "") or "").lstrip("/")


def people_list(msg: Any) -> list | None:
    """The message's list of people, or None when it has none of ``LIST_FIELDS``."""
    for name in LIST_FIELDS:
        items = getattr(msg, name, None)
        if isinstance(items, list | tuple):
            return list(items)
    return None


def message_header(msg: Any, marker_ns: str | None = None) -> Any:
    """The header a people message was stamped with: its own, or its first person's where it has no
    stamped one (a ``MarkerArray`` has no header of its own, its markers have: the first ADD marker's, of
    ``marker_ns`` when given, not a DELETEALL's that leads the array); None without either."""
    own = getattr(msg, "header", None)
    if own is not None and _stamp(own):
        return own
    for item in people_list(msg) or []:
        if hasattr(item, "ns") and hasattr(item, "action") and (
                item.action != 0 or (marker_ns is not None and item.ns != marker_ns)):
            continue  # a deletion, or a marker of another namespace
        inner = getattr(item, "header", None)
        if inner is not None and _stamp(inner):
            return inner
    return own


def _person(item: Any) -> tuple[str | int, str | None, tuple[float, float, float]] | None:
    """``(id, marker namespace or None, (x, y, z))`` of one element of the list; None for a marker that is
    not an ADD (a deletion) and for a track the tracker marks occluded (``is_occluded``: where it was not
    seen, its position is the tracker's own extrapolation, not an observation)."""
    marker = hasattr(item, "ns") and hasattr(item, "action")
    if (marker and item.action != 0) or getattr(item, "is_occluded", False):
        return None
    ident = next((v for f in ID_FIELDS if (v := getattr(item, f, None)) is not None and not isinstance(v, bytes)),
                 None)
    if ident is None or ident == "":
        raise ValueError(f"an element of type {type(item).__name__} has no id: none of {', '.join(ID_FIELDS)} "
                         "is set (detections a tracker has not yet given track ids? HST reads tracks)")
    if isinstance(ident, np.integer):
        ident = int(ident)
    elif not isinstance(ident, int | str):
        ident = str(ident)
    pos = next((p for path in POSITION_PATHS if (p := _get(item, path)) is not None and hasattr(p, "x")), None)
    if pos is None:
        raise ValueError(f"an element of type {type(item).__name__} has no position: none of "
                         + ", ".join(".".join(p) for p in POSITION_PATHS))
    return ident, (str(item.ns) if marker else None), (float(pos.x), float(pos.y), float(getattr(pos, "z", 0.0) or 0.0))


@dataclass
class _Detections:
    time: list[float] = field(default_factory=list)  # per row
    frame: list[str] = field(default_factory=list)
    ident: list[Any] = field(default_factory=list)
    ns: list[str | None] = field(default_factory=list)  # markers' namespaces
    xyz: list[tuple[float, float, float]] = field(default_factory=list)
    message: list[int] = field(default_factory=list)  # 0-based message index, for errors
    skipped: int = 0  # deletions and occluded tracks


CHANNELS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0]),
            "8uc3": (3, [2, 1, 0]), "8uc4": (4, [2, 1, 0]), "mono8": (1, [0, 0, 0]), "8uc1": (1, [0, 0, 0])}
"""Raw encodings read: channels per pixel and which make R, G, B (8UCn as OpenCV writes them: BGR)."""


def decode_image(msg: Any, msgtype: str) -> np.ndarray:
    """A ``sensor_msgs/Image`` (8-bit colour or mono) or ``CompressedImage`` (JPEG, PNG) as RGB uint8
    ``[H, W, 3]``; ValueError for what it is not (depth, 16-bit, Bayer, YUV)."""
    if msgtype.endswith("CompressedImage"):
        import io

        from PIL import Image

        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                return np.asarray(im.convert("RGB"))
        except (OSError, ValueError) as e:
            raise ValueError(f"a compressed image ({msg.format!r}) PIL cannot read: {e}") from None
    enc = str(msg.encoding).lower()
    if enc not in CHANNELS:
        raise ValueError(f"image encoding {msg.encoding!r} is not read (a depth or 16-bit image? name the colour "
                         f"topic); encodings read: {', '.join(sorted(CHANNELS))}, and compressed images")
    c, order = CHANNELS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = msg.data  # a numpy array (bag reader), array('B') (rclpy) or bytes (rospy)
    data = np.frombuffer(raw, np.uint8) if isinstance(raw, bytes | bytearray) else np.asarray(raw, np.uint8)
    if step < w * c or data.size < h * step:
        raise ValueError(f"a {w} x {h} {enc} image needs {h} rows of at least {w * c} bytes; it has step {step} "
                         f"and {data.size} bytes")
    pixels = data[:h * step].reshape(h, step)[:, :w * c].reshape(h, w, c)
    return np.ascontiguousarray(pixels[:, :, order])


def info_topic(image_topic: str) -> str:
    """Where a driver puts an image topic's ``CameraInfo``: ``/cam/color/image_raw[/compressed]`` ->
    ``/cam/color/camera_info``."""
    base = image_topic.rstrip("/")
    if base.endswith("/compressed"):
        base = base[: -len("/compressed")]
    return base.rsplit("/", 1)[0] + "/camera_info"


# ------------------------------------------------------------------------------------------------ transforms
def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[N, 3, 3]`` rotation matrices of unit quaternions ``[N, 4]`` (x, y, z, w)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def yaw_of(q: Any) -> float:
    """The yaw (about +z) of a quaternion message (x, y, z, w)."""
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def map_points(msg: Any, occupied: float = OCCUPIED, spacing: float = SPACING) -> np.ndarray:
    """``[P, 2]`` points (metres, the map's frame) of a ``nav_msgs/OccupancyGrid``'s cells occupied above
    ``occupied`` (a probability: its values are percent, -1 unknown), a point per ``spacing``-metre
    square (:func:`hstorch.data.maps.occupied_points`); read by field names (rclpy, rospy or rosbags)."""
    info = msg.info
    w, h = int(info.width), int(info.height)
    data = np.asarray(msg.data, dtype=np.int16)
    if data.size != w * h:
        raise ValueError(f"the map's data holds {data.size} cells, its info {w} x {h} = {w * h}")
    o = info.origin
    return occupied_points(data.reshape(h, w) > 100 * occupied, float(info.resolution),
                           (o.position.x, o.position.y, yaw_of(o.orientation)), spacing)


@dataclass
class _Edge:
    parent: str
    static: bool
    times: list[float] = field(default_factory=list)
    trans: list[tuple[float, float, float]] = field(default_factory=list)
    quat: list[tuple[float, float, float, float]] = field(default_factory=list)


class TfTree:
    """The transforms of a bag's ``/tf`` and ``/tf_static``: each frame's pose in its parent over time."""

    def __init__(self) -> None:
        self.edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, t: float, trans: tuple, quat: tuple, static: bool) -> None:
        edge = self.edges.get(child)
        if edge is None:
            edge = self.edges[child] = _Edge(parent, static)
        elif edge.parent != parent:
            raise ValueError(f"frame {child!r} has two parents in /tf: {edge.parent!r} and {parent!r}")
        edge.static = edge.static and static
        edge.times.append(t)
        edge.trans.append(trans)
        edge.quat.append(quat)

    def __contains__(self, frame: str) -> bool:
        return frame in self.edges or any(e.parent == frame for e in self.edges.values())

    def chain(self, frame: str) -> list[str]:
        """``frame``, its parent, ..., the root of its tree."""
        out = [frame]
        while out[-1] in self.edges:
            out.append(self.edges[out[-1]].parent)
            if len(out) > 64:
                raise ValueError(f"the /tf parents of {frame!r} loop: {' -> '.join(out[:8])} ...")
        return out

    def moves(self, frame: str) -> bool:
        """Whether a link between ``frame`` and its root is a moving one (``/tf``, not ``/tf_static``)."""
        return any(not self.edges[f].static for f in self.chain(frame)[:-1])

    def _edge_at(self, child: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose of ``child`` in its parent at ``times``: rotations ``[N, 3, 3]``, translations
        ``[N, 3]`` and whether a transform lies within reach ``[N]``."""
        e = self.edges[child]
        t = np.asarray(e.times)
        order = np.argsort(t, kind="stable")
        t, p, q = t[order], np.asarray(e.trans)[order], np.asarray(e.quat)[order]
        if e.static or len(t) == 1:
            n = len(times)
            ok = np.ones(n, bool) if e.static else np.abs(times - t[0]) <= TF_REACH
            return np.repeat(_quat_to_matrix(q[-1:]), n, 0), np.repeat(p[-1:], n, 0), ok
        hi = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
        lo = hi - 1
        span = t[hi] - t[lo]
        w = np.clip(np.where(span > 0, (times - t[lo]) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)[:, None]
        q_hi = np.where((np.sum(q[lo] * q[hi], -1) < 0)[:, None], -q[hi], q[hi])  # the shorter way round
        quat = (1 - w) * q[lo] + w * q_hi  # normalised lerp: transforms come a few ms apart
        trans = (1 - w) * p[lo] + w * p[hi]
        near = np.minimum(np.abs(times - t[lo]), np.abs(times - t[hi]))  # past either end: held, if near it
        return _quat_to_matrix(quat), trans, near <= TF_REACH

    def to_root(self, frame: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose of ``frame`` in its root at ``times``: ``[N, 3, 3]``, ``[N, 3]``, ok ``[N]``."""
        n = len(times)
        R, p, ok = np.repeat(np.eye(3)[None], n, 0), np.zeros((n, 3)), np.ones(n, bool)
        for child in self.chain(frame)[:-1]:
            r_e, p_e, ok_e = self._edge_at(child, times)
            R, p, ok = r_e @ R, np.einsum("nij,nj->ni", r_e, p) + p_e, ok & ok_e
        return R, p, ok

    def transform(self, frame: str, target: str, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose of ``frame`` in ``target`` at ``times`` (both in one tree)."""
        if frame == target:
            n = len(times)
            return np.repeat(np.eye(3)[None], n, 0), np.zeros((n, 3)), np.ones(n, bool)
        root_a, root_b = self.chain(frame)[-1], self.chain(target)[-1]
        if root_a != root_b:
            raise ValueError(f"no transform from {frame!r} to {target!r} in the bag's /tf and /tf_static (their "
                             f"trees' roots are {root_a!r} and {root_b!r})")
        Ra, pa, oka = self.to_root(frame, times)
        Rb, pb, okb = self.to_root(target, times)
        Rbt = np.transpose(Rb, (0, 2, 1))
        return Rbt @ Ra, np.einsum("nij,nj->ni", Rbt, pa - pb), oka & okb


# ------------------------------------------------------------------------------------------------ reading
def _tf_messages(reader: Any, path: Path | None = None) -> TfTree:
    tree = TfTree()
    conns = [c for c in reader.connections if c.msgtype.lower().endswith("tfmessage")]
    if not conns:  # (no connections to messages() means all of them)
        return tree
    messages = reader.messages(connections=conns)
    for con, t_ns, raw in (_progress(messages, conns, path, "tf") if path is not None else messages):
        msg = reader.deserialize(raw, con.msgtype)
        static = con.topic.rstrip("/").endswith("tf_static")
        for tf in msg.transforms:
            t = _stamp(tf.header) or t_ns * 1e-9
            tr, ro = tf.transform.translation, tf.transform.rotation
            tree.add(_frame(tf.header), str(tf.child_frame_id).lstrip("/"), t, (tr.x, tr.y, tr.z),
                     (ro.x, ro.y, ro.z, ro.w), static)
    return tree


def people_topics(reader: Any) -> list[tuple[str, str]]:
    """``(topic, type)`` of each topic whose first message holds a list of people."""
    out = []
    for con in reader.connections:
        if con.msgtype.lower().endswith("tfmessage"):
            continue
        first = next(reader.messages(connections=[con]), None)
        if first is None:
            continue
        try:
            msg = reader.deserialize(first[2], con.msgtype)
        except Exception:  # noqa: BLE001 - a type the bag holds no definition of: not ours to read
            continue
        if people_list(msg) is not None:
            out.append((con.topic, con.msgtype))
    return sorted(set(out))


def describe_bag(path: str | Path) -> dict[str, Any]:
    """What a bag holds, to choose ``--topic`` and ``--frame``: its span, each topic (type, messages, rate
    over its first 51 messages, whether it holds people: their frame and the mean count per message of its
    first 50 messages; for a camera, its frame and CameraInfo) and the tf tree (each frame's parent,
    moving or static, and its transforms' rate)."""
    path = Path(path)
    if not is_rosbag(path):
        raise DataFormatError("not a ROS bag: a ROS 1 .bag file or a ROS 2 bag folder (with metadata.yaml)",
                              path=path)
    AnyReader = _any_reader()
    with AnyReader([path]) as reader:
        span = (reader.end_time - reader.start_time) * 1e-9 if reader.message_count else 0.0
        topics = []
        people = dict(people_topics(reader))
        for con in sorted(reader.connections, key=lambda c: c.topic):
            # the rate over the topic's own first messages (a camera logged for a minute of an hour's bag,
            # /tf_static's one message): not its count over the bag's span
            times = [t for _, t, _ in islice(reader.messages(connections=[con]), 51)]
            gap = (times[-1] - times[0]) * 1e-9 if len(times) > 1 else 0.0
            row: dict[str, Any] = {"topic": con.topic, "type": con.msgtype, "messages": con.msgcount,
                                   "rate_hz": (len(times) - 1) / gap if gap > 0 else None}
            if con.topic in people:
                counts, frames, spaces = [], set(), set()
                for k, (_, _, raw) in enumerate(reader.messages(connections=[con])):
                    msg = reader.deserialize(raw, con.msgtype)
                    items = people_list(msg) or []
                    counts.append(len(items))
                    frames.add(_frame(message_header(msg)))  # (a MarkerArray's: its markers')
                    spaces.update(str(m.ns) for m in items if hasattr(m, "ns") and hasattr(m, "action"))
                    if k >= 49:
                        break
                row["people_per_message"] = float(np.mean(counts)) if counts else 0.0
                row["frames"] = sorted(frames)
                if spaces:
                    row["marker_ns"] = sorted(spaces)
            if con.msgtype in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"):
                first = next(reader.messages(connections=[con]), None)
                msg = reader.deserialize(first[2], con.msgtype) if first is not None else None
                row["camera_frame"] = _frame(getattr(msg, "header", None)) if msg is not None else ""
                info = info_topic(con.topic)
                row["camera_info"] = info if any(c.topic == info for c in reader.connections) else None
            topics.append(row)
        tree = _tf_messages(reader, path)
    for row in topics:  # whether /tf can place each camera
        if "camera_frame" in row:
            row["camera_in_tf"] = row["camera_frame"] in tree
    tf = [{"frame": child, "parent": e.parent, "moving": not e.static,
           "rate_hz": (len(e.times) - 1) / (max(e.times) - min(e.times)) if len(e.times) > 1 and max(e.times) > min(
               e.times) else None} for child, e in sorted(tree.edges.items())]
    return {"path": str(path), "seconds": span, "messages": sum(t["messages"] for t in topics), "topics": topics,
            "tf": tf}


def _read_people(reader: Any, path: Path, topic: str) -> _Detections:
    conns = [c for c in reader.connections if c.topic == topic]
    det = _Detections()
    for k, (con, t_ns, raw) in enumerate(_progress(reader.messages(connections=conns), conns, path, "people")):
        msg = reader.deserialize(raw, con.msgtype)
        items = people_list(msg)
        if items is None:
            raise DataFormatError(f"topic {topic} ({con.msgtype}) holds no list of people: none of the fields "
                                  f"{', '.join(LIST_FIELDS)}", path=path)
        header = getattr(msg, "header", None)
        t_msg, frame_msg = _stamp(header) or t_ns * 1e-9, _frame(header)
        for item in items:
            try:
                person = _person(item)
            except ValueError as e:
                raise DataFormatError(f"topic {topic}, message {k} ({con.msgtype}): {e}", path=path) from None
            if person is None:
                det.skipped += 1
                continue
            own = getattr(item, "header", None)
            det.time.append(_stamp(own) or t_msg)
            det.frame.append(_frame(own) or frame_msg)
            det.ident.append(person[0])
            det.ns.append(person[1])
            det.xyz.append(person[2])
            det.message.append(k)
    return det


def _progress(messages: Iterable, conns: list, path: Path, what: str = "") -> Iterator:
    from tqdm import tqdm

    total = sum(c.msgcount for c in conns)
    yield from tqdm(messages, total=total, desc=f"{path.name} {what}".strip(), unit="msg", disable=total < 2000,
                    leave=False)


def read_rosbag(path: str | Path, topic: str | None = None, frame: str | None = None,
                robot_frame: str | None = None, marker_ns: str | None = None, dt: float | None = None,
                name: str | None = None, map_topic: str | None = None, map_occupied: float = OCCUPIED,
                map_spacing: float = SPACING) -> Recording:
    """The people on ``topic`` of the bag at ``path`` as a canonical recording (see the module docstring).

    ``topic``: by default the one topic whose messages hold a list of people (an error names them when
    there are several). ``frame``: the fixed frame to put positions in (default: the tf tree's root when
    the detections' frame moves in it, else their own). ``robot_frame``: the robot's frame, whose origin
    becomes ``meta["robot"]`` (default: ``base_footprint`` or ``base_link`` when the tf tree has one).
    ``marker_ns``: for a ``MarkerArray`` whose markers come in several namespaces (a sphere and a label
    per person), the one whose markers are the people (an error names them when not given).
    ``dt``: as the table reader's (default: inferred from the stamps; a tracker's stamps lie on no grid,
    so resample before cutting windows: ``hst data convert`` does). ``map_topic``: a
    ``nav_msgs/OccupancyGrid`` topic of the bag (a map server's or a SLAM node's): its last map's cells
    occupied above ``map_occupied``, a point per ``map_spacing`` metres (:func:`map_points`), become the
    recording's static scene points (``meta["scene_points"]``), put in ``frame`` through /tf at the middle
    of the recording (a warning where the map's frame moves in ``frame``: convert into the map's frame).
    """
    return read_rosbag_tf(path, topic, frame, robot_frame, marker_ns, dt, name, map_topic, map_occupied,
                          map_spacing)[0]


def read_rosbag_tf(path: str | Path, topic: str | None = None, frame: str | None = None,
                   robot_frame: str | None = None, marker_ns: str | None = None, dt: float | None = None,
                   name: str | None = None, map_topic: str | None = None, map_occupied: float = OCCUPIED,
                   map_spacing: float = SPACING) -> tuple[Recording, TfTree]:
    """:func:`read_rosbag`'s recording and the bag's tf tree (to put other sensors, a camera, in its frame)."""
    from .readers import recording_from_table

    path = Path(path)
    if not is_rosbag(path):
        raise DataFormatError("not a ROS bag: a ROS 1 .bag file or a ROS 2 bag folder (with metadata.yaml)",
                              path=path)
    AnyReader = _any_reader()
    try:
        reader_cm = AnyReader([path])
        reader = reader_cm.__enter__()
    except Exception as e:  # noqa: BLE001 - rosbags' own errors: a damaged or unknown bag
        raise DataFormatError(f"cannot open the bag: {e}", path=path) from None
    try:
        if topic is None:
            found = people_topics(reader)
            if not found:
                topics = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
                raise DataFormatError(f"no topic holds a list of people (fields {', '.join(LIST_FIELDS)}); its "
                                      f"topics: {topics}. Name one: {TOPIC_HINT}", path=path)
            if len(found) > 1:
                raise DataFormatError("several topics hold people: " + ", ".join(f"{t} ({m})" for t, m in found)
                                      + f"; name one: {TOPIC_HINT}", path=path)
            topic = found[0][0]
        elif topic not in {c.topic for c in reader.connections}:
            topics = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            raise DataFormatError(f"no topic {topic} in the bag; its topics: {topics}", path=path)
        det = _read_people(reader, path, topic)
        tree = _tf_messages(reader, path)
        grid = None if map_topic is None else _last_map(reader, path, map_topic)
    finally:
        reader_cm.__exit__(None, None, None)
    if not det.time:
        raise DataFormatError(f"topic {topic} holds no people (every message's list is empty)", path=path)
    spaces = sorted({n for n in det.ns if n is not None})
    if marker_ns is not None or len(spaces) > 1:  # markers of several kinds per person (spheres, labels, ...)
        if marker_ns not in spaces:
            counts = pd.Series([n for n in det.ns if n is not None]).value_counts().sort_index()
            raise DataFormatError(f"topic {topic}'s markers come in namespaces "
                                  + ", ".join(f"{n!r} ({c} markers)" for n, c in counts.items())
                                  + (f", not {marker_ns!r}" if marker_ns is not None else "")
                                  + ": name the one that marks the people's positions: hst data convert BAG "
                                  "--marker-ns NS (read_rosbag(marker_ns=...))", path=path)
        keep = [i for i, n in enumerate(det.ns) if n == marker_ns]
        det = _Detections(*([getattr(det, f)[i] for i in keep] for f in ("time", "frame", "ident", "ns", "xyz",
                                                                             "message")), det.skipped)
    if det.skipped:
        log.info("%s: %d elements of %s skipped (marker deletions, tracks marked occluded)", path, det.skipped, topic)

    times, xyz = np.asarray(det.time, np.float64), np.asarray(det.xyz, np.float64)
    frames = np.asarray(det.frame, object)
    own = sorted(set(frames))
    asked = frame is not None
    if frame is None:
        moving = [f for f in own if f in tree and tree.moves(f)]
        frame = tree.chain(moving[0])[-1] if moving else (own[0] if len(own) == 1 else None)
        if frame is None:
            raise DataFormatError(f"the people of {topic} come in several frames ({', '.join(own)}) and /tf puts "
                                  "them in no common one; name one: hst data convert BAG --frame F", path=path)
        if moving:
            log.info("%s: %s is in %s, which moves in /tf: positions put in %s", path, topic, moving[0], frame)
    elif frame not in tree and any(f != frame for f in own):
        raise DataFormatError(f"--frame {frame}: not a frame of the bag's /tf (its people are in "
                              f"{', '.join(own)})", path=path)
    ok = np.ones(len(times), bool)
    for f in own:
        rows = frames == f
        if f == frame:
            continue
        if f not in tree:
            raise DataFormatError(f"{topic}'s people are in frame {f!r}, which the bag's /tf does not know; "
                                  f"cannot put them in {frame!r}", path=path)
        try:
            R, p, good = tree.transform(f, frame, times[rows])
        except ValueError as e:
            raise DataFormatError(str(e), path=path) from None
        xyz[rows] = np.einsum("nij,nj->ni", R, xyz[rows]) + p
        ok[rows] = good
    if not ok.all():
        log.warning("%s: %d of %d detections left out: no transform into %s within %g s of them", path,
                    int((~ok).sum()), len(ok), frame, TF_REACH)
    if not asked and frame in ROBOT_FRAMES and not tree.moves(frame):
        log.warning("%s: %s's people are in %s, a frame that moves with the robot, and the bag's /tf cannot put "
                    "them in a fixed one: their tracks carry the robot's own motion", path, topic, frame)

    ids = [det.ident[i] for i in np.flatnonzero(ok)]
    if ids and not all(isinstance(v, int | np.integer) for v in ids):
        ids = [str(v) for v in ids]
    df = pd.DataFrame({"timestamp": times[ok], "agent_id": ids, "x": xyz[ok, 0], "y": xyz[ok, 1]})
    messages = np.asarray(det.message)[ok]
    dup = df.duplicated(["timestamp", "agent_id"], keep=False)
    if dup.any():
        same = df[dup].duplicated(keep=False)  # the very same row twice (a message republished): one is kept
        if not same.all():
            i = int(np.flatnonzero(dup.to_numpy() & ~same.reindex(df.index, fill_value=False).to_numpy())[0])
            raise DataFormatError(f"topic {topic}, message {messages[i]}: person {df.agent_id.iloc[i]!r} twice at "
                                  f"{df.timestamp.iloc[i]:.3f} s at two places", path=path)
        log.warning("%s: %d detections repeated at the same stamp (a message republished?): kept once", path,
                    int(df.duplicated(["timestamp", "agent_id"]).sum()))
        df = df.drop_duplicates(["timestamp", "agent_id"]).reset_index(drop=True)
    rec = recording_from_table(df, dt=dt, name=name or path.stem)
    meta = {**rec.meta, "topic": topic, "frame": frame}
    robot = robot_frame or next((f for f in ROBOT_FRAMES if f in tree), None)
    if robot is not None:
        if robot not in tree:
            raise DataFormatError(f"--robot-frame {robot}: not a frame of the bag's /tf", path=path)
        stamps = np.unique(df.timestamp.to_numpy())
        try:
            _, p, good = tree.transform(robot, frame, stamps)
        except ValueError as e:
            if robot_frame is not None:
                raise DataFormatError(f"the robot's frame: {e}", path=path) from None
            log.warning("%s: the robot's path is not kept (%s)", path, e)  # the default frame: the people still
        else:
            meta["robot"] = {"timestamp": stamps[good].tolist(), "x": p[good, 0].tolist(),
                             "y": p[good, 1].tolist()}
    if grid is not None:
        meta["scene_points"] = _map_in(grid, map_topic, frame, tree, times[ok], map_occupied, map_spacing, path)
        meta["map_topic"] = map_topic
    return Recording(rec.tracks, dt=rec.dt, name=rec.name, source=str(path), meta=meta), tree


def _last_map(reader: Any, path: Path, topic: str) -> Any:
    """The last ``nav_msgs/OccupancyGrid`` on ``topic`` (a SLAM node's grows: the last is the fullest)."""
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        grids = ", ".join(sorted({c.topic for c in reader.connections if c.msgtype.endswith("OccupancyGrid")}))
        raise DataFormatError(f"--map-topic {topic}: no such topic in the bag (its OccupancyGrid topics: "
                              f"{grids or 'none'})", path=path)
    if not all(c.msgtype.endswith("OccupancyGrid") for c in conns):
        raise DataFormatError(f"--map-topic {topic}: a {conns[0].msgtype}, not a nav_msgs/OccupancyGrid", path=path)
    last = None
    for con, _, raw in _progress(reader.messages(connections=conns), conns, path, "map"):
        last = (con, raw)  # deserialised once, the last one only
    if last is None:
        raise DataFormatError(f"--map-topic {topic}: no message", path=path)
    return reader.deserialize(last[1], last[0].msgtype)


def _map_in(grid: Any, topic: str, frame: str, tree: TfTree, times: np.ndarray, occupied: float, spacing: float,
            path: Path) -> dict[str, list[float]]:
    """``meta["scene_points"]`` of a map message, put in ``frame`` at the middle of ``times``."""
    pts = map_points(grid, occupied, spacing)
    if not len(pts):
        raise DataFormatError(f"--map-topic {topic}: the map ({grid.info.width} x {grid.info.height} cells) has no "
                              f"cell occupied above {occupied:g}", path=path)
    own = _frame(getattr(grid, "header", None)) or frame
    if own != frame:
        fix = f"convert the people into the map's frame: hst data convert BAG --frame {own}"
        if own not in tree:
            raise DataFormatError(f"the map on {topic} is in frame {own!r}, which the bag's /tf does not know; "
                                  f"cannot put it in {frame!r} ({fix})", path=path)
        ends = np.array([np.median(times), times.min(), times.max()])
        try:
            R, p, good = tree.transform(own, frame, ends)
        except ValueError as e:
            raise DataFormatError(f"the map on {topic}: {e} ({fix})", path=path) from None
        if not good[0]:
            raise DataFormatError(f"the map on {topic}: no transform from {own!r} to {frame!r} within {TF_REACH:g} s "
                                  f"of the recording's middle ({fix})", path=path)
        if good[1:].all() and (np.abs(p[1] - p[2]).max() > 0.05 or np.abs(R[1] - R[2]).max() > 0.01):
            log.warning("%s: the map's frame %s moves in %s during the recording: its points are put there as at "
                        "the recording's middle; %s", path, own, frame, fix)
        pts = pts @ R[0, :2, :2].T + p[0, :2]
    return {"x": pts[:, 0].tolist(), "y": pts[:, 1].tolist()}


# ------------------------------------------------------------------------------------------------ writing
PERSON_MSG = """string name
geometry_msgs/Point position
geometry_msgs/Point velocity
float64 reliability
string[] tagnames
string[] tags
"""
PEOPLE_MSG = """std_msgs/Header header
people_msgs/Person[] people
"""


def _robot_poses(rec: Recording, times: np.ndarray) -> np.ndarray | None:
    """``[len(times), 3]``: the robot's x, y and heading at ``times`` from ``meta["robot"]`` (heading: the
    direction of its motion, held while it stands still), None without a path."""
    robot = rec.meta.get("robot") if isinstance(rec.meta, dict) else None
    if not robot or not len(robot.get("timestamp", ())):
        return None
    rt = np.asarray(robot["timestamp"], np.float64)
    order = np.argsort(rt, kind="stable")
    rt, rx, ry = rt[order], np.asarray(robot["x"], np.float64)[order], np.asarray(robot["y"], np.float64)[order]
    step = np.hypot(np.diff(rx), np.diff(ry))
    yaw = np.zeros(len(rt))
    heading = 0.0
    for k in range(1, len(rt)):  # the heading of each move; a robot standing keeps the last one
        if step[k - 1] > 1e-3:
            heading = math.atan2(ry[k] - ry[k - 1], rx[k] - rx[k - 1])
        yaw[k] = heading
    yaw[0] = yaw[1] if len(rt) > 1 else 0.0
    yaw = np.unwrap(yaw)
    return np.stack([np.interp(times, rt, v) for v in (rx, ry, yaw)], -1)


def _grid_message(T: Any, points: np.ndarray, resolution: float, header: Any) -> Any:
    """A ``nav_msgs/OccupancyGrid`` (rosbags' types ``T``) whose ``resolution``-metre cells holding one of
    ``points`` ``[P, 2]`` are occupied, with a metre of free cells around them."""
    lo = np.floor((points.min(0) - 1.0) / resolution) * resolution
    size = np.ceil((points.max(0) + 1.0 - lo) / resolution).astype(int)  # [W, H]
    cells = np.zeros((size[1], size[0]), np.int8)
    col, row = np.floor((points - lo) / resolution).astype(int).T
    cells[row, col] = 100
    origin = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(lo[0]), y=float(lo[1]), z=0.0),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    info = T["nav_msgs/msg/MapMetaData"](map_load_time=header.stamp, resolution=float(resolution),
                                         width=int(size[0]), height=int(size[1]), origin=origin)
    return T["nav_msgs/msg/OccupancyGrid"](header=header, info=info, data=cells.reshape(-1))


def write_rosbag(rec: Recording, path: str | Path, topic: str = "/people", fixed_frame: str = "odom",
                 robot_frame: str = "base_link", ros1: bool = True, map_topic: str | None = "/map",
                 map_resolution: float = 0.05) -> Path:
    """``rec`` as a bag of ``people_msgs/People`` on ``topic``, one message per timestamp, as a robot
    logs them: with a robot path (``meta["robot"]``), the people in ``robot_frame`` and ``/tf``
    ``fixed_frame -> robot_frame`` at each stamp (its heading the direction of its motion); without one,
    the people in ``fixed_frame``. Positions only (people_msgs has no keypoints). A recording's static
    scene points (``meta["scene_points"]``: the crowd's walls) go on ``map_topic`` as one
    ``nav_msgs/OccupancyGrid`` in ``fixed_frame`` at the first stamp, as a map server latches it: the cells
    of ``map_resolution`` metres that hold a point occupied (100), the others free (0), a metre of free
    cells around them. A ROS 1 ``.bag`` file by default, else a ROS 2 bag folder. :func:`read_rosbag`
    reads it back into ``rec``'s positions and robot path (and, with ``map_topic``, the walls' cells)."""
    try:
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import Writer as Writer2
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise ImportError("writing ROS bags needs the ros extra: pip install 'hstorch[ros]'") from None
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; write the bag to a new path")
    path.parent.mkdir(parents=True, exist_ok=True)
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = {**get_types_from_msg(PERSON_MSG, "people_msgs/msg/Person"),
             **get_types_from_msg(PEOPLE_MSG, "people_msgs/msg/People")}
    if "tf2_msgs/msg/TFMessage" not in ts.fielddefs:  # not in the ROS 1 store
        types.update(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    ts.register(types)
    T = ts.types
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    tracks = rec.tracks[np.isfinite(rec.tracks["x"].to_numpy()) & np.isfinite(rec.tracks["y"].to_numpy())]
    times = np.unique(tracks["timestamp"].to_numpy(np.float64))
    poses = _robot_poses(rec, times)
    frame = robot_frame if poses is not None else fixed_frame
    seq = iter(range(1 << 62))

    def header(t: float, frame_id: str) -> Any:
        sec = math.floor(t)
        nsec = min(round((t - sec) * 1e9), 999_999_999)
        extra = {"seq": next(seq)} if ros1 else {}
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame_id, **extra)

    zero = T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0)
    walls = rec.scene_points() if map_topic else None
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer as w:
        if walls is not None and len(walls) and len(times):
            grid_msg = _grid_message(T, walls, map_resolution, header(float(times[0]), fixed_frame))
            w.write(w.add_connection(map_topic, "nav_msgs/msg/OccupancyGrid", typestore=ts), round(times[0] * 1e9),
                    serialize(grid_msg, "nav_msgs/msg/OccupancyGrid"))
        people = w.add_connection(topic, "people_msgs/msg/People", typestore=ts)
        tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts) if poses is not None else None
        groups = tracks.groupby("timestamp", sort=True)
        for k, (t, rows) in enumerate(groups):
            xy = rows[["x", "y"]].to_numpy(np.float64)
            stamp_ns = round(float(t) * 1e9)
            if poses is not None:
                x, y, yaw = poses[k]
                c, s = math.cos(yaw), math.sin(yaw)
                d = xy - [x, y]
                xy = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)  # in the robot's frame
                transform = T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=0.0),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
                msg = T["tf2_msgs/msg/TFMessage"](transforms=[T["geometry_msgs/msg/TransformStamped"](
                    header=header(float(t), fixed_frame), child_frame_id=robot_frame, transform=transform)])
                w.write(tf, stamp_ns, serialize(msg, "tf2_msgs/msg/TFMessage"))
            persons = [T["people_msgs/msg/Person"](name=str(i), position=T["geometry_msgs/msg/Point"](
                x=float(px), y=float(py), z=0.0), velocity=zero, reliability=1.0, tagnames=[], tags=[])
                for i, (px, py) in zip(rows["agent_id"], xy, strict=True)]
            msg = T["people_msgs/msg/People"](header=header(float(t), frame), people=persons)
            w.write(people, stamp_ns, serialize(msg, "people_msgs/msg/People"))
    return path
