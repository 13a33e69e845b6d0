"""scripts/ros2_node.py on a real rclpy (the ROS 2 wheels on PyPI: ``pip install ros-rclpy
ros-rmw-fastrtps-cpp ros-visualization-msgs ros-geometry-msgs ros-nav-msgs``; ``scripts/test-ros2.sh`` installs them
and runs this): real DDS topics, message classes, parameters and stamps. Those wheels have no
tf2_ros, so the people are published in the fixed frame; the tf lookups are tested against stand-ins
(tests/test_ros2_node.py) and, through the same bridge, against a real ROS 1 (tests/test_ros1_node.py)."""

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest
from live_markers import assert_collisions_are_the_plans, assert_markers_are_the_forecast, example_params

ROOT = Path(__file__).resolve().parents[1]

try:
    import rclpy  # noqa: F401
    import visualization_msgs.msg  # noqa: F401
except ImportError as e:
    if os.environ.get("HSTORCH_REQUIRE_ROS2"):
        pytest.fail(f"HSTORCH_REQUIRE_ROS2 is set, but rclpy or visualization_msgs is missing ({e})")
    pytest.skip(f"no rclpy here ({e}); `bash scripts/test-ros2.sh` installs the ROS 2 wheels "
                "and runs these tests", allow_module_level=True)


def test_the_ros2_node_on_real_rclpy_publishes_the_forecast(tmp_path):
    """Three people in odom as a MarkerArray, the node's parameters from a copy of
    examples/ros/hst_params.yaml (``--params-file``, read by rcl's own parser): at every frame the node's
    markers are the forecast a Predictor gives for them, as many modes as the file says; a stamp back in
    time publishes nothing and logs a warning."""
    import yaml

    env = {**os.environ, "ROS_DOMAIN_ID": str(random.randrange(1, 100)), "ROS_LOG_DIR": str(tmp_path),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_LOCALHOST_ONLY": "1"}
    params = example_params(people_topic="/tracked", people_type="visualization_msgs/msg/MarkerArray",
                            marker_ns="people", modes=2)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    log = (tmp_path / "node.log").open("w")
    node = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "ros2_node.py"), "--ros-args", "--params-file",
                             str(tmp_path / "params.yaml")], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        steps = 8
        driver = subprocess.run([sys.executable, str(ROOT / "tests" / "ros2_driver.py"), str(tmp_path / "out.json"),
                                 str(steps)], env=env, capture_output=True, text=True, timeout=240)
    finally:
        node.terminate()
        node.wait(20)
        log.close()
    text = (tmp_path / "node.log").read_text()
    assert driver.returncode == 0, driver.stderr + text
    out = json.loads((tmp_path / "out.json").read_text())
    assert len(out["markers"]) == steps  # none for the frame back in time
    assert_markers_are_the_forecast(out, modes=2)
    assert "frame skipped" in text


def test_the_ros2_node_takes_a_latched_map_for_a_scene_model(tmp_path):
    """map_topic: a map server's OccupancyGrid, published (transient local) before the node starts, reaches
    it: the markers of a model that reads scene points are, at every frame, the forecast of a Predictor
    given the map's occupied cells."""
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
    import numpy as np
    from test_ros_bridge import scene_model

    from hstorch import Predictor
    from hstorch.data.maps import occupied_points

    ck = scene_model(tmp_path)
    env = {**os.environ, "ROS_DOMAIN_ID": str(random.randrange(1, 100)), "ROS_LOG_DIR": str(tmp_path),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_LOCALHOST_ONLY": "1"}
    steps = 6
    driver = subprocess.Popen([sys.executable, str(ROOT / "tests" / "ros2_driver.py"), str(tmp_path / "out.json"),
                               str(steps), "map"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = (tmp_path / "node.log").open("w")
    node = None
    try:
        assert driver.stdout.readline().strip() == "map published", driver.stderr.read()
        node = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "ros2_node.py"), "--ros-args", "-p",
                                 "people_topic:=/tracked", "-p", "people_type:=visualization_msgs/msg/MarkerArray",
                                 "-p", "marker_ns:=people", "-p", "modes:=2", "-p", f"checkpoint:={ck}", "-p",
                                 "map_topic:=/map"], env=env, stdout=log, stderr=subprocess.STDOUT)
        _, err = driver.communicate(timeout=240)
    finally:
        driver.kill()
        if node is not None:
            node.terminate()
            node.wait(20)
        log.close()
    text = (tmp_path / "node.log").read_text()
    assert driver.returncode == 0, err + text
    out = json.loads((tmp_path / "out.json").read_text())
    grid = out["map"]
    cells = np.array(grid["cells"]).reshape(grid["height"], grid["width"])
    walls = occupied_points(cells > 65, grid["resolution"], grid["origin"], 0.25)
    assert f"{len(walls)} scene points from the map (odom)" in text
    assert len(out["markers"]) == steps
    assert_markers_are_the_forecast(out, modes=2, reference=Predictor(ck, scene_points=walls))


def test_the_ros2_node_publishes_the_chance_of_a_collision_on_the_plan(tmp_path):
    """plan_topic: a planner's nav_msgs/Path in odom; at every forecast, ~/collision_risk and
    ~/collision_steps (std_msgs' Float32 and Float32MultiArray) are what a bridge given the same people and
    path says."""
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
    env = {**os.environ, "ROS_DOMAIN_ID": str(random.randrange(1, 100)), "ROS_LOG_DIR": str(tmp_path),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_LOCALHOST_ONLY": "1"}
    log = (tmp_path / "node.log").open("w")
    node = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "ros2_node.py"), "--ros-args", "-p",
                             "people_topic:=/tracked", "-p", "people_type:=visualization_msgs/msg/MarkerArray",
                             "-p", "marker_ns:=people", "-p", "plan_topic:=/plan", "-p", "plan_speed:=0.8", "-p",
                             "collision_radius:=0.5"], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        steps = 6
        driver = subprocess.run([sys.executable, str(ROOT / "tests" / "ros2_driver.py"), str(tmp_path / "out.json"),
                                 str(steps), "plan"], env=env, capture_output=True, text=True, timeout=240)
    finally:
        node.terminate()
        node.wait(20)
        log.close()
    assert driver.returncode == 0, driver.stderr + (tmp_path / "node.log").read_text()
    out = json.loads((tmp_path / "out.json").read_text())
    assert_collisions_are_the_plans(out, speed=0.8, radius=0.5, ros1=False)


def test_a_replays_bag_reads_into_rclpys_messages(tmp_path):
    """`hst replay --bag ros2`: every message of its MCAP deserializes into rclpy's own MarkerArray (the
    CDR layout of the ROS 2 wheels) with the markers rosbags reads."""
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from test_markerbag import flat, read_bag, replay_bag
    from visualization_msgs.msg import MarkerArray

    _, res = replay_bag(tmp_path / "r", ros1=False)
    with Reader(res.bag) as r:
        got = sorted([c.topic, t, flat(deserialize_message(raw, MarkerArray))] for c, t, raw in r.messages())
    want = sorted([topic, t, flat(msg)] for topic, msgs in read_bag(res.bag, ros1=False).items() for t, msg in msgs)
    assert len(want) > 20 and got == want
