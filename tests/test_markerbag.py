"""`hst replay --bag`: the forecasts and the tracked people as MarkerArrays in a ROS 2 (MCAP) or ROS 1 bag,
read back here with rosbags (tests/test_ros1_bag.py reads one with ROS 1's own rosbag, and
tests/test_ros2_live.py deserializes one with rclpy)."""

import json

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from hstorch import Predictor  # noqa: E402
from hstorch.data.schema import Recording  # noqa: E402
from hstorch.data.synthetic import make_demo_recording  # noqa: E402
from hstorch.deploy.replay import replay  # noqa: E402


def read_bag(path, ros1: bool) -> dict[str, list[tuple[int, object]]]:
    """``{topic: [(log time ns, message), ...]}`` of a bag, deserialized with rosbags."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, list] = {}
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=store) as r:
        for conn, t, raw in r.messages():
            assert conn.msgtype == "visualization_msgs/msg/MarkerArray"
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
    return out


def stamp(m) -> float:  # noqa: ANN001
    return m.header.stamp.sec + m.header.stamp.nanosec * 1e-9


def flat(array) -> list[list]:  # noqa: ANN001
    """A MarkerArray's markers as plain lists (rosbags', rclpy's or, as tests/test_ros1_bag.py builds them,
    rospy's): ns, id, type, action, frame, stamp (ns), position, scale, alpha, points, text."""
    def ns(t) -> int:  # noqa: ANN001
        return t.sec * 10**9 + t.nanosec if hasattr(t, "sec") else t.secs * 10**9 + t.nsecs

    return [[m.ns, m.id, m.type, m.action, m.header.frame_id, ns(m.header.stamp),
             [m.pose.position.x, m.pose.position.y, m.pose.position.z], [m.scale.x, m.scale.y, m.scale.z],
             m.color.a, [[q.x, q.y] for q in m.points], m.text] for m in array.markers]


def replay_bag(path, ros1: bool):  # noqa: ANN001, ANN201
    """A replay of a small demo recording with a bag (a prediction every second frame, 2 modes drawn)."""
    rec = make_demo_recording(num_agents=4, num_steps=14, seed=1)
    res = replay(rec, Predictor.from_pretrained("eth_ucy-zara1"), path, every=2, gif_frames=0,
                 progress=False, bag="ros1" if ros1 else "ros2", modes=2)
    return rec, res


@pytest.mark.parametrize("ros1", [False, True])
def test_the_bag_holds_every_forecast_and_the_people_at_every_frame(tmp_path, ros1):
    """Forecasts every second frame on /hst/forecast, the people at every frame on /hst/people, each at its
    frame's time: the forecast markers draw predictions.parquet (the likeliest modes' means, the most
    likely end), the people markers stand where the recording has each one seen at that frame."""
    rec, res = replay_bag(tmp_path / "r", ros1)
    assert res.bag == tmp_path / "r" / ("markers.bag" if ros1 else "markers")
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == sorted(
        ["predictions.parquet", "summary.json", res.bag.name])  # nothing half-written left beside
    bag = read_bag(res.bag, ros1)
    frames = np.sort(rec.tracks["timestamp"].unique())
    assert sorted(bag) == ["/hst/forecast", "/hst/people"]
    assert not [m for _, a in bag["/hst/people"] for m in a.markers if m.ns == "hst_robot"]  # no path, no robot
    assert [t for t, _ in bag["/hst/people"]] == [round(t * 1e9) for t in frames]
    assert [t for t, _ in bag["/hst/forecast"]] == [round(t * 1e9) for t in frames[::2]]
    table = pd.read_parquet(res.predictions)
    for t, array in bag["/hst/forecast"]:
        markers = array.markers
        assert markers[0].action == 3 and {m.header.frame_id for m in markers} == {"map"}
        assert all(abs(stamp(m) - t * 1e-9) < 1e-6 for m in markers)
        rows = table[np.isclose(table.timestamp, t * 1e-9)]
        ids = list(dict.fromkeys(rows.agent_id))  # the forecast's track order
        ends = rows[rows.most_likely & (rows.step == 12)].set_index("agent_id").loc[ids, ["mean_x", "mean_y"]]
        spheres = {m.id: (m.pose.position.x, m.pose.position.y) for m in markers if m.ns == "hst_most_likely"}
        np.testing.assert_allclose([spheres[a] for a in range(len(ids))], ends.to_numpy(), atol=1e-9)
        lines = {m.id: [(p.x, p.y) for p in m.points] for m in markers if m.ns == "hst_modes"}
        assert len(lines) == 2 * len(ids)
        for a, track in enumerate(ids):
            mine = rows[rows.agent_id == track]
            for j, mode in enumerate(sorted(set(mine["mode"]))):  # the likeliest modes, in mode order
                want = mine[mine["mode"] == mode].sort_values("step")[["mean_x", "mean_y"]].to_numpy()
                np.testing.assert_allclose(lines[a * 2 + j], want, atol=1e-9)
    for t, array in bag["/hst/people"]:
        now = rec.tracks[np.isclose(rec.tracks.timestamp, t * 1e-9) & np.isfinite(rec.tracks.x)].set_index("agent_id")
        bodies = {m.id: m for m in array.markers if m.ns == "hst_people"}
        labels = {m.id: m.text for m in array.markers if m.ns == "hst_ids"}
        assert sorted(labels.values()) == sorted(str(i) for i in now.index)  # every one seen then, once
        for a, body in bodies.items():
            np.testing.assert_allclose([body.pose.position.x, body.pose.position.y],
                                       now.loc[int(labels[a]), ["x", "y"]].to_numpy(dtype=float), atol=1e-9)
    summary = json.loads(res.summary.read_text())
    assert summary["bag"] == {"path": res.bag.name, "frame_id": "map", "topics": ["/hst/forecast", "/hst/people"]}


def test_the_frame_is_the_recordings_and_a_failed_replay_leaves_the_last_bag(tmp_path, monkeypatch, capsys):
    """The markers are in the frame a converted bag names (meta["frame"]) unless --frame-id says otherwise;
    a replay that fails half-way leaves the earlier bag as it was and nothing half-written; one without
    --bag, or with the other kind, removes an earlier replay's bag (it would pass for this one's)."""
    from hstorch.cli import main

    rec = make_demo_recording(num_agents=3, num_steps=10, seed=2)
    path = {"timestamp": [0.0, 3.6], "x": [1.0, 4.6], "y": [-2.0, -2.0]}  # the robot drives 1 m/s along x
    rec = Recording(rec.tracks, dt=rec.dt, name="robot", meta={"frame": "odom", "robot": path})
    rec.to_parquet(tmp_path / "robot.parquet")
    base = ["replay", "--recording", str(tmp_path / "robot.parquet"), "--pretrained", "eth_ucy-zara1",
            "--gif-frames", "0", "--out", str(tmp_path / "r")]
    assert main([*base, "--bag", "ros2"]) == 0
    assert "r/markers (/hst/forecast, /hst/people)" in capsys.readouterr().out
    frames = {m.header.frame_id for _, a in read_bag(tmp_path / "r" / "markers", False)["/hst/people"]
              for m in a.markers}
    assert frames == {"odom"}
    for t, array in read_bag(tmp_path / "r" / "markers", False)["/hst/people"]:  # the robot where it was
        box = [m for m in array.markers if m.ns == "hst_robot"]
        assert len(box) == 1 and box[0].type == 1
        np.testing.assert_allclose([box[0].pose.position.x, box[0].pose.position.y], [1.0 + t * 1e-9, -2.0],
                                   atol=1e-9)
    assert main([*base, "--bag", "ros2", "--frame-id", "map"]) == 0
    before = (tmp_path / "r" / "markers" / "markers.mcap").read_bytes()
    frames = {m.header.frame_id for _, a in read_bag(tmp_path / "r" / "markers", False)["/hst/forecast"]
              for m in a.markers}
    assert frames == {"map"}

    from hstorch.deploy.markerbag import MarkerBag

    calls = {"n": 0}
    forecast = MarkerBag.forecast

    def failing(self, t, f):  # noqa: ANN001, ANN202
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("disk full")
        return forecast(self, t, f)

    monkeypatch.setattr(MarkerBag, "forecast", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        main([*base, "--bag", "ros2"])
    assert (tmp_path / "r" / "markers" / "markers.mcap").read_bytes() == before
    assert not [p for p in (tmp_path / "r").iterdir() if "partial" in p.name or p.name.endswith(".tmp")]
    monkeypatch.undo()
    assert main([*base, "--bag", "ros1"]) == 0
    assert (tmp_path / "r" / "markers.bag").is_file() and not (tmp_path / "r" / "markers").exists()
    assert main(base) == 0
    assert not (tmp_path / "r" / "markers.bag").exists()
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rosbags" else
                        find_spec(name, *a))
    with pytest.raises(SystemExit, match=r'--bag needs the ros extra: pip install "hstorch\[ros\]"'):
        main([*base, "--bag", "ros1"])


def test_times_a_bag_cannot_hold_are_refused(tmp_path):
    """A recording stamped before 0 (ROS time starts there): refused, saying so, and no bag left."""
    rec = make_demo_recording(num_agents=2, num_steps=9, seed=3)
    early = Recording(rec.tracks.assign(timestamp=rec.tracks.timestamp - 100.0), dt=rec.dt, name="early")
    with pytest.raises(ValueError, match="a ROS bag's times are seconds >= 0; a frame is stamped -100"):
        replay(early, Predictor.from_pretrained("eth_ucy-zara1"), tmp_path / "r", gif_frames=0, progress=False,
               bag="ros2")
    assert not (tmp_path / "r" / "markers").exists() and not list((tmp_path / "r").glob(".*partial"))
    with pytest.raises(ValueError, match="bag is 'ros2' or 'ros1'"):
        replay(rec, Predictor.from_pretrained("eth_ucy-zara1"), tmp_path / "r", progress=False, bag="ros3")


def test_default_messages_have_every_field():
    """The messages the bag is built from start with every field at ROS's default, nested ones included
    (rosbags' classes take every field at construction)."""
    from rosbags.typesys import Stores, get_typestore

    from hstorch.deploy.markerbag import default_message

    for store in (Stores.ROS1_NOETIC, Stores.ROS2_HUMBLE):
        ts = get_typestore(store)
        m = default_message(ts, "visualization_msgs/msg/Marker")
        assert m.ns == "" and m.id == 0 and m.pose.orientation.w == 0.0 and m.points == [] and m.frame_locked is False
        info = default_message(ts, "sensor_msgs/msg/CameraInfo")  # fixed arrays of float64
        k = getattr(info, "K", None) if store == Stores.ROS1_NOETIC else info.k
        assert k.shape == (9,) and k.dtype == np.float64
        ts.serialize_cdr(m, "visualization_msgs/msg/Marker")  # whole enough to serialize


@pytest.mark.filterwarnings("ignore:this model reads position, velocity")  # (the shipped model: no keypoints)
def test_people_seen_with_a_pose_show_their_skeleton_and_head(tmp_path):
    """A recording with keypoints and head yaw for some rows: at each frame those people's bones stand on
    the ground where they are (the keypoints about the mid-hip point, moved there), and an arrow at head
    height points along the head yaw; the others get neither."""
    from hstorch.data.schema import KEYPOINT_COLUMNS
    from hstorch.pose import BONES, walking_skeleton

    rec = make_demo_recording(num_agents=3, num_steps=10, seed=4)
    df = rec.tracks.copy()
    posed = (df.agent_id != df.agent_id.min()).to_numpy() & np.isfinite(df.x.to_numpy())  # one never posed
    yaw = np.linspace(-3.0, 3.0, len(df))
    kp = walking_skeleton(yaw, yaw + 0.2, np.arange(len(df)) * 0.7, 1.2)  # [N, 33, 3]
    kp[~posed] = np.nan
    kp[:, 15] = np.nan  # a wrist never found: its bones are left out
    df = pd.concat([df, pd.DataFrame(kp.reshape(len(df), -1), columns=list(KEYPOINT_COLUMNS), index=df.index)], axis=1)
    df["head_yaw"] = np.where(posed, yaw + 0.2, np.nan)
    rec = Recording(df, dt=rec.dt, name="posed")
    res = replay(rec, Predictor.from_pretrained("eth_ucy-zara1"), tmp_path / "r", gif_frames=0, progress=False,
                 bag="ros2")
    bones = [(i, j) for i, j in BONES if 15 not in (i, j)]
    checked = 0
    for t, array in read_bag(res.bag, ros1=False)["/hst/people"]:
        now = df[np.isclose(df.timestamp, t * 1e-9) & np.isfinite(df.x)]
        labels = {m.id: m.text for m in array.markers if m.ns == "hst_ids"}
        skeletons = {labels[m.id]: m for m in array.markers if m.ns == "hst_skeleton"}
        heads = {labels[m.id]: m for m in array.markers if m.ns == "hst_head"}
        assert set(skeletons) == set(heads) == {str(i) for i in now.agent_id[posed[now.index]]}
        for _, row in now[posed[now.index]].iterrows():
            track = str(int(row.agent_id))
            body = row[list(KEYPOINT_COLUMNS)].to_numpy(float).reshape(33, 3)
            want = body + [row.x, row.y, -np.nanmin(body[:, 2])]
            got = np.array([[p.x, p.y, p.z] for p in skeletons[track].points])
            np.testing.assert_allclose(got, want[[k for pair in bones for k in pair]], atol=1e-6)  # (float32)
            assert skeletons[track].type == 5 and abs(got[:, 2].min()) < 1e-6  # on the ground
            tail, tip = ([p.x, p.y, p.z] for p in heads[track].points)
            np.testing.assert_allclose(tail, [row.x, row.y, 1.7], atol=1e-9)
            np.testing.assert_allclose(np.subtract(tip, tail), [0.6 * np.cos(row.head_yaw), 0.6 * np.sin(row.head_yaw),
                                                                0.0], atol=1e-6)
            checked += 1
    assert checked > 10
