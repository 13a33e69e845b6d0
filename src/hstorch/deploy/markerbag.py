"""Forecasts as a bag of ``visualization_msgs/MarkerArray``: what a replay predicted, for RViz (``ros2 bag
play`` / ``rosbag play``) and Foxglove, on the robot's own clock.

:class:`MarkerBag` writes, at each prediction, ``/hst/forecast`` (the markers the ROS nodes publish:
:func:`hstorch.deploy.ros.forecast_marker_array`) and, at each frame, ``/hst/people`` (the tracked
people: :func:`hstorch.deploy.ros.people_marker_array`), stamped with the frame's time and in one fixed
frame. ROS 2: a rosbag2 folder with MCAP storage (Foxglove opens its ``.mcap`` file); ROS 1: a ``.bag``
file. Needs the ros extra (``rosbags``).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable, Hashable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .predictor import Forecast
from .ros import MessageTypes, forecast_marker_array, people_marker_array

FORECAST_TOPIC, PEOPLE_TOPIC = "/hst/forecast", "/hst/people"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
NUMPY = {"byte": "uint8", "char": "uint8", "octet": "uint8"}  # ROS base types numpy names otherwise


def default_message(typestore: Any, name: str) -> Any:
    """A message of type ``name`` of ``typestore`` (rosbags) with every field at ROS's default: zeros,
    empty strings and sequences, nested messages likewise."""
    return message_factory(typestore, name)()


def message_factory(typestore: Any, name: str) -> Callable[[], Any]:
    """What makes :func:`default_message`'s messages, the field walk done once (a forecast is hundreds
    of messages)."""
    from rosbags.interfaces import Nodetype  # (the ros extra)

    def maker(kind: tuple) -> Callable[[], Any]:
        node, detail = kind
        if node == Nodetype.NAME:
            return message_factory(typestore, detail)
        if node == Nodetype.BASE:
            base = detail[0]
            value = "" if base == "string" else False if base == "bool" else 0.0 if base.startswith("float") else 0
            return lambda: value
        inner, size = detail
        if inner[0] == Nodetype.BASE and inner[1][0] not in ("string", "bool"):  # numbers: a numpy array
            dtype = np.dtype(NUMPY.get(inner[1][0], inner[1][0]))
            return lambda: np.zeros(size if node == Nodetype.ARRAY else 0, dtype)
        if node == Nodetype.ARRAY:
            each = maker(inner)
            return lambda: [each() for _ in range(size)]
        return list  # a sequence

    cls = typestore.types[name]
    makers = [(field, maker(kind)) for field, kind in typestore.fielddefs[name][1]]
    return lambda: cls(**{field: make() for field, make in makers})


class MarkerBag:
    """A bag of forecasts and people as MarkerArrays, at ``path``: a rosbag2 folder (MCAP storage), or a
    ROS 1 ``.bag`` with ``ros1``. ``frame_id``: the frame the positions are in (the recording's fixed
    frame); ``modes``: the likeliest modes drawn per person. An existing bag at ``path`` is replaced
    when this one is closed; until then it is written beside it."""

    def __init__(self, path: str | Path, ros1: bool = False, frame_id: str = "map", modes: int = 3) -> None:
        try:
            from rosbags.rosbag1 import Writer as Writer1
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise ImportError('a bag of markers needs the ros extra: pip install "hstorch[ros]"') from None
        if modes < 1:
            raise ValueError(f"modes must be at least 1, got {modes}")
        self.path, self.ros1, self.frame_id, self.modes = Path(path), ros1, frame_id, modes
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        self.types = MessageTypes(*(message_factory(self.ts, n) for n in (
            "visualization_msgs/msg/Marker", MARKER_ARRAY, "geometry_msgs/msg/Point")))
        self._staging = self.path.with_name(f".{self.path.name}.partial")  # (a rosbag2 names its file after
        remove_bag(self._staging)                                                 # its folder: the folder inside)
        self._tmp = self._staging if ros1 else self._staging / self.path.name
        if not ros1:
            self._staging.mkdir(parents=True)
        self._writer = Writer1(self._tmp) if ros1 else Writer2(self._tmp, version=8,
                                                                  storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns: dict[str, Any] = {}
        self._serialize = self.ts.serialize_ros1 if ros1 else self.ts.serialize_cdr

    def forecast(self, t: float, forecast: Forecast) -> None:
        """``forecast``, made at ``t`` (seconds), on ``/hst/forecast``."""
        self._write(FORECAST_TOPIC, t, forecast_marker_array(forecast, self.types, self.frame_id, self.modes,
                                                               stamp=self._stamp(t)))

    def people(self, t: float, ids: list[Hashable], positions: np.ndarray,
               poses: Mapping[Hashable, tuple[np.ndarray | None, float | None]] | None = None,
               robot: tuple[float, float] | None = None) -> None:
        """The tracked people at ``t`` (``Predictor.history()``'s ids and positions; ``poses``: the keypoints
        and head yaw of those seen with them then; ``robot``: where it was) on ``/hst/people``
        (:func:`hstorch.deploy.ros.people_marker_array`)."""
        self._write(PEOPLE_TOPIC, t, people_marker_array(ids, positions, self.types, self.frame_id,
                                                         stamp=self._stamp(t), poses=poses, robot=robot))

    def close(self) -> Path:
        """Finish the bag and put it at ``path``; returns ``path``."""
        self._writer.close()
        remove_bag(self.path)
        self._tmp.replace(self.path)
        remove_bag(self._staging)
        return self.path

    def abort(self) -> None:
        """Drop the bag being written (``path`` is left as it was)."""
        try:
            self._writer.close()
        finally:
            remove_bag(self._staging)

    def _stamp(self, t: float) -> Any:
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"a ROS bag's times are seconds >= 0; a frame is stamped {t!r}")
        sec = math.floor(t)
        return self.ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=min(round((t - sec) * 1e9), 999_999_999))

    def _write(self, topic: str, t: float, msg: Any) -> None:
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, MARKER_ARRAY, typestore=self.ts)
        self._writer.write(self._conns[topic], round(t * 1e9), self._serialize(msg, MARKER_ARRAY))


def remove_bag(path: Path) -> None:
    """Delete a bag at ``path``: a rosbag2 folder or a ROS 1 file (nothing there: nothing done)."""
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)
