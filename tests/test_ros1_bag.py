"""Bags written by ROS 1's own rosbag library (as `rosbag record` writes them; uncompressed, bz2 and lz4
chunks) read by `hst data convert`'s reader: the people put in the fixed frame through /tf, the robot's
path, the stamps. Needs the system's ROS 1 rosbag (Debian: ``apt install python3-rosbag python3-roslz4
python3-tf2-msgs python3-visualization-msgs``; ``scripts/test-ros1.sh`` installs them where it may)."""

import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PYTHON = "/usr/bin/python3"
T0 = 1700000000.0  # tests/ros1_bag_writer.py's


def _has_rosbag() -> bool:
    probe = "import rosbag, roslz4, tf2_msgs.msg, visualization_msgs.msg"
    return Path(SYSTEM_PYTHON).exists() and subprocess.run([SYSTEM_PYTHON, "-c", probe],
                                                           capture_output=True).returncode == 0


if not _has_rosbag():
    if os.environ.get("HSTORCH_REQUIRE_ROS1"):
        pytest.fail("HSTORCH_REQUIRE_ROS1 is set, but the system Python has no ROS 1 rosbag (and roslz4)")
    pytest.skip("no ROS 1 rosbag library here (the system Python's rosbag, roslz4); `bash scripts/test-ros1.sh` "
                "installs it on Debian and runs these tests", allow_module_level=True)


@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_a_bag_rosbag_wrote_reads_into_the_fixed_frame(tmp_path, compression):
    from hstorch.data.rosbag import read_rosbag

    bag = tmp_path / f"robot-{compression}.bag"
    subprocess.run([SYSTEM_PYTHON, str(ROOT / "tests" / "ros1_bag_writer.py"), str(bag), compression, "6"],
                   check=True, capture_output=True)
    rec = read_rosbag(bag, marker_ns="people")
    df = rec.tracks
    assert sorted(df.agent_id.unique()) == [0, 1, 2] and len(df) == 3 * 61  # 10 Hz for 6 s, the labels left out
    t = df.timestamp.to_numpy() - df.timestamp.min()
    np.testing.assert_allclose(np.unique(np.round(t, 6)), np.arange(61) / 10, atol=1e-6)  # the stamps, not log times
    for i, track in df.groupby("agent_id"):
        s = track.timestamp.to_numpy() - T0
        want = np.stack([-2.0 + i + 0.9 * s, 1.5 * i - 0.2 * s], 1)  # where they walked, in odom
        np.testing.assert_allclose(track[["x", "y"]].to_numpy(), want, atol=1e-6)
    robot = rec.meta["robot"]
    s = np.asarray(robot["timestamp"]) - T0
    np.testing.assert_allclose(np.stack([robot["x"], robot["y"]], 1), np.stack([0.3 * s, 0.1 * s], 1), atol=1e-6)
    assert math.isclose(float(df.timestamp.min()), T0, abs_tol=1e-6)


def test_hst_data_info_names_the_markers_frame_and_the_command(tmp_path, capsys):
    """`hst data info` on the rosbag-written bag: the people's frame from the markers (a MarkerArray has no
    header), their namespaces, and a convert command that works as printed."""
    from hstorch.cli import main
    from hstorch.data.schema import Recording

    bag = tmp_path / "robot.bag"
    subprocess.run([SYSTEM_PYTHON, str(ROOT / "tests" / "ros1_bag_writer.py"), str(bag), "lz4", "2"], check=True,
                   capture_output=True)
    assert main(["data", "info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "people: 6.0 a message, in base_link (markers of 2 namespaces: labels, people" in out
    line = next(s for s in out.splitlines() if "convert: hst data convert" in s)
    args = line.split("convert: hst ")[1].split("   (")[0].replace("DIR", str(tmp_path / "out")).split()
    assert main(args) == 0
    rec = Recording.from_parquet(next((tmp_path / "out").glob("*.parquet")))
    assert rec.meta["frame"] == "odom" and sorted(rec.tracks.agent_id.unique()) == [0, 1, 2]


def test_a_replays_bag_reads_in_ros1s_rosbag(tmp_path):
    """`hst replay --bag ros1` read by ROS 1's own rosbag: its MarkerArray is the system's type (md5sum),
    and every message reads into rospy's MarkerArray with the markers rosbags reads."""
    import json

    from test_markerbag import flat, read_bag, replay_bag

    _, res = replay_bag(tmp_path / "r", ros1=True)
    code = """if True:
        import json, sys
        import rosbag
        from visualization_msgs.msg import MarkerArray
        bag = rosbag.Bag(sys.argv[1])
        ns = lambda t: t.secs * 10**9 + t.nsecs
        out = {"md5": bag.get_type_and_topic_info().msg_types, "ours": MarkerArray._md5sum, "messages": [
            [topic, t.to_nsec(), [[m.ns, m.id, m.type, m.action, m.header.frame_id, ns(m.header.stamp),
                                   [m.pose.position.x, m.pose.position.y, m.pose.position.z],
                                   [m.scale.x, m.scale.y, m.scale.z], m.color.a, [[q.x, q.y] for q in m.points],
                                   m.text] for m in msg.markers]] for topic, msg, t in bag.read_messages()]}
        print(json.dumps(out))
    """
    read = subprocess.run([SYSTEM_PYTHON, "-c", code, str(res.bag)], capture_output=True, text=True)
    assert read.returncode == 0, read.stderr
    got = json.loads(read.stdout)
    assert got["md5"] == {"visualization_msgs/MarkerArray": got["ours"]}
    ours = read_bag(res.bag, ros1=True)
    want = sorted([topic, t, flat(msg)] for topic, msgs in ours.items() for t, msg in msgs)
    assert len(want) > 20 and sorted(got["messages"]) == json.loads(json.dumps(want))
