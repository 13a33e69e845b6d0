"""scripts/ros1_node.py against a real ROS 1: a rosmaster, tf2 and rospy messages (Debian's packages:
``apt install python3-rospy python3-rosmaster python3-tf2-ros python3-visualization-msgs``;
``scripts/test-ros1.sh`` installs them where it may). The node runs in this environment's Python with
the system's ROS packages after its own; tests/ros1_driver.py, in the system's Python, plays the robot."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from live_markers import assert_markers_are_the_forecast

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PYTHON = "/usr/bin/python3"


def ros_packages() -> str | None:
    """The folder the system's Python finds rospy in, or None without ROS 1."""
    if not Path(SYSTEM_PYTHON).exists() or shutil.which("rosmaster") is None:
        return None
    found = subprocess.run([SYSTEM_PYTHON, "-c", "import os, rospy, tf2_ros, visualization_msgs.msg; "
                            "print(os.path.dirname(os.path.dirname(rospy.__file__)))"], capture_output=True, text=True)
    return found.stdout.strip() if found.returncode == 0 else None


PACKAGES = ros_packages()
if PACKAGES is None:
    if os.environ.get("HSTORCH_REQUIRE_ROS1"):
        pytest.fail("HSTORCH_REQUIRE_ROS1 is set, but there is no ROS 1 here (rosmaster, rospy, tf2_ros)")
    pytest.skip("no ROS 1 here (rosmaster and the system Python's rospy, tf2_ros, visualization_msgs); "
                "`bash scripts/test-ros1.sh` installs them on Debian and runs these tests", allow_module_level=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ros_env(tmp_path):
    env = {**os.environ, "ROS_MASTER_URI": f"http://127.0.0.1:{free_port()}", "ROS_HOME": str(tmp_path),
           "ROS_IP": "127.0.0.1"}
    port = env["ROS_MASTER_URI"].rsplit(":", 1)[1]
    master = subprocess.Popen(["rosmaster", "--core", "-p", port], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    running: list[subprocess.Popen] = [master]
    yield env, running
    for p in reversed(running):
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def start_node(env: dict, running: list, log: Path, **params: object) -> subprocess.Popen:
    """The node in this Python (hstorch), the system's ROS packages after this environment's own."""
    code = (f"import sys, runpy; sys.path.append({PACKAGES!r}); "
            f"runpy.run_path({str(ROOT / 'scripts' / 'ros1_node.py')!r}, run_name='__main__')")
    args = [f"_{k}:={v}" for k, v in params.items()]
    node = subprocess.Popen([sys.executable, "-c", code, *args], env=env, stdout=log.open("w"),
                            stderr=subprocess.STDOUT)
    running.append(node)
    return node


def test_the_ros1_node_predicts_the_robots_people_in_the_fixed_frame(ros_env, tmp_path):
    """People in base_link of a robot that drives and turns, tf from odom: the node's markers are, at every
    frame, the forecast a Predictor gives for the same people in odom; a frame tf cannot place and a stamp
    back in time are skipped with a warning and publish nothing."""
    env, running = ros_env
    log = tmp_path / "node.log"
    start_node(env, running, log, people_topic="/tracked", people_type="visualization_msgs/MarkerArray",
               fixed_frame="odom", modes=2, marker_ns="people")
    steps = 8
    driver = subprocess.run([SYSTEM_PYTHON, str(ROOT / "tests" / "ros1_driver.py"), str(tmp_path / "out.json"),
                             str(steps)], env=env, capture_output=True, text=True, timeout=240)
    assert driver.returncode == 0, driver.stderr + log.read_text()
    time.sleep(0.5)
    out = json.loads((tmp_path / "out.json").read_text())
    assert len(out["markers"]) == steps  # one array a frame; none for the two bad frames

    assert_markers_are_the_forecast(out, modes=2)
    text = log.read_text()
    assert "no transform nowhere -> odom" in text and "frame skipped" in text


def test_a_people_type_not_installed_is_named(ros_env, tmp_path):
    """A people type whose package is not installed (as the default people_msgs/People is not among
    Debian's ROS 1 packages): the node stops and says so."""
    env, running = ros_env
    log = tmp_path / "node.log"
    node = start_node(env, running, log, people_type="no_such_msgs/People")
    assert node.wait(120) != 0
    assert "no message type 'no_such_msgs/People' here (is its package installed and importable?)" in log.read_text()
