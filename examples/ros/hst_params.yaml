# Every parameter of the hst ROS nodes, at its default (hstorch.deploy.ros.NODE_PARAMETERS). Copy it, edit
# what your robot needs, and give it to the node:
#
#   ROS 2:  python3 scripts/ros2_node.py --ros-args --params-file my_hst_params.yaml
#   ROS 1:  the same names as the node's private parameters; in a launch file of your package:
#           <node pkg="your_pkg" type="ros1_node.py" name="hst"><rosparam file="$(find your_pkg)/hst.yaml"/></node>
#           with only the mapping under ros__parameters in that file (ROS 1 reads message types as
#           package/Type, and package/msg/Type the same).
#
# ROS 2 holds each parameter to its default's type: write a float with its decimal point (15.0, not 15).
/**:
  ros__parameters:
    # The model: a shipped one (`hst models`) or your own run (a run folder or a .safetensors file).
    pretrained: eth_ucy-zara1
    checkpoint: ""                    # when set, used instead of pretrained
    # The tracker's people: any type `hst data convert` reads from bags (people_msgs/msg/People,
    # spencer_tracking_msgs/msg/TrackedPersons, visualization_msgs/msg/MarkerArray, ...).
    people_topic: /people           # the topic
    people_type: people_msgs/msg/People   # and its type
    marker_ns: ""                     # people published as a MarkerArray: the namespace of their markers
    # The frame the people are predicted in (odom, map). Set it when the people come in the robot's frame:
    # their frame's pose in it is looked up in tf at each message's stamp. Empty: the people's own frame.
    fixed_frame: ""
    modes: 3                          # the likeliest modes drawn for each person on ~/markers
    publish_people: false             # also ~/people: the people as the predictor holds them, with skeletons
    # A model that reads keypoints (crowd-keypoints, crowd-pose): a camera to pose the people in view.
    image_topic: ""                   # sensor_msgs Image or CompressedImage; needs fixed_frame and the pose extra
    image_type: sensor_msgs/msg/Image     # or sensor_msgs/msg/CompressedImage
    camera_info_topic: ""             # empty: the image topic's sibling camera_info
    pose_people: 3                    # at most this many people posed per image, the nearest first
    pose_hz: 2.0                      # at most this many images posed a second
    # A model that reads static scene points (crowd-position-walls): a file of them in fixed_frame
    # (x, y columns; a .npy [P, 2]; or a map's .yaml as map_saver writes it), or a map topic.
    scene_points: ""
    map_topic: ""                     # a nav_msgs/msg/OccupancyGrid (a map server's or a SLAM node's)
    map_occupied: 0.65                # cells occupied above this probability are walls
    map_spacing: 0.25                 # metres between scene points (a point per square of this side)
    scene_radius: 0.0                 # metres around the people whose points reach the model; 0.0: the model's own
    # The chance of a collision on the robot's plan, published on ~/collision_risk (std_msgs/msg/Float32: the
    # largest over the future steps of the chance that anyone is within collision_radius) and
    # ~/collision_steps (std_msgs/msg/Float32MultiArray: that chance at each future step, NaN past the plan).
    plan_topic: ""                    # a nav_msgs/msg/Path (a planner's plan; in fixed_frame or found in tf)
    plan_speed: 0.5                   # m/s along a plan whose poses carry no increasing stamps
    collision_radius: 0.6             # metres between the robot's centre and a person's: a collision
    collision_map: ""                 # hst calibrate --collision-map's JSON, fitted on recordings of the place: the
                                      # chances mapped through it ("": the mixtures' own)
