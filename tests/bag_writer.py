"""Writing ROS bags in tests (rosbags): people, /tf, camera images and their CameraInfo, ROS 1 or ROS 2."""

import io
import math

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

PERSON = """string name
geometry_msgs/Point position
geometry_msgs/Point velocity
float64 reliability
string[] tagnames
string[] tags
"""
PEOPLE = """std_msgs/Header header
people_msgs/Person[] people
"""


def typestore(ros1: bool):  # noqa: ANN201
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register({**get_types_from_msg(PERSON, "people_msgs/msg/Person"),
                 **get_types_from_msg(PEOPLE, "people_msgs/msg/People"),
                 **({} if "tf2_msgs/msg/TFMessage" in ts.fielddefs else  # not in the ROS 1 store
                    get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))})
    return ts


class Bag:
    """Writes a bag of people (and /tf) with rosbags: ROS 1 or ROS 2."""

    def __init__(self, path, ros1: bool, mcap: bool = False) -> None:
        from rosbags.rosbag2 import StoragePlugin

        self.ros1, self.ts = ros1, typestore(ros1)
        self.w = Writer1(path) if ros1 else Writer2(path, version=9, storage_plugin=(
            StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3))
        self.w.open()
        self.conns: dict[str, object] = {}
        self.seq = 0
        self.tf_type = "tf2_msgs/msg/TFMessage"

    def T(self, name):  # noqa: ANN001, ANN201, N802
        return self.ts.types[name]

    def header(self, t: float, frame: str):  # noqa: ANN201
        Time = self.T("builtin_interfaces/msg/Time")
        sec = math.floor(t)
        extra = {"seq": self.seq} if self.ros1 else {}
        self.seq += 1
        return self.T("std_msgs/msg/Header")(stamp=Time(sec=sec, nanosec=round((t - sec) * 1e9)), frame_id=frame,
                                             **extra)

    def write(self, topic: str, typ: str, msg, t: float) -> None:  # noqa: ANN001
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, typ, typestore=self.ts)
        data = (self.ts.serialize_ros1 if self.ros1 else self.ts.serialize_cdr)(msg, typ)
        self.w.write(self.conns[topic], round(t * 1e9), data)

    def people(self, topic: str, t: float, frame: str, people: list[tuple[object, tuple[float, float]]]) -> None:
        P, Point = self.T("people_msgs/msg/Person"), self.T("geometry_msgs/msg/Point")
        items = [P(name=str(i), position=Point(x=x, y=y, z=0.0), velocity=Point(x=0.0, y=0.0, z=0.0), reliability=1.0,
                   tagnames=[], tags=[]) for i, (x, y) in people]
        self.write(topic, "people_msgs/msg/People", self.T("people_msgs/msg/People")(header=self.header(t, frame),
                                                                                     people=items), t)

    def tf(self, t: float, parent: str, child: str, pose: tuple[float, ...], static: bool = False) -> None:
        x, y, z, yaw = pose if len(pose) == 4 else (pose[0], pose[1], 0.0, pose[2])
        V, Q = self.T("geometry_msgs/msg/Vector3"), self.T("geometry_msgs/msg/Quaternion")
        tr = self.T("geometry_msgs/msg/Transform")(translation=V(x=x, y=y, z=z),
                                                   rotation=Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        ts = self.T("geometry_msgs/msg/TransformStamped")(header=self.header(t, parent), child_frame_id=child,
                                                          transform=tr)
        self.write("/tf_static" if static else "/tf", self.tf_type, self.T(self.tf_type)(transforms=[ts]), t)

    def transform(self, t: float, parent: str, child: str, xyz: tuple[float, float, float], rotation: np.ndarray,
                  static: bool = False) -> None:
        """A transform with any rotation (3 x 3: the child's axes in the parent)."""
        q = quaternion(rotation)
        V, Q = self.T("geometry_msgs/msg/Vector3"), self.T("geometry_msgs/msg/Quaternion")
        tr = self.T("geometry_msgs/msg/Transform")(translation=V(x=xyz[0], y=xyz[1], z=xyz[2]),
                                                   rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))
        ts = self.T("geometry_msgs/msg/TransformStamped")(header=self.header(t, parent), child_frame_id=child,
                                                          transform=tr)
        self.write("/tf_static" if static else "/tf", self.tf_type, self.T(self.tf_type)(transforms=[ts]), t)

    def image(self, topic: str, t: float, frame: str, rgb: np.ndarray, encoding: str = "rgb8",
              compressed: str | None = None) -> None:
        """An RGB uint8 image as a sensor_msgs/Image (``encoding`` rgb8, bgr8, mono8, ...) or, with
        ``compressed`` ("png", "jpeg"), a CompressedImage."""
        if compressed is not None:
            from PIL import Image

            buf = io.BytesIO()
            Image.fromarray(rgb).save(buf, format=compressed.upper())
            msg = self.T("sensor_msgs/msg/CompressedImage")(header=self.header(t, frame), format=compressed,
                                                           data=np.frombuffer(buf.getvalue(), np.uint8))
            self.write(topic, "sensor_msgs/msg/CompressedImage", msg, t)
            return
        px = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "mono8": rgb[..., :1],
              "rgba8": np.concatenate([rgb, np.full_like(rgb[..., :1], 255)], -1)}.get(encoding, rgb)
        h, w, c = px.shape
        pad = 4  # rows padded past the pixels, as some drivers do
        data = np.zeros((h, w * c + pad), np.uint8)
        data[:, :w * c] = px.reshape(h, w * c)
        msg = self.T("sensor_msgs/msg/Image")(header=self.header(t, frame), height=h, width=w, encoding=encoding,
                                             is_bigendian=0, step=w * c + pad, data=data.reshape(-1))
        self.write(topic, "sensor_msgs/msg/Image", msg, t)

    def camera_info(self, topic: str, t: float, frame: str, k: np.ndarray, size: tuple[int, int]) -> None:
        fields = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        p = np.concatenate([np.asarray(k, np.float64), np.zeros((3, 1))], 1)
        roi = self.T("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = self.T("sensor_msgs/msg/CameraInfo")(
            header=self.header(t, frame), height=size[1], width=size[0], distortion_model="plumb_bob",
            **dict(zip(fields, (np.zeros(5), np.asarray(k, np.float64).reshape(-1), np.eye(3).reshape(-1),
                                p.reshape(-1)), strict=True)), binning_x=0, binning_y=0, roi=roi)
        self.write(topic, "sensor_msgs/msg/CameraInfo", msg, t)

    def occupancy(self, topic: str, t: float, frame: str, cells: np.ndarray, resolution: float,
                  origin: tuple[float, float, float]) -> None:
        """A nav_msgs/OccupancyGrid: ``cells`` [H, W] in percent (-1 unknown), row 0 the lowest y; ``origin``
        (x, y, yaw) the pose of cell (0, 0)'s corner in ``frame``."""
        h, w = cells.shape
        pose = self.T("geometry_msgs/msg/Pose")(
            position=self.T("geometry_msgs/msg/Point")(x=origin[0], y=origin[1], z=0.0),
            orientation=self.T("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(origin[2] / 2),
                                                               w=math.cos(origin[2] / 2)))
        header = self.header(t, frame)
        info = self.T("nav_msgs/msg/MapMetaData")(map_load_time=header.stamp, resolution=resolution, width=w,
                                                  height=h, origin=pose)
        self.write(topic, "nav_msgs/msg/OccupancyGrid", self.T("nav_msgs/msg/OccupancyGrid")(
            header=header, info=info, data=np.asarray(cells).astype(np.int8).reshape(-1)), t)

    def close(self) -> None:
        self.w.close()


T0 = 1.7e9  # stamps since the epoch, as a robot's are


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    r = np.asarray(r, np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        v = [0.0, 0.0, 0.0]
        v[i], v[j], v[k] = s / 4, (r[j, i] + r[i, j]) / s, (r[k, i] + r[i, k]) / s
        q = (*v, (r[k, j] - r[j, k]) / s)
    return tuple(float(x) for x in q)
