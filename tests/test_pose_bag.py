"""`hst pose --bag`: the bag's tracked people found in its camera images through /tf, one crop each.

The images are drawn here: each person a block of grey level 40 * id where a pinhole camera, posed from the
robot's true path (not from the bag's /tf), sees their body. A stand-in estimator reads the grey level at
the centre of each crop and returns a skeleton facing the camera whose size tells that id: the person found
in a crop must be the row's own, and the head yaw (after the crop's ray and the camera's rotation from /tf)
must point back at the camera. No pose extra needed.
"""

import json
import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from bag_writer import T0, Bag  # noqa: E402

from hstorch.cli import main  # noqa: E402
from hstorch.data.schema import KEYPOINT_COLUMNS, DataFormatError, Recording  # noqa: E402
from hstorch.pose.bag import add_keypoints_from_bag, decode_image, info_topic, person_boxes  # noqa: E402
from hstorch.pose.extract import LEVEL_CAMERA_TO_WORLD, PoseEstimator  # noqa: E402

K = np.array([[350.0, 0.0, 320.0], [0.0, 350.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
PITCH = 0.15  # the camera looks down this much (rad)
MOUNT = (0.2, 0.0, 1.3)  # camera_link on base_footprint
OPTICAL = LEVEL_CAMERA_TO_WORLD  # camera_link -> its optical frame (x right, y down, z forward)


def robot(t: float) -> tuple[float, float, float]:
    """x, y, yaw of base_footprint in odom: driving and swaying."""
    return (0.5 * t, 0.0, 0.3 * math.sin(0.5 * t))


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


REAR = (-0.2, 0.0, 1.3)  # a second camera, looking back


def camera(t: float, rear: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The optical frame's rotation and origin in odom at ``t``, from the robot's true path."""
    x, y, yaw = robot(t)
    r_base = rot_z(yaw)
    if rear:
        return r_base @ rot_z(math.pi) @ rot_y(PITCH) @ OPTICAL, np.array([x, y, 0.0]) + r_base @ np.array(REAR)
    return r_base @ rot_y(PITCH) @ OPTICAL, np.array([x, y, 0.0]) + r_base @ np.array(MOUNT)


def people(t: float) -> dict[int, tuple[float, float]]:
    """Where each person stands in odom at ``t``: 1 and 6 ahead in view, 2 straight behind 1 as the camera
    sees it (hidden), 3 behind the robot, 4 off to the side (out of view), 5 far away (too small)."""
    _, c = camera(t)
    p1 = np.array([5.0 + 0.3 * t, 1.2 - 0.2 * t])
    p2 = c[:2] + 1.6 * (p1 - c[:2])
    return {1: tuple(p1), 2: tuple(p2), 3: (0.5 * t - 3.0, 0.3), 4: (0.5 * t + 1.0, 6.0), 5: (45.0, -1.0),
            6: (6.0 + 0.2 * t, -1.4)}


def draw(t: float, rear: bool = False, k: np.ndarray = K) -> np.ndarray:
    """The camera's image at ``t``: far people first, so a nearer one covers them."""
    img = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    r, c = camera(t, rear)
    ps = people(t)
    for i in sorted(ps, key=lambda i: -np.hypot(*(np.array(ps[i]) - c[:2]))):
        x, y = ps[i]
        pts = np.array([[x, y, z] for z in (0.3, 1.5)])  # the body's axis, knees to shoulders
        cam = (pts - c) @ r
        if (cam[:, 2] < 0.5).any():
            continue
        uv = cam[:, :2] / cam[:, 2:] @ k[:2, :2].T + k[:2, 2]
        half = 0.15 * k[0, 0] / cam[:, 2].mean()
        u0, u1 = int(max(uv[:, 0].mean() - half, 0)), int(min(uv[:, 0].mean() + half, SIZE[0]))
        v0, v1 = int(max(uv[:, 1].min(), 0)), int(min(uv[:, 1].max(), SIZE[1]))
        if u1 > u0 and v1 > v0:
            img[v0:v1, u0:u1] = 40 * i
    return img


class StandIn(PoseEstimator):
    """BlazePose's place: the crop's centre grey level tells the id; the skeleton faces the camera."""

    def __init__(self, min_confidence: float = 0.5) -> None:  # no mediapipe
        self.min_confidence = min_confidence
        self.seen: list[int] = []

    def close(self) -> None:
        pass

    def estimate_one(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ident = int(round(image[image.shape[0] // 2, image.shape[1] // 2, 0] / 40))
        self.seen.append(ident)
        if ident == 0:
            return np.full((33, 3), np.nan), np.full(33, np.nan)
        pts = np.zeros((33, 3))  # the crop's camera frame: x right, y down, z away from the camera
        pts[7], pts[8] = (0.08, -0.6, 0.0), (-0.08, -0.6, 0.0)  # ears
        pts[2], pts[5] = (0.03, -0.62, -0.08), (-0.03, -0.62, -0.08)  # eyes: towards the camera
        pts[32] = (0.0, 0.5 + 0.05 * ident, 0.0)  # its length tells the id (rotations keep lengths)
        return pts, np.ones(33)


def write_bag(path, ros1: bool = True, encoding: str = "rgb8", compressed: str | None = None,
              images_until: float = 6.0, info: bool = True, camera_hz: float = 15.0,
              image_frame: str = "camera_color_optical_frame", mcap: bool = False) -> None:
    bag = Bag(path, ros1, mcap=mcap)
    bag.transform(T0, "base_footprint", "camera_link", MOUNT, rot_y(PITCH), static=True)
    bag.transform(T0, "camera_link", "camera_color_optical_frame", (0.0, 0.0, 0.0), OPTICAL, static=True)
    for k in range(0, 8 * 50 + 1):  # /tf at 50 Hz
        t = k / 50
        x, y, yaw = robot(t)
        bag.transform(T0 + t, "odom", "base_footprint", (x, y, 0.0), rot_z(yaw))
    for k in range(0, 8 * 10):  # people at 10 Hz, 3 ms off the 0.1 s grid
        t = 0.1 * k + 0.003
        bag.people("/people", T0 + t, "odom", list(people(t).items()))
    for k in range(0, int(images_until * camera_hz)):  # the camera
        t = k / camera_hz + 0.011
        if info:
            bag.camera_info("/camera/color/camera_info", T0 + t, "camera_color_optical_frame", K, SIZE)
        bag.image("/camera/color/image_raw" + ("/compressed" if compressed else ""), T0 + t, image_frame, draw(t),
                  encoding=encoding, compressed=compressed)
    bag.close()


def check(rec: Recording, est: StandIn, rear: tuple = ()) -> pd.DataFrame:
    """Every pose found is the row's own person's, facing the camera (the rear one for the ids ``rear``);
    returns the rows with their result."""
    df = rec.tracks.copy()
    kp = df[list(KEYPOINT_COLUMNS)].to_numpy(np.float64).reshape(len(df), 33, 3)
    df["found"] = np.isfinite(kp).all((1, 2))
    ident = (np.linalg.norm(kp[:, 32], axis=-1) - 0.5) / 0.05
    f = df["found"].to_numpy()
    np.testing.assert_allclose(ident[f], df["agent_id"].to_numpy(np.float64)[f], atol=1e-6)
    # the head yaw points from the person back at the camera (the camera at the row's stamp)
    t = df["timestamp"].to_numpy() - T0
    towards = np.array([math.atan2(*(camera(s, i in rear)[1][:2] - (x, y))[::-1])
                        for s, x, y, i in zip(t, df["x"], df["y"], df["agent_id"], strict=True)])
    err = np.angle(np.exp(1j * (df["head_yaw"].to_numpy() - towards)))
    assert np.abs(err[f]).max() < math.radians(3)
    assert np.isnan(df["head_yaw"].to_numpy()[~f]).all()
    assert 0 not in est.seen  # no crop missed its person
    return df


@pytest.mark.parametrize(("ros1", "encoding", "compressed", "mcap"),
                         [(True, "rgb8", None, False), (False, "bgr8", None, False), (False, "rgb8", "png", False),
                          (False, "rgb8", "jpeg", True)])
def test_people_get_their_own_pose_from_a_moving_camera(tmp_path, ros1, encoding, compressed, mcap):
    """ROS 1 and ROS 2 (sqlite3, MCAP), raw and compressed images (PNG; JPEG, whose grey levels are near
    enough to tell the ids)."""
    path = tmp_path / ("drive.bag" if ros1 else "drive")
    write_bag(path, ros1, encoding, compressed, mcap=mcap)
    est = StandIn()
    topic = "/camera/color/image_raw" + ("/compressed" if compressed else "")
    rec = add_keypoints_from_bag(path, topic, progress=False, estimator=est)
    df = check(rec, est)
    found = df.groupby("agent_id")["found"].mean()
    no_image = df["timestamp"] - T0 > 6.0 + 1 / 15  # the camera stopped at 6 s
    assert df.loc[~no_image].groupby("agent_id")["found"].mean()[[1, 6]].min() > 0.95
    assert found[[2, 3, 4, 5]].max() == 0 and not df.loc[no_image, "found"].any()
    why = rec.meta["pose"]["without_crop"]
    assert why["no image"] == no_image.sum()
    assert why["behind"] >= 50 and why["outside"] >= 50 and why["small"] >= 50 and why["occluded"] >= 50
    assert rec.meta["pose"]["crops"] == len(est.seen) == df["found"].sum()
    assert rec.meta["frame"] == "odom" and len(rec.meta["robot"]["x"]) > 0


def test_several_cameras_each_row_takes_its_best_view(tmp_path):
    """A front camera, a rear one and a wide-angle one beside the front (half the focal length: the same
    people at half the size): the person behind the robot gets a pose from the rear camera, the people
    ahead from the front camera (their larger boxes), and the rows say which."""
    wide_k = K * np.array([[0.5], [0.5], [1.0]]) + np.array([[0, 0, 160], [0, 0, 120], [0, 0, 0]])
    path = tmp_path / "three.bag"
    write_bag(path, images_until=3.0)
    bag = Bag(tmp_path / "more.bag", True)  # the rear and wide cameras, in a second bag read with the first
    bag.transform(T0, "base_footprint", "rear_link", REAR, rot_z(math.pi) @ rot_y(PITCH), static=True)
    bag.transform(T0, "rear_link", "rear_optical", (0.0, 0.0, 0.0), OPTICAL, static=True)
    bag.transform(T0, "base_footprint", "wide_link", MOUNT, rot_y(PITCH), static=True)
    bag.transform(T0, "wide_link", "wide_optical", (0.0, 0.0, 0.0), OPTICAL, static=True)
    for j in range(45):
        t = j / 15 + 0.02
        bag.camera_info("/rear/camera_info", T0 + t, "rear_optical", K, SIZE)
        bag.image("/rear/image_raw", T0 + t, "rear_optical", draw(t, rear=True))
        bag.camera_info("/wide/camera_info", T0 + t, "wide_optical", wide_k, SIZE)
        bag.image("/wide/image_raw", T0 + t, "wide_optical", draw(t, k=wide_k))
    bag.close()
    merged = tmp_path / "merged.bag"
    _merge(path, tmp_path / "more.bag", merged)
    est = StandIn()
    topics = ["/camera/color/image_raw", "/rear/image_raw", "/wide/image_raw"]
    rec = add_keypoints_from_bag(merged, topics, progress=False, estimator=est)
    df = check(rec, est, rear=(3,))
    cams = rec.meta["pose"]["cameras"]
    ahead = int(df[df.agent_id.isin([1, 6])]["found"].sum())
    assert ahead > 50 and cams["/camera/color/image_raw"]["rows"] == ahead
    assert cams["/rear/image_raw"]["rows"] == df[df.agent_id == 3]["found"].sum() > 20
    assert cams["/wide/image_raw"]["rows"] == 0 and cams["/wide/image_raw"]["crops"] == 0
    with pytest.raises(ValueError, match="one camera-info topic per image topic"):
        add_keypoints_from_bag(merged, topics, camera_info_topic=["/rear/camera_info"], estimator=est)


def _merge(a, b, out) -> None:
    """One ROS 1 bag of two (their connections and messages), with rosbags."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    with AnyReader([a, b]) as reader, Writer(out) as w:
        conns = {}
        for con in reader.connections:
            key = (con.topic, con.msgtype)
            if key not in conns:
                conns[key] = w.add_connection(con.topic, con.msgtype, msgdef=con.msgdef.data, md5sum=con.digest)
        for con, t, raw in reader.messages():
            w.write(conns[(con.topic, con.msgtype)], t, raw)


def test_a_slower_camera_gives_its_crop_to_the_rows_near_it(tmp_path):
    """A 5 Hz camera and people at 10 Hz: a person gets one crop per image, and the rows within
    ``max_offset`` of that image share its pose."""
    write_bag(tmp_path / "slow.bag", camera_hz=5.0)
    est = StandIn()
    rec = add_keypoints_from_bag(tmp_path / "slow.bag", "/camera/color/image_raw", progress=False, estimator=est)
    df = check(rec, est)
    assert rec.meta["pose"]["crops"] == 2 * rec.meta["pose"]["images"] == len(est.seen)
    assert df["found"].sum() > 1.5 * rec.meta["pose"]["crops"]
    near = add_keypoints_from_bag(tmp_path / "slow.bag", "/camera/color/image_raw", max_offset=0.05, progress=False,
                                  estimator=StandIn())
    assert near.meta["pose"]["found"] == near.meta["pose"]["crops"] == rec.meta["pose"]["crops"]


def test_hst_pose_bag_writes_the_recording_and_says_what_it_skipped(tmp_path, monkeypatch, capsys):
    import hstorch.pose.tracks as tracks

    path = tmp_path / "drive.bag"
    write_bag(path)
    monkeypatch.setattr(tracks, "PoseEstimator", StandIn)
    out = tmp_path / "pose.parquet"
    assert main(["pose", "--bag", str(path), "--image-topic", "/camera/color/image_raw", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rec = Recording.from_parquet(out)
    assert rec.has_keypoints and np.isfinite(rec.tracks["head_yaw"]).sum() == rec.meta["pose"]["found"] > 0
    assert "occluded" in text and "behind the camera" in text and str(out) in text
    check(rec, StandIn())
    # `hst data info` names the command, with the camera's topic
    assert main(["data", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"hst pose --bag {path} --image-topic /camera/color/image_raw --out" in out
    assert ("camera: frame camera_color_optical_frame (in /tf), CameraInfo on /camera/color/camera_info"
            in out)
    assert "15.00 Hz  sensor_msgs/msg/Image" in out  # its own rate, though it stops 2 s before the bag ends
    # the same rows and positions as the bag's reader gives
    from hstorch.data.rosbag import read_rosbag

    pd.testing.assert_frame_equal(read_rosbag(path).tracks[["timestamp", "agent_id", "x", "y"]],
                                  rec.tracks[["timestamp", "agent_id", "x", "y"]])


def test_hst_pose_bag_preview_draws_the_boxes_without_the_pose_extra(tmp_path, capsys):
    """--preview without --out: the boxes on some images, to check the camera and /tf before a long run;
    no estimator is made (the pose extra is not installed in this environment)."""
    from PIL import Image

    path = tmp_path / "drive.bag"
    write_bag(path)
    args = ["pose", "--bag", str(path), "--image-topic", "/camera/color/image_raw", "--preview", str(tmp_path / "p")]
    assert main([*args, "--preview-count", "4"]) == 0
    text = capsys.readouterr().out
    pics = sorted((tmp_path / "p").glob("*.png"))
    assert len(pics) == 4 and "4 pictures of the boxes" in text and "Add --out" in text
    assert "122 crops of 61 images" in text and "61 occluded by a nearer person" in text
    with Image.open(pics[0]) as im:
        assert im.size[0] > 600
    # with --out too, the pictures come after the estimates (a stand-in for BlazePose)
    import hstorch.pose.tracks as tracks

    mp = pytest.MonkeyPatch()
    mp.setattr(tracks, "PoseEstimator", StandIn)
    try:
        assert main([*args, "--out", str(tmp_path / "o.parquet"), "--preview", str(tmp_path / "q")]) == 0
    finally:
        mp.undo()
    assert len(list((tmp_path / "q").glob("*.png"))) == 6 and "6 pictures" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--out .* or --preview"):
        main(["pose", "--bag", str(path), "--image-topic", "/camera/color/image_raw"])


def test_hst_pose_bag_on_a_folder_of_bags(tmp_path, monkeypatch, capsys):
    """A folder of bags (ROS 1 files, a ROS 2 folder): one output file each under --out, at the bag's
    place; a bag without the camera is reported, and the others are still posed."""
    import hstorch.pose.tracks as tracks

    monkeypatch.setattr(tracks, "PoseEstimator", StandIn)
    logs = tmp_path / "logs"
    (logs / "day2").mkdir(parents=True)
    write_bag(logs / "a.bag", images_until=1.0)
    write_bag(logs / "day2" / "b", ros1=False, images_until=1.0)
    bag = Bag(logs / "nocam.bag", True)
    bag.people("/people", T0, "odom", [(1, (3.0, 0.0))])
    bag.close()
    args = ["pose", "--bag", str(logs), "--image-topic", "/camera/color/image_raw"]
    with pytest.raises(SystemExit, match="2 of 3 bags done; 1 could not be.*nocam.bag"):
        main([*args, "--out", str(tmp_path / "poses"), "--preview", str(tmp_path / "pics")])
    err = capsys.readouterr().err
    assert "no topic /camera/color/image_raw" in err
    for name in ("a.parquet", "day2/b.parquet"):
        rec = Recording.from_parquet(tmp_path / "poses" / name)
        assert rec.meta["pose"]["found"] > 0
    assert sorted(p.name for p in (tmp_path / "pics").iterdir()) == ["a", "day2"]
    assert list((tmp_path / "pics" / "day2" / "b").glob("*.png"))
    with pytest.raises(SystemExit, match="folder their Parquet files go to"):
        main([*args, "--out", str(tmp_path / "one.parquet")])


def test_missing_camera_info_or_tf_is_named(tmp_path, capsys):
    path = tmp_path / "noinfo.bag"
    write_bag(path, info=False, images_until=1.0)
    with pytest.raises(DataFormatError, match="camera-info-topic"):
        add_keypoints_from_bag(path, "/camera/color/image_raw", progress=False, estimator=StandIn())
    (tmp_path / "cam.json").write_text(json.dumps({"intrinsics": K.tolist()}))
    rec = add_keypoints_from_bag(path, "/camera/color/image_raw", camera=tmp_path / "cam.json", progress=False,
                                 estimator=StandIn())
    assert rec.meta["pose"]["found"] > 0
    (tmp_path / "pose.json").write_text(json.dumps({"intrinsics": K.tolist(), "camera_to_world": np.eye(3).tolist()}))
    with pytest.raises(DataFormatError, match="from /tf"):
        add_keypoints_from_bag(path, "/camera/color/image_raw", camera=tmp_path / "pose.json", estimator=StandIn())
    with pytest.raises(DataFormatError, match="image topics: /camera/color/image_raw"):
        add_keypoints_from_bag(path, "/camera/image", estimator=StandIn())
    with pytest.raises(DataFormatError, match="not images"):
        add_keypoints_from_bag(path, "/people", estimator=StandIn())
    # images in a frame /tf does not know
    bag = Bag(tmp_path / "notf.bag", True)
    bag.people("/people", T0, "odom", [(1, (3.0, 0.0))])
    bag.camera_info("/cam/camera_info", T0, "cam", K, SIZE)
    bag.image("/cam/image_raw", T0, "cam", np.zeros((480, 640, 3), np.uint8))
    bag.close()
    with pytest.raises(DataFormatError, match="frame 'cam'.*record /tf_static"):
        add_keypoints_from_bag(tmp_path / "notf.bag", "/cam/image_raw", estimator=StandIn())
    assert main(["data", "info", str(tmp_path / "notf.bag")]) == 0
    assert "camera: frame cam (not in /tf: hst pose --bag cannot place it)" in capsys.readouterr().out


def test_images_stamped_with_the_camera_link_not_its_optical_frame(tmp_path, caplog):
    """A driver that stamps its images with ``camera_link`` (x forward): a warning names the optical child
    frame, and --camera-frame puts the boxes back on the people."""
    path = tmp_path / "link.bag"
    write_bag(path, images_until=2.0, image_frame="camera_link")
    with caplog.at_level("WARNING"):
        wrong = add_keypoints_from_bag(path, "/camera/color/image_raw", progress=False, estimator=StandIn())
    assert "--camera-frame camera_color_optical_frame" in caplog.text
    assert wrong.meta["pose"]["found"] == 0  # the camera taken as looking up: nobody in view
    est = StandIn()
    right = add_keypoints_from_bag(path, "/camera/color/image_raw", camera_frame="camera_color_optical_frame",
                                   progress=False, estimator=est)
    check(right, est)
    assert right.meta["pose"]["found"] == 2 * right.meta["pose"]["images"] > 0


def test_a_depth_topic_is_refused_before_any_pose_is_run(tmp_path):
    bag = Bag(tmp_path / "depth.bag", True)
    bag.people("/people", T0, "odom", [(1, (3.0, 0.0))])
    T = bag.T
    msg = T("sensor_msgs/msg/Image")(header=bag.header(T0, "cam"), height=4, width=4, encoding="16UC1",
                                     is_bigendian=0, step=8, data=np.zeros(32, np.uint8))
    bag.write("/camera/depth/image_raw", "sensor_msgs/msg/Image", msg, T0)
    bag.close()
    with pytest.raises(DataFormatError, match="topic /camera/depth/image_raw: image encoding '16UC1'.*depth"):
        add_keypoints_from_bag(tmp_path / "depth.bag", "/camera/depth/image_raw", estimator=StandIn())


def test_decode_image_reads_encodings_and_padded_rows():
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)

    def msg(px, enc, pad=3):
        h, w = px.shape[:2]
        c = px.shape[2] if px.ndim == 3 else 1
        data = np.zeros((h, w * c + pad), np.uint8)
        data[:, :w * c] = px.reshape(h, -1)
        return SimpleNamespace(height=h, width=w, encoding=enc, step=w * c + pad, data=data.reshape(-1))

    assert np.array_equal(decode_image(msg(rgb, "rgb8"), "sensor_msgs/msg/Image"), rgb)
    assert np.array_equal(decode_image(msg(rgb[..., ::-1], "bgr8"), "sensor_msgs/msg/Image"), rgb)
    rgba = np.concatenate([rgb, np.zeros_like(rgb[..., :1])], -1)
    assert np.array_equal(decode_image(msg(rgba, "rgba8"), "sensor_msgs/msg/Image"), rgb)
    grey = decode_image(msg(rgb[..., 0], "mono8"), "sensor_msgs/msg/Image")
    assert grey.shape == (5, 7, 3) and np.array_equal(grey[..., 2], rgb[..., 0])
    with pytest.raises(ValueError, match="16UC1.*depth"):
        decode_image(msg(rgb[..., 0], "16UC1"), "sensor_msgs/msg/Image")
    short = msg(rgb, "rgb8")
    short.data = short.data[:-10]
    with pytest.raises(ValueError, match="bytes"):
        decode_image(short, "sensor_msgs/msg/Image")
    import array

    for kind in (bytes, array.array):  # a live rospy message's data, a live rclpy message's
        live = msg(rgb[..., ::-1], "bgr8")
        live.data = bytes(live.data) if kind is bytes else array.array("B", live.data.tobytes())
        assert np.array_equal(decode_image(live, "sensor_msgs/msg/Image"), rgb)


def test_person_boxes_geometry():
    """A person 5 m straight ahead of a level camera 1 m up: a box 1.8 m * f / 5 m tall, centred across;
    behind, beside and far people and one hidden by a nearer one are told apart."""
    r = LEVEL_CAMERA_TO_WORLD
    xy = np.array([[5.0, 0.0], [-3.0, 0.0], [1.0, 6.0], [80.0, 0.0], [9.0, 0.1]])
    boxes, why = person_boxes(xy, 0.0, r, np.array([0.0, 0.0, 1.0]), K, SIZE, height=1.8, radius=0.3)
    assert why.tolist() == ["", "behind", "outside", "small", "occluded"]
    u0, v0, u1, v1 = boxes[0]
    assert (u0 + u1) / 2 == pytest.approx(320, abs=0.5)
    # the top and bottom: the cylinder's near edge (4.7 m) sets them
    assert v1 == pytest.approx(240 + 350 * 1.0 / 4.7, abs=0.5) and v0 == pytest.approx(240 - 350 * 0.8 / 4.7, abs=0.5)
    assert info_topic("/cam/color/image_raw/compressed") == "/cam/color/camera_info"


def test_hst_pose_says_which_inputs_go_together(tmp_path):
    bag = str(tmp_path / "drive.bag")
    cases = [(["--bag", bag, "--tracks", "t.csv", "--images", "."], "not both"),
             (["--bag", bag], "--image-topic T"),
             (["--images", "."], "--tracks missing"),
             ([], "--tracks and --images missing"),
             (["--tracks", "t.csv", "--images", ".", "--image-topic", "/cam"], "--image-topic go with --bag"),
             (["--tracks", "t.csv", "--images", ".", "--preview", "p"], "--preview go with --bag")]
    for extra, said in cases:
        with pytest.raises(SystemExit, match=said):
            main(["pose", *extra, "--out", str(tmp_path / "o.parquet")])
    with pytest.raises(SystemExit, match="--out missing"):
        main(["pose", "--tracks", "t.csv", "--images", "."])


def test_online_the_bridge_gives_a_keypoint_model_the_cameras_poses():
    """RosBridge.on_image with CameraKeypoints: people published in base_link by the driving robot, its
    camera's images between the messages. A model that reads keypoints gets each person in view posed (their
    own skeleton, in the fixed frame's axes, facing the camera), the two nearest only with max_people=2, and
    no keypoints for those hidden, behind, out of view or too far."""
    import torch
    from bag_writer import typestore
    from test_ros_bridge import people as people_msg

    from hstorch import Predictor
    from hstorch.deploy.ros import RosBridge
    from hstorch.models.hst import HumanSceneTransformer
    from hstorch.models.hst.config import PRESETS
    from hstorch.pose.online import CameraKeypoints
    from hstorch.pose.skeleton import head_yaw_from_keypoints

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0,
                                     features=["position", "keypoints", "head_yaw"])
    bridge = RosBridge(Predictor(HumanSceneTransformer(cfg).eval(), dt=0.4))
    poser = CameraKeypoints(max_people=2, estimator=StandIn())
    ts = typestore(True)
    posed = []
    for k in range(48):  # people at 10 Hz, an image after every fourth message
        t = 0.1 * k + 0.003
        x0, y0, yaw = robot(t)
        c, s = math.cos(yaw), math.sin(yaw)
        seen = {i: (c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)) for i, (x, y) in people(t).items()}
        bridge.on_people(people_msg(ts, T0 + t, "base_link", seen), robot_pose=(x0, y0, yaw))
        if k % 4:
            continue
        ti = t + 0.02
        img = draw(ti)
        sec = math.floor(T0 + ti)
        stamp = SimpleNamespace(sec=sec, nanosec=round((T0 + ti - sec) * 1e9))
        msg = SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id="camera_color_optical_frame"),
                              height=img.shape[0], width=img.shape[1], encoding="rgb8", step=img.shape[1] * 3,
                              data=img.reshape(-1))
        posed.append(bridge.on_image(msg, K, *camera(ti), poser=poser))
    assert posed[0] == 2 and min(posed) == 2  # 1 and 6, the two in view (2 hidden behind 1)
    ids, xy, kp, yaw = bridge.predictor.history()
    assert kp is not None
    for a, track in enumerate(ids):
        have = np.isfinite(kp[a, -1]).all()
        assert have == (track in ("1", "6")), track
        if have:
            assert (np.linalg.norm(kp[a, -1, 32]) - 0.5) / 0.05 == pytest.approx(int(track), abs=1e-4)
            cam = camera(0.1 * 45 + 0.003)[1]
            towards = math.atan2(cam[1] - xy[a, -1, 1], cam[0] - xy[a, -1, 0])
            assert abs(np.angle(np.exp(1j * (yaw[a, -1, 0] - towards)))) < math.radians(4)
            from_kp = float(head_yaw_from_keypoints(kp[a, -1][None])[0])  # the skeleton's axes: the fixed frame's
            assert abs(np.angle(np.exp(1j * (from_kp - towards)))) < math.radians(4)
    # max_people=1: only the nearer of the two
    one = CameraKeypoints(max_people=1, estimator=StandIn())
    got = one.estimate(draw(1.0), K, *camera(1.0), {i: p for i, p in people(1.0).items()})
    near = min((1, 6), key=lambda i: np.hypot(*(np.array(people(1.0)[i]) - camera(1.0)[1][:2])))
    assert list(got) == [near]


def test_hst_pose_bag_stopped_part_way_goes_on_where_it_stopped(tmp_path, monkeypatch, capsys):
    """Ctrl-C during `hst pose --bag` keeps the crops estimated so far (OUT.partial.npz); the same command
    then estimates only the others and writes what an uninterrupted run writes."""
    import hstorch.pose.tracks as tracks

    class Stops(StandIn):
        after: int | None = None
        calls = 0

        def estimate_one(self, image):  # noqa: ANN001, ANN201
            Stops.calls += 1
            if Stops.after is not None and Stops.calls > Stops.after:
                raise KeyboardInterrupt
            return super().estimate_one(image)

    path = tmp_path / "drive.bag"
    write_bag(path, images_until=3.0)
    monkeypatch.setattr(tracks, "PoseEstimator", Stops)
    monkeypatch.setattr(tracks, "CHUNK", 8)
    args = ["pose", "--bag", str(path), "--image-topic", "/camera/color/image_raw"]
    assert main([*args, "--out", str(tmp_path / "whole.parquet")]) == 0
    total = Stops.calls
    out = tmp_path / "o.parquet"
    Stops.calls, Stops.after = 0, 20
    assert main([*args, "--out", str(out)]) == 130
    assert (tmp_path / "o.parquet.partial.npz").is_file() and "goes on from there" in capsys.readouterr().err
    Stops.calls, Stops.after = 0, None
    assert main([*args, "--out", str(out)]) == 0
    assert Stops.calls == total - 16 and "resuming: 16 of" in capsys.readouterr().out  # two whole chunks kept
    pd.testing.assert_frame_equal(Recording.from_parquet(out).tracks,
                                  Recording.from_parquet(tmp_path / "whole.parquet").tracks)
    assert not (tmp_path / "o.parquet.partial.npz").exists()
