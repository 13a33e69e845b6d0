"""A rospy node (ROS 1): tracked people in, HST forecasts out as a MarkerArray (RViz), at the tracker's rate.

Run it where ROS 1 is set up (a sourced Noetic workspace, or Debian's packages: ``apt install
python3-rospy python3-tf2-ros python3-visualization-msgs``, and ``python3-sensor-msgs`` for a camera,
``python3-nav-msgs`` for a map), with hstorch installed in the same Python:

    python3 scripts/ros1_node.py _people_topic:=/people _people_type:=people_msgs/People \
        _fixed_frame:=odom _pretrained:=eth_ucy-zara1

Private parameters (``_name:=value`` on the command line, or ``~name`` from a launch file: the mapping of
examples/ros/hst_params.yaml in the node's ``<rosparam>``), as the ROS 2 node's (scripts/ros2_node.py):
``pretrained`` (a shipped model) or ``checkpoint`` (a run or .safetensors
file); ``people_topic`` and ``people_type`` (``package/Type``: any type ``hst data convert`` reads from
bags, a list of people each with an id and a position; its package must be importable); ``fixed_frame``:
when set, the pose of the people's frame in it is looked up in tf at each message's stamp, so that people
published in the robot's frame are predicted in the fixed frame (leave it empty for people already in
one); ``modes`` (drawn per person); ``marker_ns`` (for people published as markers); ``scene_points``:
for a model that reads static scene points, a file of them in the fixed frame (a table with x and y
columns, a .npy [P, 2], or a map's .yaml), or ``map_topic`` (nav_msgs/OccupancyGrid, with
``map_occupied``, ``map_spacing``; put in the fixed frame by tf) and ``scene_radius``, as the ROS 2
node's. Publishes
``~markers`` (visualization_msgs/MarkerArray) and, with ``publish_people`` true, ``~people`` (the people
with the camera's skeletons, as the ROS 2 node); with ``plan_topic`` (nav_msgs/Path, ``plan_speed``,
``collision_radius``, ``collision_map``), ``~collision_risk`` and ``~collision_steps`` as the ROS 2 node
(``python3-std-msgs``).

For a model that reads keypoints: ``image_topic`` (``image_type`` sensor_msgs/Image or
sensor_msgs/CompressedImage; its CameraInfo on ``camera_info_topic``, by default the sibling camera_info),
``pose_people`` and ``pose_hz``, as in the ROS 2 node (needs the pose extra and fixed_frame).

The conversions are hstorch.deploy.ros.RosBridge, shared with the ROS 2 node; tests/test_ros1_node.py runs
this node, its camera path included, against a real ROS 1 master, tf2 and rospy messages where they are
installed (docs/deploy.md).
"""

from __future__ import annotations

import roslib.message
import rospy
import tf2_ros
from geometry_msgs.msg import Point
from visualization_msgs.msg import Marker, MarkerArray

from hstorch.deploy.ros import NODE_PARAMETERS, MessageTypes, node_bridge, node_camera, node_plan, pose_of, rotation_of


def message_class(name: str) -> type:
    """The rospy class of ``package/Type`` (ROS 2's ``package/msg/Type`` read the same way)."""
    cls = roslib.message.get_message_class(name.replace("/msg/", "/"))
    if cls is None:
        raise SystemExit(f"hst: no message type {name!r} here (is its package installed and importable?)")
    return cls


class HSTNode:
    def __init__(self) -> None:
        p = {name: rospy.get_param(f"~{name}", default) for name, default in NODE_PARAMETERS.items()}
        self.bridge = node_bridge(p)
        self.fixed = p["fixed_frame"]
        self.types = MessageTypes(Marker=Marker, MarkerArray=MarkerArray, Point=Point)
        if self.fixed:
            self.tf = tf2_ros.Buffer()
            self.listener = tf2_ros.TransformListener(self.tf)
        self.pub = rospy.Publisher("~markers", MarkerArray, queue_size=1)
        self.people_pub = rospy.Publisher("~people", MarkerArray, queue_size=1) if p["publish_people"] else None
        self.poser = None
        if p["image_topic"]:
            self.camera(p)
        self.map, self.map_args = None, {"occupied": float(p["map_occupied"]), "spacing": float(p["map_spacing"])}
        if p["map_topic"] and not self.bridge.predictor.wants_scene_points:
            rospy.logwarn("hst: the model reads no scene points; map_topic is not used")
        elif p["map_topic"]:  # (a latched topic: a map server's map comes to each new subscriber)
            rospy.Subscriber(p["map_topic"], message_class("nav_msgs/OccupancyGrid"), self.on_map, queue_size=1)
        self.plan = node_plan(p)
        if self.plan is not None:  # the chance of a collision on the robot's plan, at each forecast
            from std_msgs.msg import Float32, Float32MultiArray

            self.Float32, self.Float32MultiArray = Float32, Float32MultiArray
            self.risk_pub = rospy.Publisher("~collision_risk", Float32, queue_size=1)
            self.steps_pub = rospy.Publisher("~collision_steps", Float32MultiArray, queue_size=1)
            rospy.Subscriber(self.plan[0], message_class("nav_msgs/Path"), self.on_plan, queue_size=1)
        rospy.Subscriber(p["people_topic"], message_class(p["people_type"]), self.on_people, queue_size=10)
        rospy.loginfo(f"hst: {p['people_topic']} -> ~markers ({p['checkpoint'] or p['pretrained']})")

    def camera(self, p: dict) -> None:
        """Keypoints from a camera for a model that reads them: pose_people people per image, pose_hz
        images a second (BlazePose takes 33 to 48 ms a crop on two CPU cores)."""
        camera = node_camera(p, self.bridge)
        if isinstance(camera, str):
            rospy.logwarn(camera)
            return
        from hstorch.pose.bag import camera_matrix

        (self.poser, info), self.camera_matrix, self.k = camera, camera_matrix, None
        self.pose_every, self.posed_at = 1.0 / float(p["pose_hz"]), -float("inf")
        rospy.Subscriber(info, message_class("sensor_msgs/CameraInfo"), self.on_info, queue_size=1)
        rospy.Subscriber(p["image_topic"], message_class(p["image_type"]), self.on_image, queue_size=1)
        rospy.loginfo(f"hst: keypoints from {p['image_topic']} ({info})")

    def on_info(self, msg) -> None:  # noqa: ANN001
        self.k = self.camera_matrix(msg)

    def on_image(self, msg) -> None:  # noqa: ANN001
        seconds = msg.header.stamp.to_sec()
        if self.k is None or seconds - self.posed_at < 0.9 * self.pose_every:  # (a tenth for the stamps' jitter)
            return
        tf = self.lookup(msg.header.frame_id, msg.header.stamp)  # the camera's optical frame, at the image
        if tf is None:
            return
        t = tf.transform.translation
        self.bridge.on_image(msg, self.k, rotation_of(tf.transform.rotation), (t.x, t.y, t.z), self.poser)
        self.posed_at = seconds

    def on_map(self, msg) -> None:  # noqa: ANN001
        """A map: the predictor's static scene points from now on, put in the fixed frame by tf (the latest
        transform, followed at each people message); where tf has none yet, it waits for the next one."""
        self.map = msg
        frame, pose = msg.header.frame_id.lstrip("/"), None
        self.map_frame = frame
        if self.fixed and frame and frame != self.fixed:
            tf = self.lookup(frame, rospy.Time(0), "the map waits")
            if tf is None:
                return
            pose = pose_of(tf)
        self.map = None
        try:
            n = self.bridge.on_map(msg, pose, **self.map_args)
        except ValueError as e:
            rospy.logwarn(f"hst: map not used: {e}")
            return
        rospy.loginfo(f"hst: {n} scene points from the map ({frame or 'no frame'})")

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
            rospy.logwarn_throttle(5.0, f"hst: plan not used: {e}")

    def lookup(self, frame: str, stamp: rospy.Time, then: str = ""):  # noqa: ANN201
        """The pose of ``frame`` in the fixed frame at ``stamp``; None (and a warning) where tf has none."""
        try:
            return self.tf.lookup_transform(self.fixed, frame, stamp, rospy.Duration(0.05))
        except (tf2_ros.LookupException, tf2_ros.ConnectivityException, tf2_ros.ExtrapolationException) as e:
            rospy.logwarn_throttle(5.0, f"hst: no transform {frame} -> {self.fixed}{', ' + then if then else ''}: {e}")
            return None

    def on_people(self, msg) -> None:  # noqa: ANN001
        if self.map is not None:  # a map that tf could not place yet
            self.on_map(self.map)
        elif self.bridge.map_needs_tf:  # the map frame as tf has it now (localisation corrects map -> odom)
            tf = self.lookup(self.map_frame, rospy.Time(0), "the map stays where it was")
            if tf is not None:
                self.bridge.move_map(pose_of(tf))
        pose = None
        header = self.bridge.header(msg)  # (a MarkerArray's is its markers')
        if header is None:
            rospy.logwarn_throttle(5.0, f"hst: a {type(msg).__name__} without a header: frame skipped")
            return
        frame = header.frame_id.lstrip("/")
        if self.fixed and frame and frame != self.fixed:
            tf = self.lookup(frame, header.stamp)  # the people's frame when they were seen
            if tf is None:
                return
            pose = pose_of(tf)
        try:
            markers = self.bridge.forecast_markers(msg, self.types, robot_pose=pose, fixed_frame=self.fixed or None,
                                                   stamp=header.stamp)
        except (ValueError, RuntimeError) as e:  # a bad detection (NaN position, duplicate id, time going
            # backwards), people in another frame than the map's, or no map yet
            rospy.logwarn_throttle(5.0, f"hst: frame skipped: {e}")
            return
        self.pub.publish(markers)
        if self.people_pub is not None:
            self.people_pub.publish(self.bridge.people_markers(self.types, stamp=header.stamp))
        risk = self.bridge.collision(self.plan[2]) if self.plan is not None else None
        if risk is not None:
            self.risk_pub.publish(self.Float32(data=float(risk.worst)))
            self.steps_pub.publish(self.Float32MultiArray(data=[float(x) for x in risk.anyone]))


def main() -> None:
    rospy.init_node("hst")
    HSTNode()
    rospy.spin()


if __name__ == "__main__":
    main()
