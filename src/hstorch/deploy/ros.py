"""A :class:`~hstorch.Predictor` behind ROS messages: people messages in, forecasts as markers out.

:class:`RosBridge` holds no ROS dependency: it reads any people message by its field names (the types
``hst data convert`` reads from bags: ``people_msgs/People``, spencer's ``TrackedPersons``, a
``MarkerArray``, ...; ``hstorch.data.rosbag``) and builds ``visualization_msgs/MarkerArray`` from the
message classes it is given, so that one piece of code serves the rclpy node (``scripts/ros2_node.py``),
the rospy node (``scripts/ros1_node.py``) and the tests, which run it on messages of the `rosbags`
library and, where ROS 1 is installed, on live rospy messages.
"""

from __future__ import annotations

import colorsys
import gc
import math
import zlib
from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..data.maps import OCCUPIED, SPACING
from ..data.rosbag import _frame, _person, _stamp, decode_image, map_points, message_header, people_list, yaw_of
from ..eval.collision import as_collision_map
from ..pose.skeleton import BONES
from .predictor import Forecast, Predictor, read_scene_points
from .risk import CollisionRisk

if TYPE_CHECKING:
    from ..pose.online import CameraKeypoints

ARROW, CUBE, SPHERE, CYLINDER, LINE_STRIP, LINE_LIST, TEXT_VIEW_FACING = 0, 1, 2, 3, 4, 5, 9  # Marker types
ADD, DELETEALL = 0, 3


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
    :meth:`on_people`, the fixed frame the pose is in). ``max_offset``: seconds between a camera image
    (:meth:`on_image`) and the people message its keypoints go with, at most.
    """

    def __init__(self, predictor: Predictor, marker_ns: str | None = None, modes: int = 3,
                 frame_id: str | None = None, max_offset: float = 0.1) -> None:
        if modes < 1:
            raise ValueError(f"modes must be at least 1, got {modes}")
        self.predictor, self.marker_ns, self.modes, self.frame_id = predictor, marker_ns, modes, frame_id
        self.max_offset = max_offset
        self._seen: dict[Hashable, tuple[float, float]] | None = None  # the last people, in the fixed frame
        self._posed: tuple[float, dict[Hashable, tuple[np.ndarray, float]]] | None = None  # from the camera
        self._poses: dict[Hashable, tuple[np.ndarray, float]] = {}  # those the last people message got
        self._map_frame: str | None = None  # the frame of the map on_map placed as it came (no pose)
        self._map: np.ndarray | None = None  # [P, 2] the last map's points in its own frame
        self._map_pose: tuple[float, float, float] | None = None  # where they were put (None: as they came)
        self._plan: tuple[np.ndarray, np.ndarray | None, float, float] | None = None  # see on_plan
        self.last_forecast: Forecast | None = None  # the forecast of the last people message

    def detections(self, msg: Any) -> tuple[float, str, dict[Hashable, tuple[float, float]]]:
        """``(stamp in seconds, frame_id, {id: (x, y)})`` of one people message (deletion markers,
        occluded tracks and, with ``marker_ns``, markers of other namespaces left out)."""
        items = people_list(msg)
        if items is None:
            raise ValueError(f"a {type(msg).__name__} holds no list of people (hstorch.data.rosbag.LIST_FIELDS)")
        header = self.header(msg)
        stamp, frame = _stamp(header), _frame(header)
        out: dict[Hashable, tuple[float, float]] = {}
        for item in items:
            person = _person(item)
            if person is None or (person[1] is not None and self.marker_ns is not None and person[1] != self.marker_ns):
                continue
            out[person[0]] = person[2][:2]
        return stamp, frame, out

    def header(self, msg: Any) -> Any:
        """The header a people message was stamped with (a MarkerArray's: its first person marker's, of
        ``marker_ns``); None without one (``hstorch.data.rosbag.message_header``)."""
        return message_header(msg, self.marker_ns)

    def on_people(self, msg: Any, robot_pose: tuple[float, float, float] | None = None,
                  fixed_frame: str | None = None) -> float:
        """Feed one people message to the predictor; returns its stamp. ``robot_pose`` ``(x, y, yaw)``: the
        robot's pose in ``fixed_frame`` at the message's stamp, for people in the robot's own frame (a
        tf lookup in the node)."""
        stamp, frame, people = self.detections(msg)
        if not stamp:
            raise ValueError("the people message has no header stamp: hst needs the time each frame was seen")
        if robot_pose is None and frame and self._map_frame and frame != self._map_frame:
            raise ValueError(f"people in {frame!r}, the map in {self._map_frame!r}: set the node's fixed_frame, "
                             "so that tf puts both in it")
        frames: dict[Hashable, Any] = dict(people)
        c, s = 1.0, 0.0
        if robot_pose is not None:
            c, s = math.cos(robot_pose[2]), math.sin(robot_pose[2])
        self._poses = {}
        if self._posed is not None and abs(self._posed[0] - stamp) <= self.max_offset:
            for track, (kp, yaw) in self._posed[1].items():  # the camera's keypoints, in the message's frame
                if track in frames:
                    self._poses[track] = (kp, yaw)  # (the fixed frame's axes, as people_markers draws them)
                    if robot_pose is not None:  # fixed-frame axes into the robot's: turned by -yaw
                        kp = kp @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)
                        yaw = yaw - robot_pose[2]
                    frames[track] = {"position": frames[track], "keypoints": kp, "head_yaw": yaw}
        self.predictor.update(stamp, frames, robot_pose=robot_pose)
        if self.frame_id is None:
            self.frame_id = fixed_frame if robot_pose is not None and fixed_frame else frame
        if robot_pose is not None:  # where the camera will look for them: the fixed frame
            x0, y0 = robot_pose[0], robot_pose[1]
            people = {i: (x0 + c * x - s * y, y0 + s * x + c * y) for i, (x, y) in people.items()}
        self._seen = people
        return stamp

    def forecast_markers(self, msg: Any, types: MessageTypes, robot_pose: tuple[float, float, float] | None = None,
                         fixed_frame: str | None = None, stamp: Any = None) -> Any:
        """What a node does with one people message: :meth:`on_people`, then the forecast as :meth:`markers`
        stamped ``stamp``. Raises ValueError for a bad frame (no stamp, a NaN position, a duplicate id,
        time going backwards): the predictor is left as it was, and the node logs it and goes on."""
        self.on_people(msg, robot_pose=robot_pose, fixed_frame=fixed_frame)
        self.last_forecast = self.predictor.predict()
        return self.markers(self.last_forecast, types, stamp=stamp)

    def people_markers(self, types: MessageTypes, stamp: Any = None) -> Any:
        """The people as the predictor holds them (:func:`people_marker_array`: paths, where they are, ids)
        with the keypoints and head yaw the camera gave the last people message, in the bridge's frame."""
        ids, positions, _, _ = self.predictor.history()
        return people_marker_array(ids, positions, types, self.frame_id or "", stamp=stamp, poses=self._poses)

    def on_image(self, msg: Any, intrinsics: np.ndarray, cam_rot: np.ndarray, cam_pos: np.ndarray,
                 poser: CameraKeypoints, ground: float = 0.0) -> int:
        """Keypoints from one camera image (``sensor_msgs/Image`` or ``CompressedImage``) for the people of
        the last people message, put with the next people messages within ``max_offset`` seconds of the
        image's stamp (a model that reads keypoints then sees them). ``cam_rot``, ``cam_pos``: the pose of
        the image's optical frame in the frame the people are predicted in (the fixed frame), at the
        image's stamp; ``intrinsics``: its camera matrix; ``ground``: the floor's z there. Returns how
        many people were posed."""
        stamp = _stamp(getattr(msg, "header", None))
        if self._seen is None or not stamp:
            return 0
        kind = "sensor_msgs/msg/CompressedImage" if hasattr(msg, "format") else "sensor_msgs/msg/Image"
        posed = poser.estimate(decode_image(msg, kind), intrinsics, cam_rot, cam_pos, self._seen, ground=ground)
        self._posed = (stamp, posed)
        return len(posed)

    def on_map(self, msg: Any, pose: tuple[float, float, float] | None = None, occupied: float = OCCUPIED,
               spacing: float = SPACING) -> int:
        """A ``nav_msgs/OccupancyGrid`` (a map) as the predictor's static scene points (:func:`map_points`),
        for a model that reads them; returns how many. ``pose`` ``(x, y, yaw)``: the pose of the map's frame
        in the frame the people are predicted in (the fixed frame; a tf lookup in the node), for a map in
        another frame. Raises ValueError for a map in another frame than the bridge's without a pose, for a
        map with no occupied cell and for a model that reads no scene points."""
        if not self.predictor.wants_scene_points:
            raise ValueError("this model reads no scene points (its HSTConfig.scene_encoder is not 'points')")
        frame = _frame(getattr(msg, "header", None))
        if pose is None and frame and self.frame_id and frame != self.frame_id:
            raise ValueError(f"the map is in {frame!r}, the people are predicted in {self.frame_id!r}: the map's "
                             "pose in that frame is needed (the node's fixed_frame and tf)")
        pts = map_points(msg, occupied=occupied, spacing=spacing)
        if not len(pts):
            raise ValueError(f"the map ({msg.info.width} x {msg.info.height} cells) has no cell occupied "
                             f"above {occupied:g}")
        self._map, self._map_frame = pts, frame if pose is None else None
        self._place_map(pose)
        return len(pts)

    def move_map(self, pose: tuple[float, float, float]) -> bool:
        """Put the last map (placed with a pose) at ``pose`` now: its frame in the fixed frame as tf has it
        after localisation corrected it (map -> odom). True where it moved (1 cm or 1 mrad or more) and
        the predictor's scene points were moved with it."""
        if self._map is None or self._map_pose is None:
            return False
        dx, dy = pose[0] - self._map_pose[0], pose[1] - self._map_pose[1]
        turn = abs(math.remainder(pose[2] - self._map_pose[2], math.tau))
        if math.hypot(dx, dy) < 0.01 and turn < 1e-3:
            return False
        self._place_map(pose)
        return True

    def _place_map(self, pose: tuple[float, float, float] | None) -> None:
        pts = self._map
        if pose is not None:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            pts = np.stack([pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]], 1)
        self.predictor.set_scene_points(pts)
        self._map_pose = None if pose is None else tuple(map(float, pose))

    def on_plan(self, msg: Any, pose: tuple[float, float, float] | None = None, speed: float = 0.5) -> int:
        """A ``nav_msgs/Path`` (a planner's plan for the robot) as the path :meth:`collision` scores the
        forecasts against, until the next one; an empty path clears it. Returns its number of poses.
        ``pose`` ``(x, y, yaw)``: the pose of the path's frame in the fixed frame (a tf lookup in the node),
        for a path in another frame. The path's times: its poses' stamps where they all have one and they
        increase (a trajectory); else the robot is taken to follow it at ``speed`` m/s from its first pose at
        the path's stamp (or, without one, at the forecast's time)."""
        poses = list(getattr(msg, "poses", None) or [])
        if not poses:
            self._plan = None
            return 0
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"plan_speed must be a positive number of m/s, got {speed!r}")
        frame = _frame(getattr(msg, "header", None))
        if pose is None and frame and self.frame_id and frame != self.frame_id:
            raise ValueError(f"the plan is in {frame!r}, the people are predicted in {self.frame_id!r}: the plan's "
                             "pose in that frame is needed (the node's fixed_frame and tf)")
        xy = np.array([(p.pose.position.x, p.pose.position.y) for p in poses], dtype=np.float64)  # [T, 2]
        if not np.isfinite(xy).all():
            raise ValueError("the plan holds a position that is not finite")
        if pose is not None:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            xy = np.stack([pose[0] + c * xy[:, 0] - s * xy[:, 1], pose[1] + s * xy[:, 0] + c * xy[:, 1]], 1)
        stamps = np.array([_stamp(getattr(p, "header", None)) for p in poses])
        timed = bool((stamps > 0).all() and (np.diff(stamps) > 0).all())
        self._plan = (xy, stamps if timed else None, _stamp(getattr(msg, "header", None)), float(speed))
        return len(xy)

    def collision(self, radius: float, forecast: Forecast | None = None) -> CollisionRisk | None:
        """:meth:`Forecast.collision_probability` of ``forecast`` (the last one by default) for the robot on
        the plan :meth:`on_plan` holds, within ``radius`` metres; None without a plan or a forecast."""
        forecast = self.last_forecast if forecast is None else forecast
        if self._plan is None or forecast is None:
            return None
        xy, times, start, speed = self._plan
        if times is None:  # along the path at the robot's speed
            along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
            keep = np.concatenate([[True], np.diff(along) > 0])  # (repeated poses: one time each)
            xy, times = xy[keep], (start or forecast.timestamp) + along[keep] / speed
        return forecast.collision_probability(xy, radius, times=times)

    @property
    def map_needs_tf(self) -> bool:
        """Whether the map now held was put in the fixed frame with a pose (one to follow in tf)."""
        return self._map is not None and self._map_pose is not None

    def markers(self, forecast: Forecast, types: MessageTypes, stamp: Any = None, width: float = 0.05) -> Any:
        """:func:`forecast_marker_array` of ``forecast`` in the bridge's frame, its ``modes`` likeliest modes."""
        return forecast_marker_array(forecast, types, self.frame_id or "", modes=self.modes, stamp=stamp, width=width)


def forecast_marker_array(forecast: Forecast, types: MessageTypes, frame_id: str, modes: int = 3, stamp: Any = None,
                          width: float = 0.05, ellipse_every: int = 3) -> Any:
    """A ``MarkerArray`` in ``frame_id``: a DELETEALL first (tracks gone since the last one vanish), then
    per track a line strip (ns ``hst_modes``) per drawn mode through the mode's means, its alpha the
    mode's weight, a sphere (ns ``hst_most_likely``) at the most likely mode's end, and the most likely
    mode's 1-sigma ellipse at every ``ellipse_every``-th future step, the last included (ns
    ``hst_uncertainty``: a flat cylinder, its diameters twice the standard deviations along the
    covariance's axes, turned to the major one; id ``a * F + step``, 0-based; ``ellipse_every`` 0: none;
    the default, 3, is each 1.2 s of the ETH/UCY models' 12 steps, and keeps the array small: rclpy
    takes 30 to 60 us a marker). Marker ids are stable per track and mode. ``stamp``:
    the header stamp to put on them (a ``builtin_interfaces/Time``; default left as built)."""
    out = types.MarkerArray()
    out.markers = [_marker(types, frame_id, stamp, action=DELETEALL)]
    drawn = forecast.likeliest_modes(modes)
    best = int(np.argmax(forecast.weights))  # the most likely mode (the weights are the scene's)
    weights = forecast.weights[drawn] / max(float(forecast.weights[drawn].max()), 1e-12)
    for a, track in enumerate(forecast.track_ids):
        colour = _colour(track)
        for j, (m, w) in enumerate(zip(drawn, weights, strict=True)):
            line = _marker(types, frame_id, stamp, "hst_modes", a * len(drawn) + j, LINE_STRIP, colour,
                           float(0.25 + 0.75 * w))
            line.scale.x = width
            line.points = [_point(types, x, y) for x, y in forecast.means[a, :, m]]  # [F, 2]
            out.markers.append(line)
        end = _marker(types, frame_id, stamp, "hst_most_likely", a, SPHERE, colour, 1.0)
        end.scale.x = end.scale.y = end.scale.z = 0.3
        x, y = forecast.most_likely[a, -1]
        end.pose.position.x, end.pose.position.y = float(x), float(y)
        out.markers.append(end)
        F = forecast.most_likely.shape[1]
        steps = np.arange(F - 1, -1, -ellipse_every)[::-1] if ellipse_every > 0 else np.zeros(0, int)
        sd, yaws = _ellipses(forecast.covariances[a, steps, best])  # [S, 2], [S]
        for step, mean, (major, minor), yaw in zip(steps.tolist(), forecast.most_likely[a, steps], sd, yaws,
                                                   strict=True):
            disc = _marker(types, frame_id, stamp, "hst_uncertainty", a * F + step, CYLINDER, colour, 0.15)
            disc.scale.x, disc.scale.y, disc.scale.z = 2.0 * major, 2.0 * minor, 0.02
            disc.pose.position.x, disc.pose.position.y = float(mean[0]), float(mean[1])
            disc.pose.orientation.z, disc.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
            out.markers.append(disc)
    return out


def _ellipses(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The standard deviations along the axes ``[N, 2]`` (major, minor) and the major axis' angle ``[N]``
    of covariances ``[N, 2, 2]``."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    half, r = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    sd = np.sqrt(np.maximum(np.stack([half + r, half - r], -1), 0.0))  # [N, 2]
    return sd, 0.5 * np.arctan2(2.0 * b, a - c)


def people_marker_array(ids: list[Hashable], positions: np.ndarray, types: MessageTypes, frame_id: str,
                        stamp: Any = None, width: float = 0.03,
                        poses: Mapping[Hashable, tuple[np.ndarray | None, float | None]] | None = None,
                        robot: tuple[float, float] | None = None) -> Any:
    """The tracked people as a ``MarkerArray`` (``Predictor.history()``'s ``ids`` and ``positions`` ``[A, H,
    2]``, NaN = missing): a DELETEALL, then per track its observed path as a line strip (ns
    ``hst_history``) and, for those seen at the last step, a cylinder where they are (ns ``hst_people``)
    and their id as text (ns ``hst_ids``), in the track's colour of :func:`forecast_marker_array`.
    ``poses``: ``{track: (keypoints [33, 3] or None, head yaw or None)}`` seen now (hstorch's keypoints:
    metres about the mid-hip point, the frame's axes): the skeleton's bones as a line list standing on
    the ground (ns ``hst_skeleton``) and the head's direction as a 0.6 m arrow at head height (ns
    ``hst_head``). ``robot``: its ``(x, y)``, a grey box (ns ``hst_robot``)."""
    out = types.MarkerArray()
    out.markers = [_marker(types, frame_id, stamp, action=DELETEALL)]
    if robot is not None and np.isfinite(robot).all():
        box = _marker(types, frame_id, stamp, "hst_robot", 0, CUBE, (0.5, 0.5, 0.5), 0.9)
        box.scale.x, box.scale.y, box.scale.z = 0.5, 0.5, 0.4
        box.pose.position.x, box.pose.position.y, box.pose.position.z = float(robot[0]), float(robot[1]), 0.2
        out.markers.append(box)
    for a, track in enumerate(ids):
        finite = np.isfinite(positions[a]).all(-1)  # [H]
        seen = positions[a][finite]  # [<=H, 2]
        colour = _colour(track)
        if len(seen) > 1:
            line = _marker(types, frame_id, stamp, "hst_history", a, LINE_STRIP, colour, 0.8)
            line.scale.x = width
            line.points = [_point(types, x, y) for x, y in seen]
            out.markers.append(line)
        if not finite[-1]:  # not seen now: its path only
            continue
        x, y = float(seen[-1, 0]), float(seen[-1, 1])
        body = _marker(types, frame_id, stamp, "hst_people", a, CYLINDER, colour, 0.6)
        body.scale.x, body.scale.y, body.scale.z = 0.4, 0.4, 1.7
        body.pose.position.x, body.pose.position.y, body.pose.position.z = x, y, 0.85
        out.markers.append(body)
        text = _marker(types, frame_id, stamp, "hst_ids", a, TEXT_VIEW_FACING, colour, 1.0)
        text.scale.z = 0.4
        text.text = str(track)
        text.pose.position.x, text.pose.position.y, text.pose.position.z = x, y, 2.0
        out.markers.append(text)
        kp, yaw = (poses or {}).get(track, (None, None))
        if kp is not None and np.isfinite(kp).any():
            kp = np.asarray(kp, np.float64)
            joints = kp + [x, y, -np.nanmin(kp[:, 2])]  # [33, 3] its lowest keypoint on the ground
            bones = [(i, j) for i, j in BONES if np.isfinite(joints[[i, j]]).all()]
            bone = _marker(types, frame_id, stamp, "hst_skeleton", a, LINE_LIST, colour, 1.0)
            bone.scale.x = width
            bone.points = [_point(types, *joints[k]) for pair in bones for k in pair]
            out.markers.append(bone)
        if yaw is not None and math.isfinite(yaw):
            head = _marker(types, frame_id, stamp, "hst_head", a, ARROW, colour, 1.0)
            head.scale.x, head.scale.y, head.scale.z = 0.05, 0.1, 0.1  # shaft and head diameters, head length
            tip = (x + 0.6 * math.cos(yaw), y + 0.6 * math.sin(yaw))
            head.points = [_point(types, x, y, 1.7), _point(types, *tip, 1.7)]
            out.markers.append(head)
    return out


def _marker(types: MessageTypes, frame_id: str, stamp: Any, ns: str = "", ident: int = 0, kind: int = 0,
            colour: tuple[float, float, float] = (0.0, 0.0, 0.0), alpha: float = 0.0, action: int = ADD) -> Any:
    marker = types.Marker()
    marker.header.frame_id = frame_id
    if stamp is not None:
        marker.header.stamp = stamp
    marker.action = action
    if action == ADD:
        marker.ns, marker.id, marker.type = ns, ident, kind
        marker.color.r, marker.color.g, marker.color.b = colour
        marker.color.a = alpha
        marker.pose.orientation.w = 1.0
    return marker


NODE_PARAMETERS: dict[str, Any] = {
    "pretrained": "eth_ucy-zara1", "checkpoint": "", "people_topic": "/people",
    "people_type": "people_msgs/msg/People", "fixed_frame": "", "modes": 3, "marker_ns": "", "image_topic": "",
    "image_type": "sensor_msgs/msg/Image", "camera_info_topic": "", "pose_people": 3, "pose_hz": 2.0,
    "publish_people": False, "scene_points": "", "map_topic": "", "map_occupied": OCCUPIED, "map_spacing": SPACING,
    "scene_radius": 0.0, "plan_topic": "", "plan_speed": 0.5, "collision_radius": 0.6, "collision_map": ""}
"""The ROS nodes' parameters (scripts/ros2_node.py, scripts/ros1_node.py) and their defaults, whose types
ROS 2 holds them to (a float's value needs its decimal point); every one, commented, in
examples/ros/hst_params.yaml."""


def node_bridge(params: Mapping[str, Any]) -> RosBridge:
    """What a node (scripts/ros2_node.py, scripts/ros1_node.py) builds from its parameters: the Predictor
    of ``checkpoint`` or ``pretrained`` (for a model that reads static scene points: ``scene_points``, a file
    of them in ``fixed_frame``, :func:`~hstorch.deploy.predictor.read_scene_points`, a map's YAML read a
    point per ``map_spacing`` metres; or ``map_topic``, for the node to give :meth:`RosBridge.on_map`; and
    ``scene_radius``, the Predictor's, 0 for the model's own; ``collision_map``, a map of the chance of a
    collision, ``hst calibrate --collision-map``'s, which must cover ``collision_radius``), then the bridge
    (``marker_ns``, ``modes``, ``fixed_frame``). The garbage collector's objects so far are frozen: no
    collector pauses mid-frame for them (docs/deploy.md)."""
    radius = float(params.get("scene_radius") or 0.0) or None
    cmap = as_collision_map(params.get("collision_map") or None)
    if cmap is not None:
        cmap.coefficients(float(params.get("collision_radius", NODE_PARAMETERS["collision_radius"])))
    predictor = (Predictor.from_checkpoint(params["checkpoint"], scene_radius=radius, collision_map=cmap)
                 if params["checkpoint"] else
                 Predictor.from_pretrained(params["pretrained"], scene_radius=radius, collision_map=cmap))
    if params.get("scene_points"):
        spacing = float(params.get("map_spacing", SPACING))
        predictor.set_scene_points(read_scene_points(params["scene_points"], spacing))
    elif predictor.wants_scene_points and not predictor.memory_cell and not params.get("map_topic"):
        raise ValueError("this model reads static scene points (walls, a map): give the node scene_points (a file "
                         "of them in the fixed frame) or map_topic (a nav_msgs/OccupancyGrid topic)")
    gc.collect()
    gc.freeze()
    return RosBridge(predictor, marker_ns=params["marker_ns"] or None, modes=int(params["modes"]),
                     frame_id=params["fixed_frame"] or None)


def node_plan(params: Mapping[str, Any]) -> tuple[str, float, float] | None:
    """A node's ``plan_topic``, ``plan_speed`` and ``collision_radius`` (None without a plan topic), checked:
    the plan it scores each forecast against (:meth:`RosBridge.on_plan`, :meth:`RosBridge.collision`)."""
    if not params.get("plan_topic"):
        return None
    speed, radius = float(params["plan_speed"]), float(params["collision_radius"])
    for name, value in (("plan_speed", speed), ("collision_radius", radius)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {params[name]!r}")
    return str(params["plan_topic"]), speed, radius


def node_camera(params: Mapping[str, Any], bridge: RosBridge) -> tuple[CameraKeypoints, str] | str:
    """A node's camera (``image_topic``): the poser of ``pose_people`` people and the CameraInfo topic
    (``camera_info_topic``, by default the image's sibling), or why the camera goes unused (a warning to log:
    a model that reads no keypoints, or no ``fixed_frame`` to put the camera in)."""
    if not bridge.predictor.wants_keypoints:
        return "hst: the model reads no keypoints; image_topic is not used"
    if not params["fixed_frame"]:
        return "hst: image_topic needs fixed_frame (the camera's pose in it, from tf)"
    from ..pose import extract  # (the pose extra; looked up here, so that tests can stand in for BlazePose)
    from ..pose.bag import info_topic
    from ..pose.online import CameraKeypoints

    poser = CameraKeypoints(max_people=int(params["pose_people"]), estimator=extract.PoseEstimator())
    return poser, params["camera_info_topic"] or info_topic(params["image_topic"])


def _point(types: MessageTypes, x: float, y: float, z: float = 0.0) -> Any:
    p = types.Point()
    p.x, p.y, p.z = float(x), float(y), float(z)
    return p


def _colour(track: Hashable) -> tuple[float, float, float]:
    """A colour of its own for each track id, the same on every frame."""
    return colorsys.hsv_to_rgb((zlib.crc32(str(track).encode()) % 360) / 360.0, 0.85, 1.0)


def rotation_of(q: Any) -> np.ndarray:
    """The 3 x 3 rotation matrix of a quaternion message (x, y, z, w)."""
    from ..data.rosbag import _quat_to_matrix

    return _quat_to_matrix(np.array([[q.x, q.y, q.z, q.w]], np.float64))[0]


def pose_of(tf: Any) -> tuple[float, float, float]:
    """``(x, y, yaw)`` of a ``geometry_msgs/TransformStamped`` (a tf lookup's answer)."""
    t = tf.transform.translation
    return (t.x, t.y, yaw_of(tf.transform.rotation))
