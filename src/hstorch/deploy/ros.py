"""A :class:`~hstorch.Predictor` behind ROS messages: people messages in, forecasts as markers out.

:class:`RosBridge` holds no ROS dependency: it reads any people message by its field names (the types
``hst data convert`` reads from bags: ``people_msgs/People``, spencer's ``TrackedPersons``, a
``MarkerArray``, ...; ``hstorch.data.rosbag``) and builds ``visualization_msgs/MarkerArray`` from the
message classes it is given, so that one piece of code serves an rclpy node (``examples/ros2_node.py``)
and the tests, which run it on messages of the `rosbags` library.
"""

from __future__ import annotations

import colorsys
import math
import zlib
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

from ..data.rosbag import _frame, _person, _stamp, people_list
from .predictor import Forecast, Predictor

LINE_STRIP, SPHERE, ADD, DELETEALL = 4, 2, 0, 3  # visualization_msgs/Marker constants


@dataclass(frozen=True)
class MessageTypes:
    """The message classes markers are built from: rclpy's (``visualization_msgs.msg.Marker`` ...) or any
    with the same fields. Each is called with no arguments and its fields are then set."""

    Marker: Any
    MarkerArray: Any
    Point: Any


class RosBridge:
    """People messages into ``predictor``; its forecasts as a ``MarkerArray``.

    ``marker_ns``: for people published as markers, the namespace of those that are the people (others
    are ignored). ``modes``: the likeliest modes drawn for each person. ``frame_id``: the frame the
    markers are in (that of the people messages by default; with ``robot_pose`` given to
    :meth:`on_people`, the fixed frame the pose is in).
    """

    def __init__(self, predictor: Predictor, marker_ns: str | None = None, modes: int = 3,
                 frame_id: str | None = None) -> None:
        if modes < 1:
            raise ValueError(f"modes must be at least 1, got {modes}")
        self.predictor, self.marker_ns, self.modes, self.frame_id = predictor, marker_ns, modes, frame_id

    def detections(self, msg: Any) -> tuple[float, str, dict[Hashable, tuple[float, float]]]:
        """``(stamp in seconds, frame_id, {id: (x, y)})`` of one people message (deletion markers,
        occluded tracks and, with ``marker_ns``, markers of other namespaces left out)."""
        items = people_list(msg)
        if items is None:
            raise ValueError(f"a {type(msg).__name__} holds no list of people (hstorch.data.rosbag.LIST_FIELDS)")
        header = getattr(msg, "header", None)
        stamp, frame = _stamp(header), _frame(header)
        out: dict[Hashable, tuple[float, float]] = {}
        for item in items:
            person = _person(item)
            if person is None or (person[1] is not None and self.marker_ns is not None and person[1] != self.marker_ns):
                continue
            if not stamp:
                stamp = _stamp(getattr(item, "header", None))
            frame = frame or _frame(getattr(item, "header", None))
            out[person[0]] = person[2][:2]
        return stamp, frame, out

    def on_people(self, msg: Any, robot_pose: tuple[float, float, float] | None = None,
                  fixed_frame: str | None = None) -> float:
        """Feed one people message to the predictor; returns its stamp. ``robot_pose`` ``(x, y, yaw)``: the
        robot's pose in ``fixed_frame`` at the message's stamp, for people in the robot's own frame (a
        tf lookup in the node)."""
        stamp, frame, people = self.detections(msg)
        if not stamp:
            raise ValueError("the people message has no header stamp: hst needs the time each frame was seen")
        self.predictor.update(stamp, people, robot_pose=robot_pose)
        if self.frame_id is None:
            self.frame_id = fixed_frame if robot_pose is not None and fixed_frame else frame
        return stamp

    def markers(self, forecast: Forecast, types: MessageTypes, stamp: Any = None, width: float = 0.05) -> Any:
        """A ``MarkerArray``: a DELETEALL first (tracks gone since the last one vanish), then per track a
        line strip per drawn mode through the mode's means, its alpha the mode's weight, and a
        sphere at the most likely mode's end. Marker ids are stable per track and mode.
        ``stamp``: the header stamp to put on them (a ``builtin_interfaces/Time``; default left as built)."""
        out = types.MarkerArray()
        out.markers = []
        clear = types.Marker()
        clear.action = DELETEALL
        self._header(clear, stamp)
        out.markers.append(clear)
        modes = forecast.likeliest_modes(self.modes)
        weights = forecast.weights[modes] / max(float(forecast.weights[modes].max()), 1e-12)
        for a, track in enumerate(forecast.track_ids):
            colour = _colour(track)
            for j, (m, w) in enumerate(zip(modes, weights, strict=True)):
                line = types.Marker()
                self._header(line, stamp)
                line.ns, line.id, line.type, line.action = "hst_modes", a * len(modes) + j, LINE_STRIP, ADD
                line.scale.x = width
                line.color.r, line.color.g, line.color.b = colour
                line.color.a = float(0.25 + 0.75 * w)
                line.points = [_point(types, x, y) for x, y in forecast.means[a, :, m]]  # [F, 2]
                line.pose.orientation.w = 1.0
                out.markers.append(line)
            end = types.Marker()
            self._header(end, stamp)
            end.ns, end.id, end.type, end.action = "hst_most_likely", a, SPHERE, ADD
            end.scale.x = end.scale.y = end.scale.z = 0.3
            end.color.r, end.color.g, end.color.b = colour
            end.color.a = 1.0
            x, y = forecast.most_likely[a, -1]
            end.pose.position.x, end.pose.position.y = float(x), float(y)
            end.pose.orientation.w = 1.0
            out.markers.append(end)
        return out

    def _header(self, marker: Any, stamp: Any) -> None:
        marker.header.frame_id = self.frame_id or ""
        if stamp is not None:
            marker.header.stamp = stamp


def _point(types: MessageTypes, x: float, y: float) -> Any:
    p = types.Point()
    p.x, p.y, p.z = float(x), float(y), 0.0
    return p


def _colour(track: Hashable) -> tuple[float, float, float]:
    """A colour of its own for each track id, the same on every frame."""
    return colorsys.hsv_to_rgb((zlib.crc32(str(track).encode()) % 360) / 360.0, 0.85, 1.0)


def yaw_of(q: Any) -> float:
    """The yaw (about +z) of a quaternion message (x, y, z, w)."""
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
