"""scripts/ros1_node.py against a real ROS 1: a rosmaster, tf2 and rospy messages (Debian's packages:
``apt install python3-rospy python3-rosmaster python3-tf2-ros python3-visualization-msgs python3-sensor-msgs
python3-nav-msgs``;
``scripts/test-ros1.sh`` installs them where it may). The node runs in this environment's Python with
the system's ROS packages after its own; tests/ros1_driver.py, in the system's Python, plays the robot."""

import io
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import types
import xmlrpc.client
from pathlib import Path

import numpy as np
import pytest
from live_markers import (
    assert_array_draws,
    assert_collisions_are_the_plans,
    assert_markers_are_the_forecast,
    example_params,
)

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PYTHON = "/usr/bin/python3"


def ros_packages() -> str | None:
    """The folder the system's Python finds rospy in, or None without ROS 1."""
    if not Path(SYSTEM_PYTHON).exists() or shutil.which("rosmaster") is None:
        return None
    found = subprocess.run([SYSTEM_PYTHON, "-c", "import os, rospy, tf2_ros, visualization_msgs.msg, sensor_msgs.msg, "
                            "nav_msgs.msg; print(os.path.dirname(os.path.dirname(rospy.__file__)))"],
                           capture_output=True, text=True)
    return found.stdout.strip() if found.returncode == 0 else None


PACKAGES = ros_packages()
if PACKAGES is None:
    if os.environ.get("HSTORCH_REQUIRE_ROS1"):
        pytest.fail("HSTORCH_REQUIRE_ROS1 is set, but there is no ROS 1 here (rosmaster, rospy, tf2_ros, sensor_msgs, "
                    "nav_msgs)")
    pytest.skip("no ROS 1 here (rosmaster and the system Python's rospy, tf2_ros, visualization_msgs, sensor_msgs, "
                "nav_msgs); "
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


def start_node(env: dict, running: list, log: Path, prelude: str = "", **params: object) -> subprocess.Popen:
    """The node in this Python (hstorch), the system's ROS packages after this environment's own;
    ``prelude``: code run first."""
    run = f"runpy.run_path({str(ROOT / 'scripts' / 'ros1_node.py')!r}, run_name='__main__')"
    code = "; ".join(c for c in ("import sys, runpy", f"sys.path.append({PACKAGES!r})", prelude, run) if c)
    args = [f"_{k}:={v}" for k, v in params.items()]
    node = subprocess.Popen([sys.executable, "-c", code, *args], env=env, stdout=log.open("w"),
                            stderr=subprocess.STDOUT)
    running.append(node)
    return node


def upload_params(env: dict, node: str, params: dict) -> None:
    """``params`` as the node's private parameters on the master, as a launch file's ``<rosparam>`` puts them."""
    master = xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"])
    deadline = time.monotonic() + 30
    while True:
        try:
            code, message, _ = master.setParam("/hst_test", f"/{node}", params)
            assert code == 1, message
            return
        except ConnectionRefusedError:  # the master is still starting
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_the_ros1_node_predicts_the_robots_people_in_the_fixed_frame(ros_env, tmp_path):
    """People in base_link of a robot that drives and turns, tf from odom, the node's parameters those of
    examples/ros/hst_params.yaml on the master (its ROS 2 message type names, which ROS 1 reads the same):
    the node's markers are, at every frame, the forecast a Predictor gives for the same people in odom, as
    many modes as the parameters say; a frame tf cannot place and a stamp back in time are skipped with a
    warning and publish nothing."""
    env, running = ros_env
    log = tmp_path / "node.log"
    upload_params(env, "hst", example_params(people_topic="/tracked", people_type="visualization_msgs/msg/MarkerArray",
                                             fixed_frame="odom", modes=2, marker_ns="people"))
    start_node(env, running, log)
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


def test_the_ros1_node_puts_a_latched_map_in_the_fixed_frame(ros_env, tmp_path):
    """map_topic: a map server's latched OccupancyGrid in the frame map and the map's pose in odom on
    /tf_static, both published before the node subscribes: the markers of a model that reads scene
    points are, at every frame, the forecast of a Predictor given the map's occupied cells moved into odom."""
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
    from test_ros_bridge import scene_model

    from hstorch import Predictor
    from hstorch.data.maps import occupied_points

    env, running = ros_env
    log = tmp_path / "node.log"
    ck = scene_model(tmp_path)
    start_node(env, running, log, people_topic="/tracked", people_type="visualization_msgs/MarkerArray",
               fixed_frame="odom", modes=2, marker_ns="people", checkpoint=ck, map_topic="/map")
    steps = 6
    driver = subprocess.run([SYSTEM_PYTHON, str(ROOT / "tests" / "ros1_driver.py"), str(tmp_path / "out.json"),
                             str(steps), "--map"], env=env, capture_output=True, text=True, timeout=240)
    assert driver.returncode == 0, driver.stderr + log.read_text()
    time.sleep(0.5)
    out = json.loads((tmp_path / "out.json").read_text())
    grid = out["map"]
    cells = np.array(grid["cells"]).reshape(grid["height"], grid["width"])
    local = occupied_points(cells > 65, grid["resolution"], grid["origin"], 0.25)
    x0, y0, yaw = grid["pose"]
    c, s = math.cos(yaw), math.sin(yaw)
    walls = np.stack([x0 + c * local[:, 0] - s * local[:, 1], y0 + s * local[:, 0] + c * local[:, 1]], 1)
    assert f"{len(walls)} scene points from the map (map)" in log.read_text()
    assert len(out["markers"]) == steps
    assert_markers_are_the_forecast(out, modes=2, reference=Predictor(ck, scene_points=walls))


def test_the_ros1_node_publishes_the_chance_of_a_collision_on_the_plan(ros_env, tmp_path):
    """plan_topic: a planner's latched nav_msgs/Path in odom; at every forecast, ~collision_risk and
    ~collision_steps are what a bridge given the same people and path says (std_msgs' Float32: 1e-6)."""
    env, running = ros_env
    log = tmp_path / "node.log"
    upload_params(env, "hst", example_params(people_topic="/tracked", people_type="visualization_msgs/msg/MarkerArray",
                                             fixed_frame="odom", marker_ns="people", plan_topic="/plan",
                                             plan_speed=0.8, collision_radius=0.5))
    start_node(env, running, log)
    steps = 6
    driver = subprocess.run([SYSTEM_PYTHON, str(ROOT / "tests" / "ros1_driver.py"), str(tmp_path / "out.json"),
                             str(steps), "--plan"], env=env, capture_output=True, text=True, timeout=240)
    assert driver.returncode == 0, driver.stderr + log.read_text()
    out = json.loads((tmp_path / "out.json").read_text())
    assert_collisions_are_the_plans(out, speed=0.8, radius=0.5, ros1=True)


def test_a_people_type_not_installed_is_named(ros_env, tmp_path):
    """A people type whose package is not installed (as the default people_msgs/People is not among
    Debian's ROS 1 packages): the node stops and says so."""
    env, running = ros_env
    log = tmp_path / "node.log"
    node = start_node(env, running, log, people_type="no_such_msgs/People")
    assert node.wait(120) != 0
    assert "no message type 'no_such_msgs/People' here (is its package installed and importable?)" in log.read_text()


@pytest.mark.parametrize("image_type", ["sensor_msgs/Image", "sensor_msgs/CompressedImage"])
def test_the_ros1_node_poses_the_people_its_camera_sees(ros_env, tmp_path, image_type):
    """A model that reads keypoints, a camera on the robot (tests/test_pose_bag.py's scene: its CameraInfo,
    its images, raw or PNG, and its optical frame in tf at each image's stamp) and people in base_link
    every 0.4 s, each frame 30 ms after an image: the node poses the people of the last frame in view (a
    stand-in for BlazePose) on at most 1.5 images a second (every other one: the steps without keypoints
    tell), and at every frame its markers are the forecast of the same messages put through a RosBridge
    here with the same poser. A bridge without the camera forecasts otherwise."""
    pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")
    import test_pose_bag as scene
    from bag_writer import T0, quaternion, typestore
    from PIL import Image
    from test_ros2_node import in_base_link, keypoint_model
    from test_ros_bridge import TYPES, people

    from hstorch import Predictor
    from hstorch.deploy.ros import RosBridge, rotation_of, yaw_of
    from hstorch.pose.online import CameraKeypoints

    env, running = ros_env
    model = keypoint_model(tmp_path / "kp.safetensors")
    compressed = image_type.endswith("CompressedImage")
    topic = "/camera/color/image_raw" + ("/compressed" if compressed else "")
    optical = "camera_color_optical_frame"
    frames, blobs, offset = [], [], 0
    for k in range(12):  # people every 0.4 s (the model's dt), each 30 ms after an image
        t, ti = 0.4 * k + 0.003, 0.4 * k - 0.027
        x, y, yaw = scene.robot(t)
        rot, pos = scene.camera(ti)
        img = scene.draw(ti)
        if compressed:
            buffer = io.BytesIO()
            Image.fromarray(img).save(buffer, format="PNG")
            blob = buffer.getvalue()
        else:
            blob = img.tobytes()
        image = {"stamp": T0 + ti, "offset": offset, "size": len(blob), "format": "png", "encoding": "rgb8",
                 "height": img.shape[0], "width": img.shape[1], "step": img.shape[1] * 3}
        blobs.append(blob)
        offset += len(blob)
        frames.append({"t": T0 + t, "people": {str(i): list(p) for i, p in in_base_link((x, y, yaw),
                                                                                       scene.people(t)).items()},
                       "tf": [["odom", "base_link", T0 + t, x, y, 0.0, *quaternion(scene.rot_z(yaw))],
                              ["odom", optical, T0 + ti, *map(float, pos), *quaternion(rot)]], "image": image})
    plan = {"image_type": image_type, "image_topic": topic, "info_topic": "/camera/color/camera_info",
            "info": {"K": scene.K.reshape(-1).tolist(), "width": scene.SIZE[0], "height": scene.SIZE[1],
                     "frame": optical}, "frames": frames}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    (tmp_path / "images.bin").write_bytes(b"".join(blobs))

    log = tmp_path / "node.log"
    stand_in = (f"sys.path.insert(0, {str(ROOT / 'tests')!r}); import test_pose_bag, hstorch.pose.extract; "
                "hstorch.pose.extract.PoseEstimator = test_pose_bag.StandIn")
    start_node(env, running, log, prelude=stand_in, people_topic="/tracked",
               people_type="visualization_msgs/MarkerArray", marker_ns="people", fixed_frame="odom", modes=2,
               checkpoint=model, image_topic=topic, image_type=image_type, pose_hz=1.5, publish_people="true")
    driver = subprocess.run([SYSTEM_PYTHON, str(ROOT / "tests" / "ros1_driver.py"), "--camera",
                             str(tmp_path / "plan.json"), str(tmp_path / "images.bin"), str(tmp_path / "out.json")],
                            env=env, capture_output=True, text=True, timeout=240)
    assert driver.returncode == 0, driver.stderr + log.read_text()
    out = json.loads((tmp_path / "out.json").read_text())
    arrays, people_arrays = out["markers"], out["people"]
    assert f"keypoints from {topic}" in log.read_text()

    ts = typestore(True)
    bridge, plain = (RosBridge(Predictor.from_checkpoint(model), modes=2, frame_id="odom") for _ in range(2))
    poser, posed_at, posed = CameraKeypoints(max_people=3, estimator=scene.StandIn()), -math.inf, 0
    assert len(arrays) == len(people_arrays) == len(frames)
    skeletons = 0
    for frame, array, seen in zip(frames, arrays, people_arrays, strict=True):
        q = frame["tf"][0][6:]
        pose = (frame["tf"][0][3], frame["tf"][0][4], yaw_of(types.SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3])))
        im, cam = frame["image"], frame["tf"][1]
        if im["stamp"] - posed_at >= 0.9 / 1.5:  # the node's pose_hz rule
            sec = math.floor(im["stamp"])
            stamp = types.SimpleNamespace(sec=sec, nanosec=round((im["stamp"] - sec) * 1e9))
            header = types.SimpleNamespace(stamp=stamp)
            blob = (tmp_path / "images.bin").read_bytes()[im["offset"]:im["offset"] + im["size"]]
            fields = {"format": "png"} if compressed else {k: im[k] for k in ("height", "width", "encoding", "step")}
            r = types.SimpleNamespace(x=cam[6], y=cam[7], z=cam[8], w=cam[9])
            posed += bridge.on_image(types.SimpleNamespace(header=header, data=blob, **fields), scene.K,
                                     rotation_of(r), cam[3:6], poser) > 0
            posed_at = im["stamp"]
        msg = people(ts, frame["t"], "base_link", frame["people"])
        bridge.on_people(msg, robot_pose=pose, fixed_frame="odom")
        plain.on_people(msg, robot_pose=pose, fixed_frame="odom")
        assert_array_draws(array, bridge.predictor.predict(), frame["t"], modes=2)
        want = [(m.ns, m.id, m.type, m.text if m.ns == "hst_ids" else "") for m in bridge.people_markers(TYPES).markers]
        assert [(m["ns"], m["id"], m["type"], m["text"] if m["ns"] == "hst_ids" else "") for m in seen] == want
        for m, w in zip(seen, bridge.people_markers(TYPES).markers, strict=True):  # ~people: the bridge's
            np.testing.assert_allclose(m["position"], [w.pose.position.x, w.pose.position.y], atol=1e-6)
            np.testing.assert_allclose(np.reshape(m["points"], (-1, 2)), np.reshape([(q.x, q.y) for q in w.points],
                                                                                    (-1, 2)), atol=1e-5)
        skeletons += sum(m["ns"] == "hst_skeleton" for m in seen)
    assert skeletons == 2 * 5  # 1 and 6 on each frame after a posed image
    assert posed == 5  # images 0, 2, .., 10; the first before anyone was seen
    ids, _, kp, _ = bridge.predictor.history()
    assert {track for a, track in enumerate(ids) if np.isfinite(kp[a, -2]).all()} == {"1", "6"}  # in view
    assert np.isnan(kp[:, -1]).all()  # the last image was passed over
    last = np.array([m["position"] for m in arrays[-1] if m["ns"] == "hst_most_likely"])
    assert np.abs(last - plain.predictor.predict().most_likely[:, -1]).max() > 1e-3  # the keypoints count
