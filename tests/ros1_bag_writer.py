"""A bag written by ROS 1's own rosbag library, for tests/test_ros1_bag.py (run with a Python that has
rosbag: Debian's python3): a robot that drives and turns (/tf odom -> base_link, 20 Hz) and three people
it tracks, published in base_link as a MarkerArray (10 Hz, a sphere and a text label per person).

    python3 tests/ros1_bag_writer.py OUT.bag none|bz2|lz4 SECONDS
"""

import math
import sys

import rosbag
import rospy
from geometry_msgs.msg import TransformStamped
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

T0 = 1700000000.0  # an epoch stamp, as a robot's clock gives


def robot(t):
    return (0.3 * t, 0.1 * t, 0.2 * t)


def walker(i, t):
    return (-2.0 + i + 0.9 * t, 1.5 * i - 0.2 * t)


def main():
    out, compression, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    with rosbag.Bag(out, "w", compression=compression) as bag:
        for k in range(int(seconds * 20) + 1):
            t = k / 20
            stamp = rospy.Time.from_sec(T0 + t)
            x, y, yaw = robot(t)
            tf = TransformStamped()
            tf.header.stamp, tf.header.frame_id, tf.child_frame_id = stamp, "odom", "base_link"
            tf.transform.translation.x, tf.transform.translation.y = x, y
            tf.transform.rotation.z, tf.transform.rotation.w = math.sin(yaw / 2), math.cos(yaw / 2)
            bag.write("/tf", TFMessage(transforms=[tf]), stamp)
            if k % 2:
                continue
            c, s = math.cos(yaw), math.sin(yaw)
            msg = MarkerArray()
            for i in range(3):
                wx, wy = walker(i, t)
                for ns, kind in (("people", Marker.SPHERE), ("labels", Marker.TEXT_VIEW_FACING)):
                    m = Marker()
                    m.header.stamp, m.header.frame_id = stamp, "base_link"
                    m.ns, m.id, m.type, m.action = ns, i, kind, Marker.ADD
                    m.pose.position.x = c * (wx - x) + s * (wy - y)
                    m.pose.position.y = -s * (wx - x) + c * (wy - y)
                    m.pose.orientation.w = 1.0
                    msg.markers.append(m)
            bag.write("/tracked", msg, stamp + rospy.Duration(0.01))  # logged a little after it was seen


if __name__ == "__main__":
    main()
