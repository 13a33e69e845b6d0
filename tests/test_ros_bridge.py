"""The Predictor behind ROS messages (hstorch.deploy.ros), on messages of the rosbags library and marker
classes shaped like rclpy's (no ROS on CI)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from test_rosbag import T0, typestore, walker  # noqa: E402

from hstorch import Predictor  # noqa: E402
from hstorch.deploy.ros import CYLINDER, DELETEALL, LINE_STRIP, SPHERE, MessageTypes, RosBridge, yaw_of  # noqa: E402


class Msg(SimpleNamespace):
    """A message class as rclpy's: every field has a default, nested messages included."""


def marker() -> Msg:
    return Msg(header=Msg(frame_id="", stamp=None), ns="", id=0, type=0, action=0,
               pose=Msg(position=Msg(x=0.0, y=0.0, z=0.0), orientation=Msg(x=0.0, y=0.0, z=0.0, w=0.0)),
               scale=Msg(x=0.0, y=0.0, z=0.0), color=Msg(r=0.0, g=0.0, b=0.0, a=0.0), points=[])


TYPES = MessageTypes(Marker=marker, MarkerArray=lambda: Msg(markers=None), Point=lambda: Msg(x=0.0, y=0.0, z=0.0))


def ros1_store(ts) -> bool:  # noqa: ANN001
    return any(name == "seq" for name, _ in ts.fielddefs["std_msgs/msg/Header"][1])


def stamped(ts, t: float, frame: str):  # noqa: ANN001, ANN201
    """A std_msgs/Header of rosbags at ``t`` seconds in ``frame``."""
    sec = math.floor(t)
    return ts.types["std_msgs/msg/Header"](**({"seq": 0} if ros1_store(ts) else {}), stamp=ts.types[
        "builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9)), frame_id=frame)


def people(ts, t: float, frame: str, positions: dict):  # noqa: ANN001, ANN201
    T = ts.types
    header = stamped(ts, t, frame)
    Point = T["geometry_msgs/msg/Point"]
    return T["people_msgs/msg/People"](header=header, people=[
        T["people_msgs/msg/Person"](name=str(i), position=Point(x=x, y=y, z=0.0), velocity=Point(x=0.0, y=0.0, z=0.0),
                                    reliability=1.0, tagnames=[], tags=[]) for i, (x, y) in positions.items()])


def test_people_messages_in_forecast_markers_out():
    """Three people walking, fed message by message at 2.5 Hz: the forecast has them all, and the markers
    are a DELETEALL, a line strip per drawn mode through its means and a sphere at the most likely end,
    in the messages' frame, with ids stable from one forecast to the next."""
    ts = typestore(True)
    bridge = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"), modes=3)
    for k in range(8):
        t = 0.4 * k
        assert bridge.on_people(people(ts, T0 + t, "odom", {i: walker(i, t) for i in range(3)})) == pytest.approx(
            T0 + t, abs=1e-6)
    forecast = bridge.predictor.predict()
    assert sorted(forecast.track_ids) == ["0", "1", "2"]  # the names, as published
    arr = bridge.markers(forecast, TYPES, stamp="now")
    kinds = [(m.type, m.action) for m in arr.markers]
    assert kinds[0][1] == DELETEALL and kinds.count((LINE_STRIP, 0)) == 9 and kinds.count((SPHERE, 0)) == 3
    assert all(m.header.frame_id == "odom" and m.header.stamp == "now" for m in arr.markers)
    lines = [m for m in arr.markers if m.type == LINE_STRIP]
    modes = forecast.likeliest_modes(3)
    for m in lines:
        a, j = divmod(m.id, 3)
        np.testing.assert_allclose([(p.x, p.y) for p in m.points], forecast.means[a, :, modes[j]], atol=1e-6)
        assert 0.25 <= m.color.a <= 1.0
    spheres = {m.id: (m.pose.position.x, m.pose.position.y) for m in arr.markers if m.type == SPHERE}
    np.testing.assert_allclose([spheres[a] for a in range(3)], forecast.most_likely[:, -1], atol=1e-6)
    again = bridge.markers(forecast, TYPES)
    assert [(m.ns, m.id) for m in again.markers] == [(m.ns, m.id) for m in arr.markers]
    # the most likely mode's 1-sigma ellipse at every third step (1.2, 2.4, 3.6, 4.8 s): the covariance
    # again from the disc
    best = int(np.argmax(forecast.weights))
    discs = {m.id: m for m in arr.markers if m.ns == "hst_uncertainty"}
    assert sorted(discs) == [a * 12 + step for a in range(3) for step in (2, 5, 8, 11)]
    assert all(m.type == CYLINDER for m in discs.values())
    for i, m in discs.items():
        a, step = divmod(i, 12)
        yaw = 2 * math.atan2(m.pose.orientation.z, m.pose.orientation.w)
        turn = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        cov = turn @ np.diag([(m.scale.x / 2) ** 2, (m.scale.y / 2) ** 2]) @ turn.T
        np.testing.assert_allclose(cov, forecast.covariances[a, step, best], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose([m.pose.position.x, m.pose.position.y], forecast.most_likely[a, step], atol=1e-9)
        assert m.scale.x >= m.scale.y > 0 and m.scale.z < 0.05
    every = bridge.markers(forecast, TYPES).markers
    assert len(every) == len(arr.markers)
    from hstorch.deploy.ros import forecast_marker_array

    steps = {m.id for m in forecast_marker_array(forecast, TYPES, "odom", ellipse_every=1).markers
             if m.ns == "hst_uncertainty"}
    assert steps == set(range(36))
    assert not [m for m in forecast_marker_array(forecast, TYPES, "odom", ellipse_every=0).markers
                if m.ns == "hst_uncertainty"]


def test_people_in_the_robot_frame_come_out_in_the_fixed_frame():
    """With the robot's pose (a tf lookup in a node) the people, published in base_link, are predicted in
    odom: the same forecast as for the same people published in odom."""
    ts = typestore(True)
    fixed, local = (RosBridge(Predictor.from_pretrained("eth_ucy-zara1")) for _ in range(2))
    for k in range(8):
        t = 0.4 * k
        pose = (0.3 * t, 0.1 * t, 0.2 * t)
        world = {i: walker(i, t) for i in range(2)}
        c, s = math.cos(pose[2]), math.sin(pose[2])
        seen = {i: (c * (x - pose[0]) + s * (y - pose[1]), -s * (x - pose[0]) + c * (y - pose[1]))
                for i, (x, y) in world.items()}
        fixed.on_people(people(ts, T0 + t, "odom", world))
        local.on_people(people(ts, T0 + t, "base_link", seen), robot_pose=pose, fixed_frame="odom")
    a, b = fixed.predictor.predict(), local.predictor.predict()
    np.testing.assert_allclose(b.means, a.means, atol=1e-4)
    assert local.frame_id == "odom"


def test_ros1_stamps_read_as_ros2_ones():
    """A live rospy message's stamp has ``secs`` and ``nsecs`` (ROS 2's and the bag reader's: ``sec`` and
    ``nanosec``): both give the same seconds, and a MarkerArray's header is its first marker's."""
    from hstorch.data.rosbag import _stamp

    ros1 = Msg(stamp=Msg(secs=12, nsecs=250_000_000), frame_id="odom")
    ros2 = Msg(stamp=Msg(sec=12, nanosec=250_000_000), frame_id="odom")
    assert _stamp(ros1) == _stamp(ros2) == 12.25 and _stamp(None) == 0.0
    m = marker()
    m.header, m.ns = ros1, "people"
    bridge = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"), marker_ns="people")
    assert bridge.header(Msg(markers=[m])) is ros1 and bridge.header(Msg(markers=[])) is None
    # a tracker's array led by a DELETEALL (its own stamp, no frame) and a label: the people's header
    clear, label, person = marker(), marker(), marker()
    clear.action, clear.header = DELETEALL, Msg(stamp=Msg(sec=12, nanosec=0), frame_id="")
    label.ns, label.header = "labels", Msg(stamp=Msg(sec=12, nanosec=0), frame_id="map")
    person.ns, person.header = "people", ros2
    array = Msg(markers=[clear, label, person])
    assert bridge.header(array) is ros2 and bridge.detections(array)[:2] == (12.25, "odom")
    plain = RosBridge(bridge.predictor)  # no marker_ns: the DELETEALL is still not the people's header
    assert plain.header(Msg(markers=[clear, person])) is ros2


def test_bad_messages_are_refused():
    ts = typestore(True)
    bridge = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"))
    with pytest.raises(ValueError, match="no list of people"):
        bridge.on_people(ts.types["std_msgs/msg/Header"](seq=0, stamp=ts.types["builtin_interfaces/msg/Time"](
            sec=1, nanosec=0), frame_id="odom"))
    with pytest.raises(ValueError, match="no header stamp"):
        bridge.on_people(people(ts, 0.0, "odom", {0: (0.0, 0.0)}))
    with pytest.raises(ValueError, match="at least 1"):
        RosBridge(bridge.predictor, modes=0)
    q = ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.35), w=math.cos(0.35))
    assert yaw_of(q) == pytest.approx(0.7)


def test_a_node_gives_a_scene_model_the_points_of_its_scene_points_file(tmp_path):
    """The nodes' scene_points parameter: a table with x and y (CSV or Parquet) or a .npy array reaches
    the Predictor of a model that reads static scene points; a bad file is refused, naming it."""
    import pandas as pd
    import torch

    from hstorch.deploy.ros import node_bridge
    from hstorch.models.hst import PRESETS, HumanSceneTransformer
    from hstorch.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity",
                                     scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    save_checkpoint(tmp_path / "ck", HumanSceneTransformer(cfg).eval(), {"dt": 0.4})
    walls = np.stack([np.linspace(-2.0, 8.0, 11), np.full(11, 3.0)], 1)
    table = pd.DataFrame({"x": walls[:, 0], "y": walls[:, 1], "kind": "wall"})
    table.to_csv(tmp_path / "walls.csv", index=False)
    table.to_parquet(tmp_path / "walls.parquet")
    np.save(tmp_path / "walls.npy", walls)
    params = {"checkpoint": str(tmp_path / "ck"), "pretrained": "", "marker_ns": "", "modes": 2, "fixed_frame": ""}
    for name in ("walls.csv", "walls.parquet", "walls.npy"):
        bridge = node_bridge({**params, "scene_points": str(tmp_path / name)})
        np.testing.assert_allclose(bridge.predictor.scene_points, walls)
    pd.DataFrame({"a": [0.0], "b": [1.0]}).to_csv(tmp_path / "ab.csv", index=False)
    table.assign(y=[3.0] * 4 + [np.nan] + [3.0] * 6).to_csv(tmp_path / "gap.csv", index=False)
    for name, match in (("ab.csv", "ab.csv: needs columns x and y.*has a, b"),
                        ("gap.csv", "gap.csv: scene_points row 4 is not finite")):
        with pytest.raises(ValueError, match=match):
            node_bridge({**params, "scene_points": str(tmp_path / name)})
    with pytest.raises(FileNotFoundError, match="nowhere.csv: no such file"):
        node_bridge({**params, "scene_points": str(tmp_path / "nowhere.csv")})
    with pytest.raises(ValueError, match="reads no scene points"):
        node_bridge({**params, "checkpoint": "", "pretrained": "eth_ucy-zara1",
                     "scene_points": str(tmp_path / "walls.csv")})


def occupancy_grid(ts, frame: str, cells: np.ndarray, resolution: float = 0.1,  # noqa: ANN001, ANN201
                   origin: tuple[float, float, float] = (0.0, 0.0, 0.0)):
    """A nav_msgs/OccupancyGrid of rosbags: ``cells`` [H, W] in percent (-1 unknown), row 0 the lowest y."""
    T = ts.types
    h, w = cells.shape
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=origin[0], y=origin[1], z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(origin[2] / 2),
                                                      w=math.cos(origin[2] / 2)))
    stamp = T["builtin_interfaces/msg/Time"](sec=int(T0), nanosec=0)
    return T["nav_msgs/msg/OccupancyGrid"](
        header=T["std_msgs/msg/Header"](**({"seq": 0} if ros1_store(ts) else {}), stamp=stamp, frame_id=frame),
        info=T["nav_msgs/msg/MapMetaData"](map_load_time=stamp, resolution=resolution, width=w, height=h, origin=pose),
        data=cells.astype(np.int8).reshape(-1))


def a_hall() -> np.ndarray:
    """[30, 80] cells of 0.1 m: a wall along y = 2.55 m (row 25), one at x = 7.05 m (column 70), unknown
    cells below them and a cell of 50% (below map_server's 65% threshold)."""
    cells = np.zeros((30, 80), np.int16)
    cells[25, :] = 100
    cells[:, 70] = 100
    cells[:5, :5] = -1
    cells[10, 10] = 50
    return cells


def scene_model(tmp_path):  # noqa: ANN001, ANN201
    """A small untrained model with a point-cloud scene encoder, saved as a checkpoint folder."""
    import torch

    from hstorch.models.hst import PRESETS, HumanSceneTransformer
    from hstorch.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity",
                                     scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    save_checkpoint(tmp_path / "ck", HumanSceneTransformer(cfg).eval(), {"dt": 0.4})
    return tmp_path / "ck"


@pytest.mark.parametrize("ros1", [True, False])
def test_a_map_message_becomes_the_scene_points_in_the_fixed_frame(tmp_path, ros1):
    """An OccupancyGrid's occupied cells (above 65%) become the predictor's scene points, a point per
    0.25 m square; with the map frame's pose in the fixed frame they are moved into it; a map in another
    frame without a pose, people in another frame than the map's, an empty map and a model that reads no
    points are refused."""
    from hstorch.data.maps import occupied_points
    from hstorch.deploy.ros import map_points

    ts = typestore(ros1)
    cells = a_hall()
    msg = occupancy_grid(ts, "map", cells, origin=(-3.0, 1.0, 0.0))
    want = occupied_points(cells > 65, np.float32(0.1), (-3.0, 1.0, 0.0), 0.25)
    np.testing.assert_allclose(map_points(msg), want, atol=1e-6)
    assert len(map_points(msg, spacing=0.0)) == 80 + 30 - 1  # every wall cell; not the unknown or the 50% ones
    assert len(map_points(msg, occupied=0.4, spacing=0.0)) == 80 + 30  # the 50% cell too
    turned = occupancy_grid(ts, "map", cells, origin=(-3.0, 1.0, 0.3))  # the origin's orientation: a yaw
    np.testing.assert_allclose(map_points(turned), occupied_points(cells > 65, np.float32(0.1), (-3.0, 1.0, 0.3)),
                               atol=1e-6)

    bridge = RosBridge(Predictor.from_checkpoint(scene_model(tmp_path)))
    assert bridge.on_map(msg) == len(want)
    np.testing.assert_allclose(bridge.predictor.scene_points, want, atol=1e-6)
    with pytest.raises(ValueError, match="people in 'odom', the map in 'map': set the node's fixed_frame"):
        bridge.on_people(people(ts, T0, "odom", {0: (0.0, 0.0)}))
    for k in range(4):  # people in the map's frame
        bridge.on_people(people(ts, T0 + 0.4 * k, "map", {i: walker(i, 0.4 * k) for i in range(2)}))
    assert np.isfinite(bridge.predictor.predict().means).all()

    fixed = RosBridge(bridge.predictor, frame_id="odom")
    with pytest.raises(ValueError, match="the map is in 'map', the people are predicted in 'odom'"):
        fixed.on_map(msg)
    pose = (2.0, -1.0, 0.5)  # the map frame in odom
    fixed.on_map(msg, pose=pose)
    c, s = math.cos(0.5), math.sin(0.5)
    np.testing.assert_allclose(fixed.predictor.scene_points,
                               np.stack([2.0 + c * want[:, 0] - s * want[:, 1], -1.0 + s * want[:, 0] + c * want[:, 1]],
                                        1), atol=1e-6)
    # tf's correction of the map frame: moved from 1 cm or 1 mrad, the points with it
    assert fixed.map_needs_tf and not bridge.map_needs_tf
    placed = fixed.predictor.scene_points
    assert not fixed.move_map((2.005, -1.0, 0.5 + 5e-4))  # under both: left where it was
    np.testing.assert_array_equal(fixed.predictor.scene_points, placed)
    assert fixed.move_map((2.0, -1.0, 0.5 + 2 * math.pi + 0.01))  # 10 mrad (a full turn is no turn)
    c, s = math.cos(0.51), math.sin(0.51)
    np.testing.assert_allclose(fixed.predictor.scene_points,
                               np.stack([2.0 + c * want[:, 0] - s * want[:, 1], -1.0 + s * want[:, 0] + c * want[:, 1]],
                                        1), atol=1e-6)
    assert fixed.move_map((2.0, -0.98, 0.51)) and not bridge.move_map((1.0, 1.0, 0.0))  # 2 cm; one placed as it came
    with pytest.raises(ValueError, match="has no cell occupied above 0.65"):
        fixed.on_map(occupancy_grid(ts, "map", np.zeros((4, 4), np.int16)), pose=pose)
    short = occupancy_grid(ts, "map", cells)
    short.data = short.data[:-3]
    with pytest.raises(ValueError, match="data holds 2397 cells, its info 80 x 30 = 2400"):
        fixed.on_map(short, pose=pose)
    with pytest.raises(ValueError, match="reads no scene points"):
        RosBridge(Predictor.from_pretrained("eth_ucy-zara1")).on_map(msg)


def test_a_node_needs_the_scene_points_a_scene_model_reads(tmp_path):
    """node_bridge: a scene model with neither scene_points nor map_topic is refused at start; a map's YAML
    is a scene_points file, read a point per map_spacing metres; scene_radius reaches the Predictor."""
    from PIL import Image

    from hstorch.deploy.ros import node_bridge

    params = {"checkpoint": str(scene_model(tmp_path)), "pretrained": "", "marker_ns": "", "modes": 2,
              "fixed_frame": ""}
    with pytest.raises(ValueError, match="give the node scene_points .* or map_topic"):
        node_bridge(params)
    bridge = node_bridge({**params, "map_topic": "/map", "scene_radius": 15.0})
    assert bridge.predictor.scene_points is None and bridge.predictor.scene_radius == 15.0
    default = node_bridge({**params, "map_topic": "/map", "scene_radius": 0.0})  # the model's own: none
    assert default.predictor.scene_radius is None
    img = np.full((20, 40), 254, np.uint8)
    img[0, :] = 0
    Image.fromarray(img, mode="L").save(tmp_path / "map.pgm")
    (tmp_path / "map.yaml").write_text("image: map.pgm\nresolution: 0.05\norigin: [-1.0, 0.0, 0.0]\n")
    for spacing, n in ((0.25, 8), (0.0, 40)):
        got = node_bridge({**params, "scene_points": str(tmp_path / "map.yaml"), "map_spacing": spacing})
        assert got.predictor.scene_points.shape == (n, 2)
        np.testing.assert_allclose(got.predictor.scene_points[:, 1], 0.975)  # the top row of pixels: y 0.95..1


def nav_path(ts, frame: str, xy: list, t: float = T0, stamps: list | None = None):  # noqa: ANN001, ANN201
    """A nav_msgs/Path of rosbags through ``xy``, its poses stamped ``stamps`` (0 without: a planner's
    path with no timing), the path itself stamped ``t``."""
    T = ts.types
    poses = [T["geometry_msgs/msg/PoseStamped"](header=stamped(ts, 0.0 if stamps is None else stamps[k], frame), pose=T[
        "geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                  orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
             for k, (x, y) in enumerate(xy)]
    return T["nav_msgs/msg/Path"](header=stamped(ts, t, frame), poses=poses)


@pytest.mark.parametrize("ros1", [True, False])
def test_a_plan_is_scored_against_every_forecast_as_the_predictor_scores_it(ros1):
    """A nav_msgs/Path: without stamps on its poses, the robot follows it at plan_speed from the path's
    stamp; with increasing stamps, at them; in another frame, put in the people's by the pose given; an
    empty path clears it."""
    ts = typestore(ros1)
    bridge = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"))
    assert bridge.collision(0.6) is None  # no forecast, no plan
    for k in range(8):  # a walker coming along x towards where the plan goes
        bridge.forecast_markers(people(ts, T0 + 0.4 * k, "odom", {1: (0.4 * k, 0.0), 2: (9.0, 9.0)}), TYPES)
    f = bridge.last_forecast
    assert bridge.collision(0.6) is None  # no plan yet
    xy = [(6.0, -2.0), (6.0, -1.0), (6.0, 0.0), (6.0, 1.0)]  # 1 m apart: at 0.5 m/s, 2 s each
    assert bridge.on_plan(nav_path(ts, "odom", xy, t=T0 + 2.8), speed=0.5) == 4
    risk = bridge.collision(0.6)
    want = f.collision_probability(np.array(xy), 0.6, times=T0 + 2.8 + np.array([0.0, 2.0, 4.0, 6.0]))
    np.testing.assert_allclose(risk.anyone, want.anyone, atol=1e-12)
    assert np.isfinite(risk.anyone).all() and risk.worst > 0.05  # the walker reaches x = 6 m as the robot does
    # timed poses: a trajectory, its own times
    stamps = [T0 + 3.0, T0 + 4.0, T0 + 5.0, T0 + 6.0]
    bridge.on_plan(nav_path(ts, "odom", xy, stamps=stamps))
    want = f.collision_probability(np.array(xy), 0.6, times=np.array(stamps))
    np.testing.assert_allclose(bridge.collision(0.6).anyone, want.anyone, atol=1e-12, equal_nan=True)
    assert np.isnan(bridge.collision(0.6).anyone[-1])  # 8 s ahead: past the trajectory's end
    # in the robot's frame, at (1, 2) turned a quarter: the same path in odom
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)
    inv = [(c * (x - 1.0) + s * (y - 2.0), -s * (x - 1.0) + c * (y - 2.0)) for x, y in xy]
    bridge.on_plan(nav_path(ts, "base_link", inv, t=T0 + 2.8), pose=(1.0, 2.0, math.pi / 2), speed=0.5)
    want = f.collision_probability(np.array(xy), 0.6, times=T0 + 2.8 + np.array([0.0, 2.0, 4.0, 6.0]))
    np.testing.assert_allclose(bridge.collision(0.6).anyone, want.anyone, atol=1e-9)
    with pytest.raises(ValueError, match="the plan is in 'base_link'"):
        bridge.on_plan(nav_path(ts, "base_link", inv))
    with pytest.raises(ValueError, match="plan_speed"):
        bridge.on_plan(nav_path(ts, "odom", xy), speed=0.0)
    assert bridge.on_plan(nav_path(ts, "odom", [])) == 0 and bridge.collision(0.6) is None
