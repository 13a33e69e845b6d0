"""The other side of tests/test_ros2_live.py, run with a Python that has rclpy: three people walking,
published in odom as a MarkerArray led by a DELETEALL (one frame every 0.4 s of ROS time), the node's
~/markers kept; then a stamp back in time. Writes what it sent and got as JSON. With ``map``, first a map
server's latched OccupancyGrid on /map (transient local, in odom: walls along y = 4 m and x = 6 m) for a
node that starts after it. With ``plan``, first a planner's nav_msgs/Path on /plan in odom (along x = 4 m,
its poses not stamped, the path stamped at the first frame), and the node's ~/collision_risk and
~/collision_steps kept.

    python tests/ros2_driver.py OUT.json STEPS [map | plan]
"""

import json
import sys
import time

import rclpy
from builtin_interfaces.msg import Time
from rclpy.node import Node
from visualization_msgs.msg import Marker, MarkerArray

T0 = 1000.0  # seconds: the stamps' origin (ROS time, not the wall clock)


def walker(i, t):
    return (-2.0 + i + 0.9 * t, 1.5 * i - 0.2 * t)


def stamp(seconds):
    sec = int(seconds)
    return Time(sec=sec, nanosec=round((seconds - sec) * 1e9))


def people(seconds, where):
    msg = MarkerArray()
    clear = Marker()  # as trackers lead their arrays: a DELETEALL, stamped, in no frame
    clear.header.stamp, clear.action = stamp(seconds), Marker.DELETEALL
    msg.markers.append(clear)
    for i, (x, y) in where.items():
        m = Marker()
        m.header.stamp, m.header.frame_id = stamp(seconds), "odom"
        m.ns, m.id, m.type, m.action = "people", i, Marker.CYLINDER, Marker.ADD
        m.pose.position.x, m.pose.position.y = x, y
        m.pose.orientation.w = 1.0
        msg.markers.append(m)
    return msg


def occupancy_grid():
    from nav_msgs.msg import OccupancyGrid

    msg = OccupancyGrid()
    msg.header.stamp, msg.header.frame_id = stamp(T0), "odom"
    msg.info.resolution, msg.info.width, msg.info.height = 0.1, 100, 60
    msg.info.origin.position.x, msg.info.origin.position.y = -3.0, -2.0
    msg.info.origin.orientation.w = 1.0
    msg.data = [100 if row == 59 or col == 90 else 0 for row in range(60) for col in range(100)]  # row 0: lowest y
    return msg


def main():
    out, steps = sys.argv[1], int(sys.argv[2])
    rclpy.init()
    node = Node("driver")
    got = []
    grid = None
    if sys.argv[3:] == ["map"]:
        from nav_msgs.msg import OccupancyGrid
        from rclpy.qos import DurabilityPolicy, QoSProfile

        grid = occupancy_grid()
        map_pub = node.create_publisher(OccupancyGrid, "/map", QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        map_pub.publish(grid)
        print("map published", flush=True)  # (the test starts the node now: the map reaches it latched)
    pub = node.create_publisher(MarkerArray, "/tracked", 10)
    node.create_subscription(MarkerArray, "/hst/markers", got.append, 10)

    def wait(what, until, seconds):
        deadline = time.time() + seconds
        while not until():
            if time.time() > deadline:
                raise SystemExit(f"ros2_driver: no {what} in {seconds} s")
            rclpy.spin_once(node, timeout_sec=0.02)

    wait("node", lambda: pub.get_subscription_count() and node.count_publishers("/hst/markers")
         and (grid is None or map_pub.get_subscription_count()), 120)
    time.sleep(0.5)  # (discovery both ways: the node's publisher matched to our subscription)
    risks, steps_got, plan = [], [], None
    if sys.argv[3:] == ["plan"]:
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path
        from std_msgs.msg import Float32, Float32MultiArray

        plan = Path()
        plan.header.stamp, plan.header.frame_id = stamp(T0), "odom"
        for k in range(10):
            pose = PoseStamped()
            pose.pose.position.x, pose.pose.position.y, pose.pose.orientation.w = 4.0, -1.0 + 0.5 * k, 1.0
            plan.poses.append(pose)
        plan_pub = node.create_publisher(Path, "/plan", 1)
        node.create_subscription(Float32, "/hst/collision_risk", lambda m: risks.append(m.data), 10)
        node.create_subscription(Float32MultiArray, "/hst/collision_steps", lambda m: steps_got.append(list(m.data)),
                                 10)
        wait("plan subscriber", lambda: plan_pub.get_subscription_count() and node.count_publishers(
            "/hst/collision_risk") and node.count_publishers("/hst/collision_steps"), 60)
        time.sleep(0.5)
        plan_pub.publish(plan)
        end = time.time() + 1.0
        while time.time() < end:  # the node has the plan before the first people come
            rclpy.spin_once(node, timeout_sec=0.05)
    sent = []
    for k in range(steps):
        t = T0 + 0.4 * k
        world = {i: walker(i, 0.4 * k) for i in range(3)}
        pub.publish(people(t, world))
        sent.append({"t": t, "world": {str(i): list(p) for i, p in world.items()}})
        wait(f"markers for step {k}", lambda k=k: len(got) > k, 30)
        if plan is not None:
            wait(f"collision steps for step {k}", lambda k=k: len(steps_got) > k and len(risks) > k, 30)
    pub.publish(people(T0 - 1.0, {0: (1.0, 1.0)}))  # back in time: skipped, nothing published
    end = time.time() + 1.5
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    arrays = [[{"ns": m.ns, "id": m.id, "action": m.action, "frame": m.header.frame_id,
                "stamp": m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, "points": [[p.x, p.y] for p in m.points],
                "position": [m.pose.position.x, m.pose.position.y]} for m in a.markers] for a in got]
    with open(out, "w") as f:
        json.dump({"sent": sent, "markers": arrays, **({} if grid is None else {"map": {
            "cells": list(grid.data), "width": grid.info.width, "height": grid.info.height,
            "resolution": grid.info.resolution, "origin": [-3.0, -2.0, 0.0]}}),
            **({} if plan is None else {"plan": [[p.pose.position.x, p.pose.position.y] for p in plan.poses],
                                        "risk": risks, "collision_steps": steps_got})}, f)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
