"""The other side of tests/test_ros1_node.py, run with a Python that has rospy (Debian's python3): a robot
that drives and turns (tf odom -> base_link), people it publishes in base_link as a MarkerArray, and the
node's ~markers kept; then a frame tf cannot place and a stamp back in time. Writes what it sent and got
as JSON.

    python3 tests/ros1_driver.py OUT.json STEPS
"""

import json
import math
import sys
import time

import rospy
from geometry_msgs.msg import TransformStamped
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


def wait(what, until, seconds):
    deadline = time.time() + seconds
    while not until():
        if time.time() > deadline:
            raise SystemExit(f"ros1_driver: no {what} in {seconds} s")
        time.sleep(0.02)


def main():
    out, steps = sys.argv[1], int(sys.argv[2])
    rospy.init_node("driver", disable_signals=True)
    got = []
    tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=10)
    pub = rospy.Publisher("/tracked", MarkerArray, queue_size=10)
    sub = rospy.Subscriber("/hst/markers", MarkerArray, got.append)
    wait("node", lambda: pub.get_num_connections() and tf_pub.get_num_connections() and sub.get_num_connections(), 120)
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
    t = 0.4 * steps  # a frame tf has no transform for, then people already in odom but back in time
    pub.publish(people(rospy.Time.from_sec(T0 + t), "nowhere", {0: (1.0, 1.0)}))
    pub.publish(people(rospy.Time.from_sec(T0 - 1.0), "odom", {0: (1.0, 1.0)}))
    time.sleep(1.5)
    arrays = [[{"ns": m.ns, "id": m.id, "type": m.type, "action": m.action, "frame": m.header.frame_id,
                "stamp": m.header.stamp.to_sec(), "points": [[p.x, p.y] for p in m.points],
                "position": [m.pose.position.x, m.pose.position.y]} for m in a.markers] for a in got]
    with open(out, "w") as f:
        json.dump({"sent": sent, "markers": arrays}, f)


if __name__ == "__main__":
    main()
