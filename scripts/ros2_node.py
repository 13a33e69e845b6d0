"""An rclpy node: tracked people in, HST forecasts out as a MarkerArray (RViz), at the tracker's rate.

Run it in a sourced ROS 2 environment, with hstorch installed in the same Python:

    python3 scripts/ros2_node.py --ros-args -p people_topic:=/people -p people_type:=people_msgs/msg/People \
        -p fixed_frame:=odom -p pretrained:=eth_ucy-zara1
    python3 scripts/ros2_node.py --ros-args --params-file examples/ros/hst_params.yaml   # every one, edited

Parameters (hstorch.deploy.ros.NODE_PARAMETERS, commented in examples/ros/hst_params.yaml):
``pretrained`` (a shipped model) or ``checkpoint`` (a run or .safetensors file);
``people_topic`` and ``people_type`` (any type ``hst data convert`` reads from bags: a list of people,
each with an id and a position); ``fixed_frame``: when set, the robot's pose in it is looked up in tf
at each message's stamp, so that people published in the robot's frame are predicted in the fixed frame
(leave it empty for people already in one); ``modes`` (drawn per person); ``marker_ns`` (for people
published as markers); ``scene_points``: for a model that reads
static scene points, a file of them in the fixed frame (a table with x and y columns, a .npy [P, 2], or a
map's .yaml as map_saver writes it); or ``map_topic``, a nav_msgs/msg/OccupancyGrid topic (a map
server's, latched): its cells occupied above ``map_occupied`` (0.65), a point per ``map_spacing`` metres
(0.25), put in the fixed frame by tf; ``scene_radius`` (metres; 0.0, the default: the model's own, all
points where it has none): only the points that near the people go to the model.
Publishes ``~/markers`` (visualization_msgs/MarkerArray) and, with
``publish_people`` true, ``~/people``: the people as the Predictor holds them, with the camera's
skeletons and head yaw (hstorch.deploy.ros.people_marker_array). With ``plan_topic`` (a nav_msgs/msg/Path,
the planner's plan for the robot, put in the fixed frame by tf), at each forecast ``~/collision_risk``
(std_msgs/msg/Float32: the largest over the future steps of the chance that anyone is within
``collision_radius``, 0.6 m, of the robot on the plan) and ``~/collision_steps`` (Float32MultiArray: that
chance at each step, NaN past the plan's end); the plan's poses' stamps time it where they increase,
else ``plan_speed`` (0.5 m/s) along it from its stamp (Forecast.collision_probability); ``collision_map``
(``hst calibrate --collision-map``'s JSON) maps those chances.

For a model that reads keypoints (``--config jrdb`` and the like): ``image_topic`` (a camera,
``image_type`` sensor_msgs/msg/Image or CompressedImage; its CameraInfo on ``camera_info_topic``, by
default the sibling camera_info) poses ``pose_people`` of the people in view, the nearest, on
``pose_hz`` images a second (hstorch.pose.online.CameraKeypoints; needs the pose extra and fixed_frame),
and those keypoints go with the next people message.

The conversions (message -> detections -> Predictor -> markers) are hstorch.deploy.ros.RosBridge, tested
without ROS (tests/test_ros_bridge.py); this file is only the rclpy wiring, run in tests/test_ros2_node.py
against stand-ins for rclpy, tf2_ros and the message packages, and in tests/test_ros2_live.py on a real
rclpy (the ROS 2 wheels on PyPI, without tf2_ros: people in the fixed frame): docs/deploy.md.
"""

from __future__ import annotations

import importlib

import rclpy
from geometry_msgs.msg import Point
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.time import Time
from visualization_msgs.msg import Marker, MarkerArray

from hstorch.deploy.ros import NODE_PARAMETERS, MessageTypes, node_bridge, node_camera, node_plan, pose_of, rotation_of


def message_class(name: str) -> type:
    """The class of ``package/msg/Type`` (what rosidl_runtime_py's get_message gives, without needing it:
    rclpy from pip wheels comes without)."""
    package, _, kind = name.replace("/msg/", "/").partition("/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), kind)
    except (ImportError, AttributeError):
        raise SystemExit(f"hst: no message type {name!r} here (is its package installed and importable?)") from None


class HSTNode(Node):
    def __init__(self) -> None:
        super().__init__("hst")
        p = {name: self.declare_parameter(name, default).value for name, default in NODE_PARAMETERS.items()}
        self.bridge = node_bridge(p)
        self.fixed = p["fixed_frame"]
        self.types = MessageTypes(Marker=Marker, MarkerArray=MarkerArray, Point=Point)
        if self.fixed:  # (tf2_ros only then: people already in a fixed frame need none)
            import tf2_ros

            self.tf, self.tf_error = tf2_ros.Buffer(), tf2_ros.TransformException
            self.listener = tf2_ros.TransformListener(self.tf, self)
        self.pub = self.create_publisher(MarkerArray, "~/markers", 1)
        self.people_pub = self.create_publisher(MarkerArray, "~/people", 1) if p["publish_people"] else None
        self.create_subscription(message_class(p["people_type"]), p["people_topic"], self.on_people, 10)
        self.get_logger().info(f"hst: {p['people_topic']} -> ~/markers ({p['checkpoint'] or p['pretrained']})")
        self.poser = None
        if p["image_topic"]:
            self.camera(p)
        self.map, self.map_args = None, {"occupied": float(p["map_occupied"]), "spacing": float(p["map_spacing"])}
        if p["map_topic"] and not self.bridge.predictor.wants_scene_points:
            self.get_logger().warning("hst: the model reads no scene points; map_topic is not used")
        elif p["map_topic"]:  # a map server's: latched (transient local), sent once to each new subscriber
            from rclpy.qos import DurabilityPolicy, QoSProfile

            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.create_subscription(message_class("nav_msgs/msg/OccupancyGrid"), p["map_topic"], self.on_map,
                                     latched)
        self.plan = node_plan(p)
        if self.plan is not None:  # the chance of a collision on the robot's plan, at each forecast
            from std_msgs.msg import Float32, Float32MultiArray

            self.Float32, self.Float32MultiArray = Float32, Float32MultiArray
            self.risk_pub = self.create_publisher(Float32, "~/collision_risk", 1)
            self.steps_pub = self.create_publisher(Float32MultiArray, "~/collision_steps", 1)
            self.create_subscription(message_class("nav_msgs/msg/Path"), self.plan[0], self.on_plan, 1)

    def on_plan(self, msg) -> None:  # noqa: ANN001
        """A planner's path for the robot: scored against each forecast from now on, put in the fixed
        frame by tf at its stamp."""
        frame, pose = msg.header.frame_id.lstrip("/"), None
        if self.fixed and frame and frame != self.fixed and msg.poses:
            tf = self.lookup(frame, msg.header.stamp, "plan not used")
            if tf is None:
                return
            pose = pose_of(tf)
        try:
            self.bridge.on_plan(msg, pose, speed=self.plan[1])
        except ValueError as e:
            self.get_logger().warning(f"hst: plan not used: {e}", throttle_duration_sec=5.0)

    def on_map(self, msg) -> None:  # noqa: ANN001
        """A map: the predictor's static scene points from now on, put in the fixed frame by tf (the latest
        transform, followed at each people message); where tf has none yet, it waits for the next one."""
        self.map = msg
        frame, pose = msg.header.frame_id.lstrip("/"), None
        self.map_frame = frame
        if self.fixed and frame and frame != self.fixed:
            try:
                tf = self.tf.lookup_transform(self.fixed, frame, Time())
            except self.tf_error as e:
                self.get_logger().warning(f"hst: no transform {frame} -> {self.fixed} yet, the map waits: {e}",
                                          throttle_duration_sec=5.0)
                return
            pose = pose_of(tf)
        self.map = None
        try:
            n = self.bridge.on_map(msg, pose, **self.map_args)
        except ValueError as e:
            self.get_logger().warning(f"hst: map not used: {e}")
            return
        self.get_logger().info(f"hst: {n} scene points from the map ({frame or 'no frame'})")

    def camera(self, p: dict) -> None:
        """Keypoints from a camera for a model that reads them: pose_people people per image, pose_hz
        images a second (BlazePose takes 33 to 48 ms a crop on two CPU cores)."""
        camera = node_camera(p, self.bridge)
        if isinstance(camera, str):
            self.get_logger().warning(camera)
            return
        from hstorch.pose.bag import camera_matrix

        (self.poser, info), self.camera_matrix, self.k = camera, camera_matrix, None
        self.pose_every, self.posed_at = 1.0 / float(p["pose_hz"]), -float("inf")
        self.create_subscription(message_class("sensor_msgs/msg/CameraInfo"), info, self.on_info, 1)
        self.create_subscription(message_class(p["image_type"]), p["image_topic"], self.on_image, 1)
        self.get_logger().info(f"hst: keypoints from {p['image_topic']} ({info})")

    def on_info(self, msg) -> None:  # noqa: ANN001
        self.k = self.camera_matrix(msg)

    def on_image(self, msg) -> None:  # noqa: ANN001
        stamp = Time.from_msg(msg.header.stamp)
        seconds = stamp.nanoseconds * 1e-9 if hasattr(stamp, "nanoseconds") else float(stamp)
        if self.k is None or seconds - self.posed_at < 0.9 * self.pose_every:  # (a tenth for the stamps' jitter)
            return
        tf = self.lookup(msg.header.frame_id, msg.header.stamp)  # the camera's optical frame, at the image
        if tf is None:
            return
        t = tf.transform.translation
        self.bridge.on_image(msg, self.k, rotation_of(tf.transform.rotation), (t.x, t.y, t.z), self.poser)
        self.posed_at = seconds

    def lookup(self, frame: str, stamp, then: str = ""):  # noqa: ANN001, ANN201
        """The pose of ``frame`` in the fixed frame at ``stamp`` (a message's); None (and a warning) where tf
        has none."""
        try:
            return self.tf.lookup_transform(self.fixed, frame, Time.from_msg(stamp), timeout=Duration(seconds=0.05))
        except self.tf_error as e:
            self.get_logger().warning(f"hst: no transform {frame} -> {self.fixed}{', ' + then if then else ''}: {e}",
                                      throttle_duration_sec=5.0)
            return None

    def on_people(self, msg) -> None:  # noqa: ANN001
        if self.map is not None:  # a map that tf could not place yet
            self.on_map(self.map)
        elif self.bridge.map_needs_tf:  # the map frame as tf has it now (localisation corrects map -> odom)
            try:
                self.bridge.move_map(pose_of(self.tf.lookup_transform(self.fixed, self.map_frame, Time())))
            except self.tf_error:
                pass  # (the map stays where it was)
        pose = None
        header = self.bridge.header(msg)  # (a MarkerArray's is its markers')
        if header is None:
            self.get_logger().warning(f"hst: a {type(msg).__name__} without a header: frame skipped",
                                      throttle_duration_sec=5.0)
            return
        if self.fixed and header.frame_id and header.frame_id != self.fixed:
            tf = self.lookup(header.frame_id, header.stamp)  # the people's frame when they were seen
            if tf is None:
                return
            pose = pose_of(tf)
        try:
            markers = self.bridge.forecast_markers(msg, self.types, robot_pose=pose, fixed_frame=self.fixed or None,
                                                   stamp=header.stamp)
        except (ValueError, RuntimeError) as e:  # a bad detection (NaN position, duplicate id, time going
            # backwards), people in another frame than the map's, or no map yet
            self.get_logger().warning(f"hst: frame skipped: {e}", throttle_duration_sec=5.0)
            return
        self.pub.publish(markers)
        if self.people_pub is not None:
            self.people_pub.publish(self.bridge.people_markers(self.types, stamp=header.stamp))
        risk = self.bridge.collision(self.plan[2]) if self.plan is not None else None
        if risk is not None:
            self.risk_pub.publish(self.Float32(data=float(risk.worst)))
            self.steps_pub.publish(self.Float32MultiArray(data=[float(x) for x in risk.anyone]))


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
