"""An rclpy node: tracked people in, HST forecasts out as a MarkerArray (RViz), at the tracker's rate.

Run it in a sourced ROS 2 environment, with hstorch installed in the same Python:

    python3 scripts/ros2_node.py --ros-args -p people_topic:=/people -p people_type:=people_msgs/msg/People \
        -p fixed_frame:=odom -p pretrained:=eth_ucy-zara1

Parameters: ``pretrained`` (a shipped model) or ``checkpoint`` (a run or .safetensors file);
``people_topic`` and ``people_type`` (any type ``hst data convert`` reads from bags: a list of people,
each with an id and a position); ``fixed_frame``: when set, the robot's pose in it is looked up in tf
at each message's stamp, so that people published in the robot's frame are predicted in the fixed frame
(leave it empty for people already in one); ``modes`` (drawn per person); ``marker_ns`` (for people
published as markers). Publishes ``~/markers`` (visualization_msgs/MarkerArray).

The conversions (message -> detections -> Predictor -> markers) are hstorch.deploy.ros.RosBridge, tested
without ROS (tests/test_ros_bridge.py); this file is only the rclpy wiring, run in tests/test_ros2_node.py
against stand-ins for rclpy, tf2_ros and the message packages (no ROS on CI): docs/deploy.md.
"""

from __future__ import annotations

import gc

import rclpy
from geometry_msgs.msg import Point
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.time import Time
from rosidl_runtime_py.utilities import get_message
from tf2_ros import Buffer, TransformException, TransformListener
from visualization_msgs.msg import Marker, MarkerArray

from hstorch import Predictor
from hstorch.deploy.ros import MessageTypes, RosBridge, yaw_of


class HSTNode(Node):
    def __init__(self) -> None:
        super().__init__("hst")
        p = {name: self.declare_parameter(name, default).value for name, default in (
            ("pretrained", "eth_ucy-zara1"), ("checkpoint", ""), ("people_topic", "/people"),
            ("people_type", "people_msgs/msg/People"), ("fixed_frame", ""), ("modes", 3), ("marker_ns", ""))}
        predictor = (Predictor.from_checkpoint(p["checkpoint"]) if p["checkpoint"]
                     else Predictor.from_pretrained(p["pretrained"]))
        gc.collect()
        gc.freeze()  # after loading: no collector pauses mid-frame (docs/deploy.md)
        self.bridge = RosBridge(predictor, marker_ns=p["marker_ns"] or None, modes=int(p["modes"]),
                                frame_id=p["fixed_frame"] or None)
        self.fixed = p["fixed_frame"]
        self.types = MessageTypes(Marker=Marker, MarkerArray=MarkerArray, Point=Point)
        if self.fixed:
            self.tf = Buffer()
            self.listener = TransformListener(self.tf, self)
        self.pub = self.create_publisher(MarkerArray, "~/markers", 1)
        self.create_subscription(get_message(p["people_type"]), p["people_topic"], self.on_people, 10)
        self.get_logger().info(f"hst: {p['people_topic']} -> ~/markers ({p['checkpoint'] or p['pretrained']})")

    def on_people(self, msg) -> None:  # noqa: ANN001
        pose = None
        if self.fixed and msg.header.frame_id and msg.header.frame_id != self.fixed:
            try:  # the pose of the people's frame in the fixed frame when they were seen
                tf = self.tf.lookup_transform(self.fixed, msg.header.frame_id, Time.from_msg(msg.header.stamp),
                                              timeout=Duration(seconds=0.05))
            except TransformException as e:
                self.get_logger().warning(f"hst: no transform {msg.header.frame_id} -> {self.fixed}: {e}",
                                          throttle_duration_sec=5.0)
                return
            t, q = tf.transform.translation, tf.transform.rotation
            pose = (t.x, t.y, yaw_of(q))
        try:
            self.bridge.on_people(msg, robot_pose=pose, fixed_frame=self.fixed or None)
        except ValueError as e:  # a bad detection (NaN position, duplicate id, time going backwards)
            self.get_logger().warning(f"hst: frame skipped: {e}", throttle_duration_sec=5.0)
            return
        forecast = self.bridge.predictor.predict()
        self.pub.publish(self.bridge.markers(forecast, self.types, stamp=msg.header.stamp))


def main() -> None:
    rclpy.init()
    node = HSTNode()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
