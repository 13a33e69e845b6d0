"""ROS bags: tracked people read into the canonical form, put in a fixed frame through /tf."""

import math

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from bag_writer import T0, Bag, typestore  # noqa: E402
from rosbags.typesys import get_types_from_msg  # noqa: E402

from hstorch.data.rosbag import TF_REACH, is_rosbag, read_rosbag  # noqa: E402
from hstorch.data.schema import DataFormatError  # noqa: E402


def walker(i: int, t: float) -> tuple[float, float]:
    """Person i's true position in the world (odom) frame at time t."""
    return (-3.0 + i + 0.8 * t, 2.0 * i - 0.3 * t)


def robot_pose(t: float) -> tuple[float, float, float]:
    """The robot's x, y, yaw in odom: driving a curve."""
    return (0.5 * t, 0.1 * t * t, 0.3 * t)


LASER = (0.2, -0.1, 0.4, 0.5)  # x, y, z and yaw of the laser on the robot (/tf_static)


def in_frame(xy: tuple[float, float], pose: tuple[float, float, float]) -> tuple[float, float]:
    """A world point seen from a frame at ``pose`` (x, y, yaw)."""
    dx, dy = xy[0] - pose[0], xy[1] - pose[1]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (c * dx + s * dy, -s * dx + c * dy)




@pytest.mark.parametrize("ros1", [True, False])
def test_people_in_a_fixed_frame_read_as_tracks(tmp_path, ros1):
    """people_msgs/People in odom, stamped with jitter at 10 Hz: one row per person per message, ids as
    text, positions as published, the step 0.1 s; no /tf, so no robot path."""
    path = tmp_path / ("log.bag" if ros1 else "log")
    bag = Bag(path, ros1)
    rng = np.random.default_rng(0)
    for k in range(40):
        t = T0 + 0.1 * k + rng.uniform(-0.004, 0.004)
        bag.people("/people", t, "odom", [(i, walker(i, t - T0)) for i in range(3) if not (i == 2 and k < 10)])
    bag.close()
    assert is_rosbag(path)
    rec = read_rosbag(path)
    assert rec.dt == pytest.approx(0.1) and rec.meta["topic"] == "/people" and rec.meta["frame"] == "odom"
    assert "robot" not in rec.meta and rec.num_rows == 3 * 40 - 10
    t = rec.tracks.timestamp.to_numpy()
    want = np.array([walker(int(i), s - T0) for i, s in zip(rec.tracks.agent_id, t, strict=True)])
    np.testing.assert_allclose(rec.tracks[["x", "y"]].to_numpy(), want, atol=1e-6)
    assert set(rec.tracks.agent_id) == {0, 1, 2}  # names that are numbers read as numbers, as in a table


@pytest.mark.parametrize("ros1, mcap", [(True, False), (False, False), (False, True)])
def test_people_seen_by_a_moving_robot_land_in_odom_through_tf(tmp_path, ros1, mcap):
    """People published in the laser frame of a robot that drives and turns: /tf (odom -> base_link, 50 Hz)
    and /tf_static (base_link -> laser) put them back where they walk in odom, to a micrometre, and the
    robot's path becomes meta['robot']; detections outside the transforms' reach are left out. (Within 1e-4
    m: the transforms are interpolated linearly between the 50 Hz samples of a curve.)"""
    path = tmp_path / ("log.bag" if ros1 else "log")
    bag = Bag(path, ros1, mcap)
    bag.tf(T0, "base_link", "laser", LASER, static=True)
    for k in range(0, 201):  # 4 s of odometry at 50 Hz
        t = 0.02 * k
        bag.tf(T0 + t, "odom", "base_link", robot_pose(t))
    for k in range(50):  # 5 s of people at 10 Hz: the last second has no odometry
        t = 0.1 * k + 0.013
        pose = robot_pose(t)
        laser_pose = (pose[0] + math.cos(pose[2]) * LASER[0] - math.sin(pose[2]) * LASER[1],
                      pose[1] + math.sin(pose[2]) * LASER[0] + math.cos(pose[2]) * LASER[1], pose[2] + LASER[3])
        bag.people("/tracked", T0 + t, "laser", [(i, in_frame(walker(i, t), laser_pose)) for i in range(2)])
    bag.close()
    rec = read_rosbag(path)
    assert rec.meta["frame"] == "odom"
    t = rec.tracks.timestamp.to_numpy() - T0
    assert t.max() < 4.0 + TF_REACH + 1e-6 and t.max() > 4.0  # held up to TF_REACH past the last transform
    want = np.array([walker(int(i), s) for i, s in zip(rec.tracks.agent_id, t, strict=True)])
    held = t > 4.0  # past the odometry's end the robot's last pose is held: no longer exact
    np.testing.assert_allclose(rec.tracks[["x", "y"]].to_numpy()[~held], want[~held], atol=1e-4)
    robot = rec.meta["robot"]
    rt = np.asarray(robot["timestamp"]) - T0
    exact = rt <= 4.0
    np.testing.assert_allclose(np.asarray(robot["x"])[exact], [robot_pose(s)[0] for s in rt[exact]], atol=2e-4)
    np.testing.assert_allclose(np.asarray(robot["y"])[exact], [robot_pose(s)[1] for s in rt[exact]], atol=2e-4)
    # in the robot's own frame instead, as asked for: the people move with it
    own = read_rosbag(path, frame="base_link")
    assert own.meta["frame"] == "base_link"
    assert not np.allclose(own.tracks[["x", "y"]].to_numpy(), rec.tracks[["x", "y"]].to_numpy(), atol=0.1)


def test_errors_name_the_bag_and_what_to_pass(tmp_path):
    path = tmp_path / "two.bag"
    bag = Bag(path, True)
    for k in range(5):
        bag.people("/people", T0 + 0.1 * k, "odom", [(0, (0.1 * k, 0.0))])
        bag.people("/people_filtered", T0 + 0.1 * k, "odom", [(0, (0.1 * k, 0.0))])
    bag.close()
    with pytest.raises(DataFormatError, match=r"two\.bag.*several topics hold people: /people .*--topic"):
        read_rosbag(path)
    assert read_rosbag(path, topic="/people_filtered").num_rows == 5
    with pytest.raises(DataFormatError, match="no topic /persons in the bag; its topics: /people, /people_filtered"):
        read_rosbag(path, topic="/persons")
    with pytest.raises(DataFormatError, match="--frame map: not a frame of the bag's /tf"):
        read_rosbag(path, topic="/people", frame="map")
    with pytest.raises(DataFormatError, match="not a ROS bag"):
        read_rosbag(tmp_path / "log.csv")
    for people, match in (([(0, (0.0, 0.0)), ("", (1.0, 0.0))], r"/people, message 2 .*has no id"),
                          ([(0, (0.0, 0.0)), (0, (1.0, 0.0))], r"message 2: person '0' twice at 1700000000.200 s")):
        path = tmp_path / "bad.bag"
        bag = Bag(path, True)
        for k in range(4):
            bag.people("/people", T0 + 0.1 * k, "odom", people if k == 2 else people[:1])
        bag.close()
        with pytest.raises(DataFormatError, match=match):
            read_rosbag(path)
        path.unlink()


def test_markers_of_several_namespaces_need_one_named(tmp_path, capsys):
    """A tracker's MarkerArray with a sphere and a text label per person: the namespaces are named in the
    error and by hst data info (with the frame of the markers, the array having no header), and
    --marker-ns picks the one; deletions are skipped."""
    from hstorch.cli import main

    path = tmp_path / "markers"
    bag = Bag(path, False)
    ts = bag.ts
    M, MA = ts.types["visualization_msgs/msg/Marker"], ts.types["visualization_msgs/msg/MarkerArray"]
    Pose, Point, Q = (ts.types[f"geometry_msgs/msg/{n}"] for n in ("Pose", "Point", "Quaternion"))
    V, C = ts.types["geometry_msgs/msg/Vector3"], ts.types["std_msgs/msg/ColorRGBA"]
    Dur = ts.types["builtin_interfaces/msg/Duration"]

    Image, Mesh = ts.types["sensor_msgs/msg/CompressedImage"], ts.types["visualization_msgs/msg/MeshFile"]
    nothing = np.zeros(0, np.uint8)

    def marker(ns: str, i: int, x: float, t: float, action: int = 0):  # noqa: ANN202
        return M(header=bag.header(t, "odom"), ns=ns, id=i, type=2, action=action,
                 pose=Pose(position=Point(x=x, y=float(i), z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)),
                 scale=V(x=1.0, y=1.0, z=1.0), color=C(r=1.0, g=0.0, b=0.0, a=1.0), lifetime=Dur(sec=0, nanosec=0),
                 frame_locked=False, points=[], colors=[], texture_resource="",
                 texture=Image(header=bag.header(t, ""), format="", data=nothing), uv_coordinates=[], text="",
                 mesh_resource="", mesh_file=Mesh(filename="", data=nothing), mesh_use_embedded_materials=False)

    for k in range(6):
        t = T0 + 0.2 * k
        ms = [marker(ns, i, 0.2 * k + i, t) for i in range(2) for ns in ("people", "labels")]
        ms.append(marker("people", 7, 0.0, t, action=2))  # a deletion
        bag.write("/viz", "visualization_msgs/msg/MarkerArray", MA(markers=ms), t)
    bag.close()
    with pytest.raises(DataFormatError,
                       match=r"namespaces 'labels' \(12 markers\), 'people' \(12 markers\).*--marker-ns"):
        read_rosbag(path)
    rec = read_rosbag(path, marker_ns="people")
    assert rec.num_rows == 12 and sorted(set(rec.tracks.agent_id)) == [0, 1]
    np.testing.assert_allclose(rec.tracks.y, rec.tracks.agent_id.astype(float))
    assert main(["data", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "in odom (markers of 2 namespaces: labels, people; --marker-ns NS)" in out
    assert f"hst data convert {path} --marker-ns people --out DIR" in out


def test_convert_writes_parquet_with_the_robot_path(tmp_path, capsys):
    from hstorch.cli import main
    from hstorch.data.schema import Recording

    path = tmp_path / "drive.bag"
    bag = Bag(path, True)
    for k in range(60):
        t = 0.1 * k + 0.002 * (k % 3)
        bag.tf(T0 + t, "odom", "base_link", robot_pose(t))
        bag.people("/people", T0 + t, "base_link", [(i, in_frame(walker(i, t), robot_pose(t))) for i in range(2)])
    bag.close()
    assert main(["data", "convert", str(path), "--out", str(tmp_path / "out")]) == 0
    said = capsys.readouterr().out
    assert "drive.parquet" in said and "dt=0.1 s" in said
    rec = Recording.from_parquet(tmp_path / "out" / "drive.parquet")
    assert rec.on_grid() and rec.dt == pytest.approx(0.1) and rec.meta["frame"] == "odom"
    assert len(rec.meta["robot"]["x"]) == 60
    truth = pd.DataFrame([walker(int(i), s - T0) for i, s in zip(rec.tracks.agent_id, rec.tracks.timestamp,
                                                                 strict=True)], columns=["x", "y"])
    np.testing.assert_allclose(rec.tracks[["x", "y"]].to_numpy(), truth.to_numpy(), atol=1e-3)  # resampled


def test_without_the_ros_extra_convert_names_it(tmp_path, monkeypatch):
    from hstorch.cli import main
    from hstorch.data import rosbag

    path = tmp_path / "log.bag"
    bag = Bag(path, True)
    bag.people("/people", T0, "odom", [(0, (0.0, 0.0))])
    bag.close()

    def missing():  # noqa: ANN202
        raise ImportError("reading ROS bags needs the ros extra: pip install 'hstorch[ros]'")

    monkeypatch.setattr(rosbag, "_any_reader", missing)
    with pytest.raises(SystemExit, match=r"log\.bag: reading ROS bags needs the ros extra"):
        main(["data", "convert", str(path), "--out", str(tmp_path / "out")])


def test_folders_of_bags_are_recordings(tmp_path):
    """A folder holding a ROS 1 bag and a ROS 2 bag folder stands for both (the ROS 2 bag's own files are
    not taken for recordings), so --files and --train-files take folders of bags."""
    from hstorch.data.readers import read_recording, recording_files

    (tmp_path / "logs").mkdir()
    for name, ros1 in (("a.bag", True), ("b", False)):
        bag = Bag(tmp_path / "logs" / name, ros1)
        for k in range(5):
            bag.people("/people", T0 + 0.1 * k, "odom", [(0, (0.1 * k, 0.0))])
        bag.close()
    files = recording_files([tmp_path / "logs"])
    assert [f.name for f in files] == ["a.bag", "b"]
    assert [read_recording(f).num_rows for f in files] == [5, 5]


def test_spencer_tracks_skip_the_occluded(tmp_path):
    """spencer_tracking_msgs/TrackedPersons: ids are uint64 track ids, positions under pose.pose.position,
    and a track the tracker marks occluded (its own extrapolation) is not read as an observation."""
    ts = typestore(True)
    ts.register({**get_types_from_msg("uint64 track_id\nbool is_occluded\nbool is_matched\nuint64 detection_id\n"
                                      "duration age\ngeometry_msgs/PoseWithCovariance pose\n"
                                      "geometry_msgs/TwistWithCovariance twist",
                                      "spencer_tracking_msgs/msg/TrackedPerson"),
                 **get_types_from_msg("std_msgs/Header header\nspencer_tracking_msgs/TrackedPerson[] tracks",
                                      "spencer_tracking_msgs/msg/TrackedPersons")})
    path = tmp_path / "spencer.bag"
    bag = Bag(path, True)
    bag.ts = ts
    T = ts.types
    Pose, Point, Q = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    V, Twist = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Twist"]
    cov = np.zeros(36)
    for k in range(10):
        tracks = [T["spencer_tracking_msgs/msg/TrackedPerson"](
            track_id=i, is_occluded=(i == 12 and 3 <= k < 6), is_matched=True, detection_id=0,
            age=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=Pose(position=Point(x=0.1 * k, y=float(i), z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)),
                covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=Twist(linear=V(x=0.0, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)), covariance=cov))
            for i in (5, 12)]
        msg = T["spencer_tracking_msgs/msg/TrackedPersons"](header=bag.header(T0 + 0.1 * k, "odom"), tracks=tracks)
        bag.write("/spencer/perception/tracked_persons", "spencer_tracking_msgs/msg/TrackedPersons", msg, T0 + 0.1 * k)
    bag.close()
    rec = read_rosbag(path)
    counts = rec.tracks.agent_id.value_counts()
    assert counts[5] == 10 and counts[12] == 7
    np.testing.assert_allclose(rec.tracks.y, rec.tracks.agent_id.astype(float))


def test_people_in_the_robot_frame_without_tf_are_read_with_a_warning(tmp_path, caplog):
    path = tmp_path / "nolocal.bag"
    bag = Bag(path, True)
    for k in range(5):
        bag.people("/people", T0 + 0.1 * k, "base_link", [(0, (1.0, 0.0))])
    bag.close()
    with caplog.at_level("WARNING", logger="hstorch"):
        rec = read_rosbag(path)
    assert rec.meta["frame"] == "base_link" and "carry the robot's own motion" in caplog.text


def test_info_lists_topics_people_and_the_tf_tree(tmp_path, capsys):
    from hstorch.cli import main

    path = tmp_path / "drive.bag"
    bag = Bag(path, True)
    bag.tf(T0, "base_link", "laser", LASER, static=True)
    for k in range(20):
        t = 0.1 * k
        bag.tf(T0 + t, "odom", "base_link", robot_pose(t))
        bag.people("/people", T0 + t, "laser", [(i, (1.0 + i, 0.0)) for i in range(3)])
    bag.close()
    assert main(["data", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/people" in out and "people_msgs/msg/People  people: 3.0 a message, in laser" in out
    assert "odom -> base_link (moving, 10.0 Hz)" in out and "base_link -> laser (static)" in out
    assert f"hst data convert {path} --out DIR" in out and "--map-topic" not in out
    mapped = tmp_path / "mapped.bag"
    map_bag(mapped, True)
    assert main(["data", "info", str(mapped)]) == 0
    assert "map: add --map-topic /map to convert" in capsys.readouterr().out
    assert main(["data", "info", str(path), "--read"]) == 0
    out = capsys.readouterr().out
    assert "60 rows, 3 agents" in out and "in frame odom" in out and "the robot's path: 20 positions" in out


@pytest.mark.parametrize("ros1", [True, False])
def test_a_recording_written_as_a_bag_reads_back(tmp_path, ros1):
    """The synthetic crowd as a robot logs it (people in base_link, /tf from its path): read_rosbag gives
    back its positions and the robot's path."""
    from hstorch.data.crowd import CrowdConfig, make_crowd_recording
    from hstorch.data.rosbag import write_rosbag

    rec = make_crowd_recording(3, CrowdConfig(duration_s=20.0), name="c")
    path = write_rosbag(rec, tmp_path / ("c.bag" if ros1 else "c"), ros1=ros1)
    back = read_rosbag(path)
    assert back.meta["frame"] == "odom" and back.num_rows == int(rec.tracks[["x", "y"]].notna().all(axis=1).sum())
    a = rec.tracks.dropna(subset=["x", "y"]).sort_values(["timestamp", "agent_id"]).reset_index(drop=True)
    b = back.tracks.sort_values(["timestamp", "agent_id"]).reset_index(drop=True)
    np.testing.assert_allclose(b.timestamp, a.timestamp, atol=1e-9)
    np.testing.assert_array_equal(b.agent_id.astype(str), a.agent_id.astype(str))
    np.testing.assert_allclose(b[["x", "y"]].to_numpy(), a[["x", "y"]].to_numpy(), atol=1e-6)
    robot = back.meta["robot"]
    want = np.stack([np.interp(robot["timestamp"], rec.meta["robot"]["timestamp"], rec.meta["robot"][c])
                     for c in ("x", "y")], -1)
    np.testing.assert_allclose(np.stack([robot["x"], robot["y"]], -1), want, atol=1e-6)
    with pytest.raises(FileExistsError):
        write_rosbag(rec, path)
    # the hall's walls as a map server's OccupancyGrid on /map: read back as walls where they were
    assert "scene_points" not in back.meta
    walls = rec.scene_points()
    got = read_rosbag(path, map_topic="/map", map_spacing=0.0).scene_points()  # every occupied cell's centre
    near = np.linalg.norm(got[:, None] - walls[None], axis=-1)  # [cells, walls]
    assert near.min(1).max() < 0.05 * 2**0.5 / 2 + 1e-6  # each occupied cell holds a wall point
    lo = np.floor((walls.min(0) - 1.0) / 0.05) * 0.05  # the grid's corner: a metre out from the walls
    assert len(got) == len(np.unique(np.floor((walls - lo) / 0.05).astype(int), axis=0))  # a cell per wall cell
    spaced = read_rosbag(path, map_topic="/map").scene_points()  # a point per 0.25 m square, as the walls had
    assert 0.8 * len(walls) < len(spaced) < 1.3 * len(walls)
    assert np.linalg.norm(spaced[:, None] - walls[None], axis=-1).min(1).max() < 0.25
    bare = write_rosbag(rec, tmp_path / ("b.bag" if ros1 else "b"), ros1=ros1, map_topic=None)
    with pytest.raises(DataFormatError, match="no such topic"):
        read_rosbag(bare, map_topic="/map")


def test_synth_writes_bags_too(tmp_path, capsys):
    from hstorch.cli import main

    assert main(["data", "synth", "--out", str(tmp_path / "crowd"), "--minutes", "0.2", "--train", "1", "--val", "0",
                 "--test", "0", "--rosbag", str(tmp_path / "bags")]) == 0
    assert "as ROS 1 bags" in capsys.readouterr().out
    bag = tmp_path / "bags" / "train" / "train-00.bag"
    assert read_rosbag(bag).meta["frame"] == "odom"
    assert len(read_rosbag(bag, map_topic="/map").scene_points()) > 100  # the hall's walls on /map


def test_a_robot_frame_in_another_tree_leaves_the_people_as_they_are(tmp_path, caplog):
    """People in map, /tf only odom -> base_link (no map -> odom): the people are read in map, the robot's
    path is left out with a warning; named with --robot-frame, it is an error."""
    path = tmp_path / "map.bag"
    bag = Bag(path, True)
    for k in range(5):
        bag.tf(T0 + 0.1 * k, "odom", "base_link", robot_pose(0.1 * k))
        bag.people("/people", T0 + 0.1 * k, "map", [(0, (0.1 * k, 0.0))])
    bag.close()
    with caplog.at_level("WARNING", logger="hstorch"):
        rec = read_rosbag(path)
    assert rec.meta["frame"] == "map" and "robot" not in rec.meta and "robot's path is not kept" in caplog.text
    with pytest.raises(DataFormatError, match="the robot's frame: no transform from 'base_link' to 'map'"):
        read_rosbag(path, robot_frame="base_link")


def test_old_ros1_tf_messages_are_read_too(tmp_path):
    """A ROS 1 bag whose /tf is the older tf/tfMessage, not tf2_msgs/TFMessage."""
    path = tmp_path / "old.bag"
    bag = Bag(path, True)
    bag.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf/msg/tfMessage"))
    bag.tf_type = "tf/msg/tfMessage"
    for k in range(5):
        t = 0.1 * k
        bag.tf(T0 + t, "odom", "base_link", robot_pose(t))
        bag.people("/people", T0 + t, "base_link", [(0, in_frame(walker(0, t), robot_pose(t)))])
    bag.close()
    rec = read_rosbag(path)
    assert rec.meta["frame"] == "odom" and len(rec.meta["robot"]["x"]) == 5
    want = [walker(0, s - T0) for s in rec.tracks.timestamp]
    np.testing.assert_allclose(rec.tracks[["x", "y"]].to_numpy(), want, atol=1e-6)


def map_bag(path, ros1: bool, moving: bool = False) -> tuple[np.ndarray, tuple[float, float, float]]:
    """People in base_link of a robot driving in odom, odom's pose in map on /tf_static (or, ``moving``,
    drifting on /tf as localisation corrects it), and two maps on /map in map: an early one and the
    last, fuller one. Returns the last map's cells and the pose of odom in map (at the start)."""
    odom_in_map = (2.0, -1.0, 0.3)
    early, last = np.zeros((40, 60), np.int16), np.zeros((40, 60), np.int16)
    early[30, :20] = 100
    last[30, :] = 100  # a wall along y = 3.05 m of the map's grid
    last[:, 50] = 100
    last[:4, :4] = -1
    bag = Bag(path, ros1)
    for k in range(40):
        t = 0.1 * k
        if moving:
            bag.tf(T0 + t, "map", "odom", (odom_in_map[0] + 0.05 * t, odom_in_map[1], odom_in_map[2]))
        elif k == 0:
            bag.tf(T0, "map", "odom", odom_in_map, static=True)
        bag.tf(T0 + t, "odom", "base_link", robot_pose(t))
        bag.people("/people", T0 + t, "base_link", [(i, in_frame(walker(i, t), robot_pose(t))) for i in range(2)])
        if k in (3, 30):
            bag.occupancy("/map", T0 + t, "map", early if k == 3 else last, 0.1, (-1.0, 0.5, 0.2))
    bag.close()
    return last, odom_in_map


@pytest.mark.parametrize("ros1", [True, False])
def test_a_bags_map_becomes_the_recordings_scene_points_in_its_frame(tmp_path, ros1):
    """read_rosbag(map_topic=): the last map's occupied cells, a point per 0.25 m square, in the recording's
    frame: as they are in the map's frame, and moved through /tf into odom."""
    from hstorch.data.maps import occupied_points

    path = tmp_path / ("log.bag" if ros1 else "log")
    cells, (ox, oy, oyaw) = map_bag(path, ros1)
    in_map = occupied_points(cells > 65, 0.1, (-1.0, 0.5, 0.2), 0.25)
    rec = read_rosbag(path, frame="map", map_topic="/map")
    assert rec.meta["frame"] == "map" and rec.meta["map_topic"] == "/map"
    np.testing.assert_allclose(rec.scene_points(), in_map, atol=1e-5)
    odom = read_rosbag(path, frame="odom", map_topic="/map")
    c, s = math.cos(oyaw), math.sin(oyaw)  # map -> odom: the inverse of odom's pose in map
    d = in_map - [ox, oy]
    np.testing.assert_allclose(odom.scene_points(), np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]],
                                                             1), atol=1e-5)
    assert "scene_points" not in read_rosbag(path, frame="odom").meta  # only when asked for
    sparse = read_rosbag(path, frame="map", map_topic="/map", map_spacing=1.0, map_occupied=0.99)
    assert 0 < len(sparse.scene_points()) < len(in_map)


def test_a_bags_map_errors_name_the_topic_and_the_fix(tmp_path, caplog):
    path = tmp_path / "log.bag"
    map_bag(path, True, moving=True)
    with pytest.raises(DataFormatError, match=r"--map-topic /grid: no such topic in the bag \(its OccupancyGrid "
                                              r"topics: /map\)"):
        read_rosbag(path, map_topic="/grid")
    with pytest.raises(DataFormatError, match="--map-topic /people: a people_msgs/msg/People, not a nav_msgs"):
        read_rosbag(path, map_topic="/people")
    with pytest.raises(DataFormatError, match="no cell occupied above 1.5"):
        read_rosbag(path, map_topic="/map", map_occupied=1.5)
    with caplog.at_level("WARNING"):  # the map's frame drifts in odom: put there as at the middle, with a warning
        read_rosbag(path, frame="odom", map_topic="/map")
    assert "moves in odom during the recording" in caplog.text and "--frame map" in caplog.text
    lost = tmp_path / "lost.bag"
    bag = Bag(lost, True)
    for k in range(20):
        bag.people("/people", T0 + 0.1 * k, "odom", [(0, walker(0, 0.1 * k))])
    bag.occupancy("/map", T0, "world", np.full((4, 4), 100), 0.5, (0.0, 0.0, 0.0))
    bag.close()
    with pytest.raises(DataFormatError, match=r"in frame 'world', which the bag's /tf does not know; cannot put it "
                                              r"in 'odom' \(convert the people into the map's frame"):
        read_rosbag(lost, map_topic="/map")


def test_convert_takes_the_bags_map(tmp_path, capsys):
    from hstorch.cli import main
    from hstorch.data.schema import Recording

    path = tmp_path / "drive.bag"
    map_bag(path, True)
    assert main(["data", "convert", str(path), "--out", str(tmp_path / "out"), "--frame", "map", "--map-topic",
                 "/map"]) == 0
    assert "scene points from the bag's /map" in capsys.readouterr().out
    assert main(["data", "info", str(tmp_path / "out" / "drive.parquet")]) == 0
    assert "static scene points: " in (said := capsys.readouterr().out) and "(the bag's map on /map)" in said
    rec = Recording.from_parquet(tmp_path / "out" / "drive.parquet")  # resampled onto its grid, the map kept
    np.testing.assert_allclose(rec.scene_points(), read_rosbag(path, frame="map", map_topic="/map").scene_points())
    pd.DataFrame({"x": [0.0, 1.0], "y": [3.0, 3.0]}).to_csv(tmp_path / "walls.csv", index=False)
    assert main(["data", "convert", str(tmp_path / "out" / "drive.parquet"), "--out", str(tmp_path / "again"),
                 "--scene-points", str(tmp_path / "walls.csv")]) == 0  # a file's points in place of the map's
    again = Recording.from_parquet(tmp_path / "again" / "drive.parquet")
    assert len(again.scene_points()) == 2 and "map_topic" not in again.meta
    capsys.readouterr()
    with pytest.raises(SystemExit, match="--map-topic .* or --scene-points FILE, not both"):
        main(["data", "convert", str(path), "--out", str(tmp_path / "x"), "--map-topic", "/map", "--scene-points",
              str(tmp_path / "walls.csv")])
    table = tmp_path / "t.csv"
    pd.DataFrame({"timestamp": [0.0, 0.1], "agent_id": [1, 1], "x": [0.0, 0.1], "y": [0.0, 0.0]}).to_csv(table)
    with pytest.raises(SystemExit, match="--map-topic reads a ROS bag's map; .*t.csv is no bag"):
        main(["data", "convert", str(table), "--out", str(tmp_path / "y"), "--map-topic", "/map"])


def test_replay_takes_the_bags_map(tmp_path, capsys):
    """hst replay --recording BAG --map-topic /map: a model that reads scene points gets the bag's map, as
    replay() of the recording read with that map; refused with --scene-points or for a file that is no bag."""
    from test_ros_bridge import scene_model

    from hstorch import Predictor
    from hstorch.cli import main
    from hstorch.deploy.replay import replay

    path = tmp_path / "drive.bag"
    map_bag(path, True)
    ck = scene_model(tmp_path)
    assert main(["replay", "--recording", str(path), "--checkpoint", str(ck), "--map-topic", "/map", "--out",
                 str(tmp_path / "r"), "--gif-frames", "0"]) == 0
    assert "scene points from the bag's /map" in capsys.readouterr().out
    rec = read_rosbag(path, map_topic="/map")
    by_hand = replay(rec, Predictor(ck), tmp_path / "r2", gif_frames=0, progress=False)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "r" / "predictions.parquet"),
                                  pd.read_parquet(by_hand.predictions))
    with pytest.raises(ValueError, match="--map-topic TOPIC for a bag's map"):  # without it: what to pass
        replay(read_rosbag(path), Predictor(ck), tmp_path / "r3", gif_frames=0, progress=False)
    with pytest.raises(SystemExit, match="in place of --scene-points: pass one of them"):
        main(["replay", "--recording", str(path), "--checkpoint", str(ck), "--map-topic", "/map", "--scene-points",
              str(tmp_path / "w.csv"), "--out", str(tmp_path / "r4")])
    table = tmp_path / "t.csv"
    pd.DataFrame({"timestamp": [0.0, 0.4], "agent_id": [1, 1], "x": [0.0, 0.1], "y": [0.0, 0.0]}).to_csv(table)
    with pytest.raises(SystemExit, match="t.csv is no bag"):
        main(["replay", "--recording", str(table), "--checkpoint", str(ck), "--map-topic", "/map", "--out",
              str(tmp_path / "r5")])
