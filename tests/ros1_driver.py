"""The other side of tests/test_ros1_node.py, run with a Python that has rospy (Debian's python3): a robot
that drives and turns (tf odom -> base_link), people it publishes in base_link as a MarkerArray, and the
node's ~markers kept; then a frame tf cannot place and a stamp back in time. Writes what it sent and got
as JSON.

    python3 tests/ros1_driver.py OUT.json STEPS [--map | --plan]

With ``--map``, first a map server's latched OccupancyGrid on /map in the frame map (walls along y = 4 m
and x = 6 m) and the map frame's pose in odom on /tf_static (x 2, y -1, yaw 0.5).

With ``--plan``, first a planner's latched nav_msgs/Path on /plan in odom (along x = 4 m, its poses not
stamped, the path stamped at the first frame), and the node's ~collision_risk and ~collision_steps kept.

With ``--camera``, it plays a plan the test made (no numpy here): after the camera's CameraInfo, per
frame the /tf transforms, a camera image (sensor_msgs/Image or CompressedImage, its bytes read from
IMAGES at the plan's offsets) and the people (in base_link); it keeps the node's markers and people.

    python3 tests/ros1_driver.py --camera PLAN.json IMAGES OUT.json
"""

import json
import math
import sys
import time

import rospy
from geometry_msgs.msg import TransformStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

T0 = 1000.0  # seconds: the stamps' origin (ROS time, not the wall clock)


def robot(t):
    return (0.3 * t, 0.1 * t, 0.2 * t)


def walker(i, t):
    return (-2.0 + i + 0.9 * t, 1.5 * i - 0.2 * t)


def people(stamp, frame, where):
    msg = MarkerArray()
    clear = Marker()  # as trackers lead their arrays: a DELETEALL, stamped, in no frame
    clear.header.stamp, clear.action = stamp, Marker.DELETEALL
    msg.markers.append(clear)
    for i, (x, y) in where.items():
        m = Marker()
        m.header.stamp, m.header.frame_id = stamp, frame
        m.ns, m.id, m.type, m.action = "people", i, Marker.CYLINDER, Marker.ADD
        m.pose.position.x, m.pose.position.y = x, y
        m.pose.orientation.w = 1.0
        msg.markers.append(m)
    return msg


def transform(stamp, t):
    x, y, yaw = robot(t)
    tf = TransformStamped()
    tf.header.stamp, tf.header.frame_id, tf.child_frame_id = stamp, "odom", "base_link"
    tf.transform.translation.x, tf.transform.translation.y = x, y
    tf.transform.rotation.z, tf.transform.rotation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    return TFMessage(transforms=[tf])


def occupancy_grid():
    from nav_msgs.msg import OccupancyGrid

    msg = OccupancyGrid()
    msg.header.stamp, msg.header.frame_id = rospy.Time.from_sec(T0), "map"
    msg.info.resolution, msg.info.width, msg.info.height = 0.1, 100, 60
    msg.info.origin.position.x, msg.info.origin.position.y = -3.0, -2.0
    msg.info.origin.orientation.w = 1.0
    msg.data = [100 if row == 59 or col == 90 else 0 for row in range(60) for col in range(100)]  # row 0: lowest y
    return msg


def map_in_odom():
    tf = TransformStamped()
    tf.header.stamp, tf.header.frame_id, tf.child_frame_id = rospy.Time.from_sec(T0), "odom", "map"
    tf.transform.translation.x, tf.transform.translation.y = 2.0, -1.0
    tf.transform.rotation.z, tf.transform.rotation.w = math.sin(0.25), math.cos(0.25)
    return TFMessage(transforms=[tf])


def wait(what, until, seconds):
    deadline = time.time() + seconds
    while not until():
        if time.time() > deadline:
            raise SystemExit(f"ros1_driver: no {what} in {seconds} s")
        time.sleep(0.02)


def as_json(arrays):
    """The node's MarkerArrays as the test reads them."""
    return [[{"ns": m.ns, "id": m.id, "type": m.type, "action": m.action, "frame": m.header.frame_id,
              "stamp": m.header.stamp.to_sec(), "points": [[p.x, p.y] for p in m.points],
              "position": [m.pose.position.x, m.pose.position.y], "text": m.text} for m in a.markers] for a in arrays]


def camera(plan_file, images_file, out):
    with open(plan_file) as f:
        plan = json.load(f)
    with open(images_file, "rb") as f:
        images = f.read()
    rospy.init_node("driver", disable_signals=True)
    got = []
    tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=10)
    pub = rospy.Publisher("/tracked", MarkerArray, queue_size=10)
    compressed = plan["image_type"].endswith("CompressedImage")
    image_pub = rospy.Publisher(plan["image_topic"], CompressedImage if compressed else Image, queue_size=10)
    info_pub = rospy.Publisher(plan["info_topic"], CameraInfo, queue_size=1, latch=True)
    sub = rospy.Subscriber("/hst/markers", MarkerArray, got.append)
    seen = []
    rospy.Subscriber("/hst/people", MarkerArray, seen.append)
    pubs = (tf_pub, pub, image_pub, info_pub)
    wait("node", lambda: all(p.get_num_connections() for p in pubs) and sub.get_num_connections(), 120)
    cam = plan["info"]
    info = CameraInfo(width=cam["width"], height=cam["height"], K=cam["K"])
    info.header.frame_id = cam["frame"]
    info_pub.publish(info)
    time.sleep(0.5)  # the node has the camera matrix before the first image
    for k, frame in enumerate(plan["frames"]):
        tfs = []
        for parent, child, stamp, x, y, z, qx, qy, qz, qw in frame["tf"]:
            tf = TransformStamped()
            tf.header.stamp, tf.header.frame_id, tf.child_frame_id = rospy.Time.from_sec(stamp), parent, child
            tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = x, y, z
            r = tf.transform.rotation
            r.x, r.y, r.z, r.w = qx, qy, qz, qw
            tfs.append(tf)
        tf_pub.publish(TFMessage(transforms=tfs))
        time.sleep(0.05)  # the node's tf listener has them before the image and the people come
        im = frame["image"]
        data = images[im["offset"]:im["offset"] + im["size"]]
        msg = CompressedImage(format=im["format"], data=data) if compressed else Image(
            height=im["height"], width=im["width"], encoding=im["encoding"], step=im["step"], data=data)
        msg.header.stamp, msg.header.frame_id = rospy.Time.from_sec(im["stamp"]), cam["frame"]
        image_pub.publish(msg)
        time.sleep(0.25)  # posed (or passed over) before the people come
        pub.publish(people(rospy.Time.from_sec(frame["t"]), "base_link",
                           {int(i): p for i, p in frame["people"].items()}))
        wait(f"markers for frame {k}", lambda k=k: len(got) > k, 30)
    time.sleep(0.5)
    with open(out, "w") as f:
        json.dump({"markers": as_json(got), "people": as_json(seen)}, f)


def main():
    if sys.argv[1] == "--camera":
        return camera(*sys.argv[2:5])
    out, steps = sys.argv[1], int(sys.argv[2])
    rospy.init_node("driver", disable_signals=True)
    got = []
    tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=10)
    pub = rospy.Publisher("/tracked", MarkerArray, queue_size=10)
    sub = rospy.Subscriber("/hst/markers", MarkerArray, got.append)
    grid = None
    if sys.argv[3:] == ["--map"]:  # published before the node subscribes: it gets them latched
        from nav_msgs.msg import OccupancyGrid

        grid, static = occupancy_grid(), rospy.Publisher("/tf_static", TFMessage, queue_size=1, latch=True)
        map_pub = rospy.Publisher("/map", OccupancyGrid, queue_size=1, latch=True)
        static.publish(map_in_odom())
        map_pub.publish(grid)
    risks, steps_got, plan = [], [], None
    if sys.argv[3:] == ["--plan"]:
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path
        from std_msgs.msg import Float32, Float32MultiArray

        plan = Path()
        plan.header.stamp, plan.header.frame_id = rospy.Time.from_sec(T0), "odom"
        for k in range(10):
            pose = PoseStamped()
            pose.pose.position.x, pose.pose.position.y, pose.pose.orientation.w = 4.0, -1.0 + 0.5 * k, 1.0
            plan.poses.append(pose)
        plan_pub = rospy.Publisher("/plan", Path, queue_size=1, latch=True)
        plan_pub.publish(plan)
        subs = [rospy.Subscriber("/hst/collision_risk", Float32, lambda m: risks.append(m.data)),
                rospy.Subscriber("/hst/collision_steps", Float32MultiArray, lambda m: steps_got.append(list(m.data)))]
        wait("plan subscriber", lambda: plan_pub.get_num_connections() and all(s.get_num_connections() for s in subs),
             120)
        time.sleep(1.0)  # the node has the plan before the first people come
    wait("node", lambda: pub.get_num_connections() and tf_pub.get_num_connections() and sub.get_num_connections(), 120)
    if grid is not None:
        wait("map subscriber", lambda: map_pub.get_num_connections() and static.get_num_connections(), 60)
        time.sleep(1.0)  # the node has the map and its pose before the first people come
    sent = []
    for k in range(steps):
        t = 0.4 * k
        stamp = rospy.Time.from_sec(T0 + t)
        tf_pub.publish(transform(stamp, t))
        time.sleep(0.1)  # the node's tf listener has it before the people come
        x0, y0, yaw = robot(t)
        c, s = math.cos(yaw), math.sin(yaw)
        world = {i: walker(i, t) for i in range(3)}
        seen = {i: (c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)) for i, (x, y) in world.items()}
        pub.publish(people(stamp, "base_link", seen))
        sent.append({"t": T0 + t, "world": {str(i): list(p) for i, p in world.items()}})
        wait(f"markers for step {k}", lambda k=k: len(got) > k, 30)
        if plan is not None:
            wait(f"collision steps for step {k}", lambda k=k: len(steps_got) > k and len(risks) > k, 30)
    t = 0.4 * steps  # a frame tf has no transform for, then people already in odom but back in time
    pub.publish(people(rospy.Time.from_sec(T0 + t), "nowhere", {0: (1.0, 1.0)}))
    pub.publish(people(rospy.Time.from_sec(T0 - 1.0), "odom", {0: (1.0, 1.0)}))
    time.sleep(1.5)
    with open(out, "w") as f:
        json.dump({"sent": sent, "markers": as_json(got), **({} if grid is None else {"map": {
            "cells": list(grid.data), "width": grid.info.width, "height": grid.info.height,
            "resolution": grid.info.resolution, "origin": [-3.0, -2.0, 0.0], "pose": [2.0, -1.0, 0.5]}}),
            **({} if plan is None else {"plan": [[p.pose.position.x, p.pose.position.y] for p in plan.poses],
                                        "risk": risks, "collision_steps": steps_got})}, f)


if __name__ == "__main__":
    main()
