"""scripts/ros2_node.py, the rclpy wiring, run against stand-ins for rclpy, tf2_ros and the message
packages (CI has no ROS): its parameters, its tf lookup at each message's stamp (tf2's meaning: the pose
of the people's frame in the fixed frame), the markers it publishes, and what it does with a frame it
cannot place or a bad one."""

import importlib.util
import math
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from bag_writer import T0, quaternion, typestore  # noqa: E402
from test_ros_bridge import TYPES, marker, people  # noqa: E402

from hstorch import Predictor  # noqa: E402
from hstorch.deploy.ros import SPHERE, RosBridge  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "ros2_node.py"


def robot(t: float) -> tuple[float, float, float]:
    return (0.3 * t, 0.1 * t, 0.2 * t)


def in_base_link(pose: tuple[float, float, float], world: dict) -> dict:
    """Fixed-frame positions as a robot at ``pose`` (x, y, yaw) sees them, in its own frame."""
    x0, y0, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return {i: (c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)) for i, (x, y) in world.items()}


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def walker(i: int, t: float) -> tuple[float, float]:
    return (-2.0 + i + 0.9 * t, 1.5 * i - 0.2 * t)


def keypoint_model(path: Path) -> Path:
    """A small untrained model that reads keypoints and head yaw (3 modes), saved at ``path``."""
    import torch

    from hstorch.models.hst import HumanSceneTransformer
    from hstorch.models.hst.config import PRESETS
    from hstorch.train.checkpoint import save_model_file

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0,
                                     features=["position", "keypoints", "head_yaw"])
    save_model_file(HumanSceneTransformer(cfg).eval(), path, extra={"dt": 0.4})
    return path


class TransformException(Exception):  # noqa: N818 - tf2_ros's name
    pass


class Buffer:
    """tf2_ros.Buffer: ``lookup_transform(target, source, time)`` is the pose of ``source`` in ``target``;
    here base_link in odom along ``robot``, for stamps up to ``Buffer.until``."""

    until = math.inf
    calls: list = []
    frames: dict = {}  # frame -> (rotation, origin) in odom at t (the fixture sets base_link's)

    def lookup_transform(self, target, source, time, timeout=None):  # noqa: ANN001, ANN201
        Buffer.calls.append((target, source, time))
        t = time - T0
        if target != "odom" or t > Buffer.until or source not in Buffer.frames:
            raise TransformException(f"no {source} -> {target} at {t:.2f}")
        rot, pos = Buffer.frames[source](t)
        q = quaternion(rot)
        return SimpleNamespace(transform=SimpleNamespace(
            translation=SimpleNamespace(x=pos[0], y=pos[1], z=pos[2]),
            rotation=SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3])))


class Node:
    """rclpy.node.Node: parameters from ``Node.overrides``, publishers that keep what they publish."""

    overrides: dict = {}

    def __init__(self, name: str) -> None:
        self.name, self.published, self.subscriptions, self.logged = name, [], [], []
        self.qos: dict[str, object] = {}  # each subscription's QoS, by topic
        self.topics: dict[str, list] = {}  # what each publisher published; ~/markers' is self.published

    def declare_parameter(self, name, default):  # noqa: ANN001, ANN201
        return SimpleNamespace(value=Node.overrides.get(name, default))

    def create_publisher(self, typ, topic, qos):  # noqa: ANN001, ANN201
        self.topics[topic] = self.published if topic == "~/markers" else []
        return SimpleNamespace(publish=self.topics[topic].append, topic=topic)

    def create_subscription(self, typ, topic, callback, qos):  # noqa: ANN001, ANN201
        self.subscriptions.append((typ, topic, callback))
        self.qos[topic] = qos

    def get_logger(self):  # noqa: ANN201
        return SimpleNamespace(info=lambda m, **k: self.logged.append(("info", m)),
                               warning=lambda m, **k: self.logged.append(("warning", m)))


class Time:
    """rclpy.time.Time as seconds: ``Time()`` (tf's latest) is 0, ``Time.from_msg(stamp)`` the stamp's."""

    def __new__(cls, seconds: float = 0.0) -> float:  # type: ignore[misc]
        return float(seconds)

    @staticmethod
    def from_msg(stamp) -> float:  # noqa: ANN001
        return stamp.sec + stamp.nanosec * 1e-9


def stand_ins() -> dict[str, types.ModuleType]:
    def module(name: str, **attrs) -> types.ModuleType:  # noqa: ANN003
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        return m

    return {
        "rclpy": module("rclpy", init=lambda: None, spin=lambda node: None, try_shutdown=lambda: None),
        "rclpy.node": module("rclpy.node", Node=Node),
        "rclpy.duration": module("rclpy.duration", Duration=lambda seconds: seconds),
        "rclpy.time": module("rclpy.time", Time=Time),
        "rclpy.qos": module("rclpy.qos", QoSProfile=lambda **kw: SimpleNamespace(**kw),
                            DurabilityPolicy=SimpleNamespace(TRANSIENT_LOCAL="transient_local")),
        "nav_msgs": module("nav_msgs"),
        "nav_msgs.msg": module("nav_msgs.msg", OccupancyGrid=type("OccupancyGrid", (), {}), Path=type("Path", (), {})),
        "std_msgs": module("std_msgs"),
        "std_msgs.msg": module("std_msgs.msg", Float32=lambda data: SimpleNamespace(data=data),
                               Float32MultiArray=lambda data: SimpleNamespace(data=data)),
        "people_msgs": module("people_msgs"),
        "people_msgs.msg": module("people_msgs.msg", People=type("People", (), {})),
        "sensor_msgs": module("sensor_msgs"),
        "sensor_msgs.msg": module("sensor_msgs.msg", **{n: type(n, (), {}) for n in ("Image", "CameraInfo")}),
        "tf2_ros": module("tf2_ros", Buffer=Buffer, TransformException=TransformException,
                          TransformListener=lambda buffer, node: None),
        "geometry_msgs": module("geometry_msgs"),
        "geometry_msgs.msg": module("geometry_msgs.msg", Point=TYPES.Point),
        "visualization_msgs": module("visualization_msgs"),
        "visualization_msgs.msg": module("visualization_msgs.msg", Marker=marker, MarkerArray=TYPES.MarkerArray),
    }


@pytest.fixture
def node_module(monkeypatch):  # noqa: ANN001, ANN201
    for name, mod in stand_ins().items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("ros2_node", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    Buffer.calls, Buffer.until = [], math.inf
    Buffer.frames = {"base_link": lambda t: (rot_z(robot(t)[2]), (*robot(t)[:2], 0.0))}
    return mod


def test_the_node_predicts_people_of_the_robots_frame_in_the_fixed_frame(node_module):
    """People published in base_link by a robot that drives and turns: the node looks up base_link in odom
    at each stamp and publishes the forecast a Predictor gives for the same people published in odom."""
    Node.overrides = {"fixed_frame": "odom", "people_topic": "/tracked", "modes": 2}
    node = node_module.HSTNode()
    ((typ, topic, callback),) = node.subscriptions
    assert (typ, topic) == (sys.modules["people_msgs.msg"].People, "/tracked")
    reference = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"), modes=2)
    ts = typestore(True)
    for k in range(8):
        t = 0.4 * k
        world = {i: walker(i, t) for i in range(3)}
        callback(people(ts, T0 + t, "base_link", in_base_link(robot(t), world)))
        reference.on_people(people(ts, T0 + t, "odom", world))
    assert len(node.published) == 8 and all(c[:2] == ("odom", "base_link") for c in Buffer.calls)
    np.testing.assert_allclose([c[2] - T0 for c in Buffer.calls], 0.4 * np.arange(8), atol=1e-6)
    last = node.published[-1]
    assert all(m.header.frame_id == "odom" for m in last.markers)
    spheres = {m.id: (m.pose.position.x, m.pose.position.y) for m in last.markers if m.type == SPHERE}
    want = reference.predictor.predict().most_likely[:, -1]
    np.testing.assert_allclose([spheres[a] for a in range(3)], want, atol=1e-4)
    assert sum(m.type == 4 for m in last.markers) == 3 * 2  # a line strip per drawn mode


def test_a_frame_it_cannot_place_or_a_bad_one_is_skipped_with_a_warning(node_module):
    Node.overrides = {"fixed_frame": "odom"}
    node = node_module.HSTNode()
    callback = node.subscriptions[0][2]
    ts = typestore(True)
    callback(people(ts, T0, "base_link", {1: (2.0, 0.0)}))
    Buffer.until = 0.2  # tf stops: the next frame cannot be put in odom
    callback(people(ts, T0 + 0.4, "base_link", {1: (2.4, 0.0)}))
    callback(people(ts, T0 - 0.1, "odom", {1: (1.9, 0.0)}))  # already in odom, but back in time
    warnings = [m for kind, m in node.logged if kind == "warning"]
    assert len(node.published) == 1 and len(warnings) == 2
    assert "no transform base_link -> odom" in warnings[0] and "frame skipped" in warnings[1]
    assert len(Buffer.calls) == 2  # a message already in the fixed frame needs no lookup


def test_the_node_poses_the_people_its_camera_sees_for_a_keypoint_model(node_module, tmp_path, monkeypatch):
    """With image_topic and a model that reads keypoints: CameraInfo and images (the scene of
    tests/test_pose_bag.py, its camera looked up in tf at each image's stamp) give the people in view
    keypoints (a stand-in for BlazePose); the shipped position-only model leaves the camera unused."""
    import test_pose_bag as scene

    import hstorch.pose.extract

    keypoint_model(tmp_path / "kp.safetensors")
    monkeypatch.setattr(hstorch.pose.extract, "PoseEstimator", scene.StandIn)
    Buffer.frames = {"base_link": lambda t: (rot_z(scene.robot(t)[2]), (*scene.robot(t)[:2], 0.0)),
                     "camera_color_optical_frame": scene.camera}
    Node.overrides = {"fixed_frame": "odom", "checkpoint": str(tmp_path / "kp.safetensors"),
                      "image_topic": "/camera/color/image_raw", "pose_hz": 5.0, "publish_people": True}
    node = node_module.HSTNode()
    subs = {topic: callback for _, topic, callback in node.subscriptions}
    assert set(subs) == {"/people", "/camera/color/camera_info", "/camera/color/image_raw"}
    ts = typestore(True)
    info = SimpleNamespace(k=scene.K.reshape(-1))
    subs["/camera/color/camera_info"](info)
    for k in range(40):  # people at 10 Hz in base_link; the camera at 10 Hz, posed at most 5 times a second
        t = 0.1 * k + 0.003
        subs["/people"](people(ts, T0 + t, "base_link", in_base_link(scene.robot(t), scene.people(t))))
        ti = t + 0.02
        img = scene.draw(ti)
        sec = math.floor(T0 + ti)
        stamp = SimpleNamespace(sec=sec, nanosec=round((T0 + ti - sec) * 1e9))
        subs["/camera/color/image_raw"](SimpleNamespace(
            header=SimpleNamespace(stamp=stamp, frame_id="camera_color_optical_frame"), height=img.shape[0],
            width=img.shape[1], encoding="rgb8", step=img.shape[1] * 3, data=img.reshape(-1)))
    assert len(node.published) == 40
    ids, _, kp, _ = node.bridge.predictor.history()
    assert kp is not None
    have = {track for a, track in enumerate(ids) if np.isfinite(kp[a, -1]).all()}
    assert have == {"1", "6"}  # in view; 2 hidden behind 1, 3 behind the robot, 4 beside, 5 too far
    cams = [c for c in Buffer.calls if c[1] == "camera_color_optical_frame"]
    assert 18 <= len(cams) <= 21  # 5 a second over 4 s
    # ~/people (publish_people): the people in odom, the posed ones with their skeleton where they stand
    people_arrays = node.topics["~/people"]
    assert len(people_arrays) == 40
    skeletons = 0
    for k, array in enumerate(people_arrays):
        world = scene.people(0.1 * k + 0.003)
        names = {m.id: m.text for m in array.markers if m.ns == "hst_ids"}
        bodies = {names[m.id]: (m.pose.position.x, m.pose.position.y) for m in array.markers if m.ns == "hst_people"}
        assert set(bodies) == {str(i) for i in world}
        np.testing.assert_allclose([bodies[str(i)] for i in world], list(world.values()), atol=1e-6)
        for m in array.markers:
            if m.ns == "hst_skeleton":
                assert names[m.id] in {"1", "6"}
                hips = np.array([(p.x, p.y) for p in m.points]).mean(0)
                assert np.hypot(*(hips - world[int(names[m.id])])) < 0.3  # its bones about where it stands
                skeletons += 1
    assert skeletons == 40  # two people on each of the 20 frames after a posed image
    # the shipped model reads positions only: the camera is left alone
    Node.overrides = {"fixed_frame": "odom", "image_topic": "/camera/color/image_raw"}
    plain = node_module.HSTNode()
    assert len(plain.subscriptions) == 1 and any("reads no keypoints" in m for _, m in plain.logged)
    assert set(plain.topics) == {"~/markers"}  # no ~/people unless asked for


def test_people_published_as_markers_take_their_markers_header(node_module):
    """A MarkerArray (a tracker that publishes its people for RViz) has no header of its own: the node
    looks up tf at its markers' stamp and frame, and forecasts them as the same people in odom."""
    Node.overrides = {"fixed_frame": "odom", "people_topic": "/tracked", "people_type":
                      "visualization_msgs/msg/MarkerArray", "marker_ns": "people"}
    node = node_module.HSTNode()
    callback = node.subscriptions[0][2]
    reference = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"))
    ts = typestore(True)
    for k in range(6):
        t = 0.4 * k
        world = {i: walker(i, t) for i in range(2)}
        array = SimpleNamespace(markers=[])
        for i, (x, y) in in_base_link(robot(t), world).items():
            m = marker()
            sec = math.floor(T0 + t)
            m.header.frame_id = "base_link"
            m.header.stamp = SimpleNamespace(sec=sec, nanosec=round((T0 + t - sec) * 1e9))
            m.ns, m.id = "people", i
            m.pose.position.x, m.pose.position.y = x, y
            array.markers.append(m)
        callback(array)
        reference.on_people(people(ts, T0 + t, "odom", {str(i): p for i, p in world.items()}))
    assert len(node.published) == 6 and all(c[:2] == ("odom", "base_link") for c in Buffer.calls)
    spheres = {m.id: (m.pose.position.x, m.pose.position.y) for m in node.published[-1].markers if m.type == SPHERE}
    np.testing.assert_allclose([spheres[a] for a in range(2)], reference.predictor.predict().most_likely[:, -1],
                               atol=1e-4)


def test_a_map_topic_gives_a_scene_model_its_walls_in_the_fixed_frame(node_module, tmp_path):
    """map_topic, a map server's latched OccupancyGrid in the map frame: the node subscribes with transient
    local durability; while tf has no map -> odom the map waits and the people are skipped (the model has no
    scene yet), then the next people message places it with tf's latest transform and the forecasts come;
    the shipped position-only model leaves the topic alone."""
    from test_ros_bridge import a_hall, occupancy_grid, scene_model

    from hstorch.deploy.ros import map_points

    Node.overrides = {"fixed_frame": "odom", "checkpoint": str(scene_model(tmp_path)), "map_topic": "/map"}
    node = node_module.HSTNode()
    subs = {topic: callback for _, topic, callback in node.subscriptions}
    assert set(subs) == {"/people", "/map"} and node.qos["/map"].durability == "transient_local"
    ts = typestore(True)
    msg = occupancy_grid(ts, "map", a_hall(), origin=(-3.0, 1.0, 0.0))
    subs["/map"](msg)
    subs["/people"](people(ts, T0, "odom", {1: (2.0, 0.0)}))
    warnings = [m for kind, m in node.logged if kind == "warning"]
    assert node.bridge.predictor.scene_points is None and not node.published
    assert any("no transform map -> odom yet, the map waits" in m for m in warnings)
    assert any("frame skipped" in m and "reads static scene points" in m for m in warnings)
    Buffer.frames["map"] = lambda t: (rot_z(0.5), (2.0, -1.0, 0.0))  # tf now has the map in odom
    for k in range(1, 4):
        subs["/people"](people(ts, T0 + 0.4 * k, "odom", {1: (2.0 + 0.4 * k, 0.0)}))
    assert len(node.published) == 3
    assert ("odom", "map", 0.0) in Buffer.calls  # the latest transform
    local = map_points(msg)
    c, s = math.cos(0.5), math.sin(0.5)
    np.testing.assert_allclose(node.bridge.predictor.scene_points, np.stack(
        [2.0 + c * local[:, 0] - s * local[:, 1], -1.0 + s * local[:, 0] + c * local[:, 1]], 1), atol=1e-6)
    assert any("scene points from the map (map)" in m for kind, m in node.logged if kind == "info")
    # localisation corrects map -> odom: the next people message moves the walls with it
    Buffer.frames["map"] = lambda t: (rot_z(0.6), (2.5, -1.0, 0.0))
    subs["/people"](people(ts, T0 + 1.6, "odom", {1: (3.6, 0.0)}))
    c, s = math.cos(0.6), math.sin(0.6)
    np.testing.assert_allclose(node.bridge.predictor.scene_points, np.stack(
        [2.5 + c * local[:, 0] - s * local[:, 1], -1.0 + s * local[:, 0] + c * local[:, 1]], 1), atol=1e-6)
    assert len(node.published) == 4
    Node.overrides = {"fixed_frame": "odom", "map_topic": "/map"}
    plain = node_module.HSTNode()
    assert len(plain.subscriptions) == 1 and any("reads no scene points" in m for _, m in plain.logged)


def test_a_plan_topic_gives_the_chance_of_a_collision_on_the_robots_path(node_module):
    """plan_topic: a planner's nav_msgs/Path in base_link, put in odom by tf at its stamp; at each forecast
    after it, ~/collision_risk and ~/collision_steps are what a bridge given the same path in odom says;
    a plan tf cannot place is not used, with a warning; a bad plan_speed stops the node at its start."""
    from test_ros_bridge import nav_path

    Node.overrides = {"fixed_frame": "odom", "plan_topic": "/plan", "plan_speed": 0.8, "collision_radius": 0.5}
    node = node_module.HSTNode()
    subs = {topic: callback for _, topic, callback in node.subscriptions}
    assert set(subs) == {"/people", "/plan"} and {"~/collision_risk", "~/collision_steps"} <= set(node.topics)
    reference = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"))
    ts = typestore(True)
    world_path = [(4.0, -1.0 + 0.5 * k) for k in range(10)]  # along x = 4 m, where the walkers cross
    x0, y0, yaw = robot(2.0)
    c, s = math.cos(yaw), math.sin(yaw)
    local = [(c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)) for x, y in world_path]
    for k in range(8):
        t = 0.4 * k
        world = {i: walker(i, t) for i in range(3)}
        if k == 5:  # the plan comes at 2.0 s, in base_link
            subs["/plan"](nav_path(ts, "base_link", local, t=T0 + 2.0))
            reference.on_plan(nav_path(ts, "odom", world_path, t=T0 + 2.0), speed=0.8)
        subs["/people"](people(ts, T0 + t, "odom", world))
        reference.forecast_markers(people(ts, T0 + t, "odom", world), TYPES)
        if k >= 5:
            want = reference.collision(0.5)
            assert node.topics["~/collision_risk"][-1].data == pytest.approx(want.worst, abs=1e-6)
            np.testing.assert_allclose(node.topics["~/collision_steps"][-1].data, want.anyone, atol=1e-6)
    assert len(node.topics["~/collision_risk"]) == 3 and node.topics["~/collision_risk"][-1].data > 0.01
    assert ("odom", "base_link", pytest.approx(T0 + 2.0)) in Buffer.calls
    Buffer.until = 2.5  # tf stops: a later plan in base_link cannot be placed, the last one stays
    subs["/plan"](nav_path(ts, "base_link", local[:3], t=T0 + 3.0))
    assert any("plan not used" in m for kind, m in node.logged if kind == "warning")
    assert len(node.bridge._plan[0]) == 10
    Node.overrides = {"plan_topic": "/plan", "plan_speed": -1.0}
    with pytest.raises(ValueError, match="plan_speed must be a positive number"):
        node_module.HSTNode()
