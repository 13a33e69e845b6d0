"""3-D keypoints from a real photo with the bundled BlazePose model (the ``pose`` extra).

The extra lives in its own environment (mediapipe 0.10.21 pins numpy<2); CI runs this file there with
HSTORCH_REQUIRE_POSE=1, which turns the skip into a failure so that it never passes by skipping.
"""

import json
import math
import os

import numpy as np
import pandas as pd
import pytest

from hstorch.pose.extract import LEVEL_CAMERA_TO_WORLD, PoseEstimator, ray_rotation

try:
    import mediapipe  # noqa: F401
    from skimage import data as skdata
except ImportError as e:
    if os.environ.get("HSTORCH_REQUIRE_POSE") == "1":
        raise RuntimeError(f"HSTORCH_REQUIRE_POSE=1 but the pose extra is missing: {e}") from e
    pytest.skip(f"the pose extra is not installed here ({e}); `bash scripts/test-pose.sh` runs these tests",
                allow_module_level=True)


@pytest.fixture(scope="module")
def astronaut() -> np.ndarray:
    return skdata.astronaut()  # a real photo of a person that ships inside scikit-image


@pytest.fixture(scope="module")
def estimator():
    with PoseEstimator() as est:
        yield est


def test_astronaut_landmarks_are_plausible(astronaut, estimator):
    res = estimator.estimate([astronaut])
    kp = res.keypoints[0]
    assert kp.shape == (33, 3) and np.isfinite(kp).all() and res.confidence[0] >= 0.5
    shoulders = np.linalg.norm(kp[11] - kp[12])
    assert 0.25 < shoulders < 0.55  # metres
    np.testing.assert_allclose(kp[[23, 24]].mean(0), 0, atol=0.05)  # hip-centred
    assert kp[0, 2] - kp[[23, 24], 2].mean() > 0.3  # the head is above the hips (world z up)
    assert kp[[11, 12], 2].mean() > kp[[23, 24], 2].mean() + 0.2  # and so are the shoulders
    # she faces the camera, which looks along world +x: her head points back along -x
    assert math.cos(float(res.head_yaw[0]) - math.pi) > math.cos(math.radians(45))


def test_nothing_found_is_nan(estimator):
    res = estimator.estimate([np.zeros((96, 96, 3), np.uint8), np.full((64, 80, 3), 255, np.uint8)])
    assert np.isnan(res.keypoints).all() and (res.confidence == 0).all() and np.isnan(res.head_yaw).all()


def test_low_confidence_becomes_nan(astronaut):
    with PoseEstimator(min_confidence=0.99) as strict:
        assert np.isnan(strict.estimate([astronaut]).keypoints).all()


def test_batched_over_a_sequence_and_frames(astronaut, estimator):
    crops = [astronaut, astronaut[:, ::-1].copy(), astronaut]
    res = estimator.estimate(crops)
    np.testing.assert_allclose(res.keypoints[0], res.keypoints[2], atol=1e-6)  # deterministic per crop
    # a camera turned 90 degrees to the left (looking along world +y) turns the skeleton with it
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = estimator.estimate([astronaut], camera_to_world=turn @ LEVEL_CAMERA_TO_WORLD)
    np.testing.assert_allclose(turned.keypoints[0], res.keypoints[0] @ turn.T, atol=1e-5)
    # a centred box leaves the ray unchanged; an off-centre one turns it
    K = np.array([[500.0, 0, 256], [0, 500.0, 256], [0, 0, 1]])
    np.testing.assert_allclose(ray_rotation((0, 0, 512, 512), K), np.eye(3), atol=1e-12)
    R = ray_rotation((400, 0, 512, 512), K)
    d = R @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(d / d[2], [(456 - 256) / 500, 0, 1], atol=1e-9)
    with pytest.raises(ValueError, match="RGB uint8"):
        estimator.estimate([astronaut.astype(np.float32)])


def test_hst_pose_adds_keypoints_to_a_track_table(astronaut, tmp_path, capsys):
    from PIL import Image

    from hstorch.cli import main
    from hstorch.data.schema import Recording

    images = tmp_path / "images"
    images.mkdir()
    Image.fromarray(astronaut).save(images / "000000.png")
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(images / "000001.png")
    pd.DataFrame({"timestamp": [0.0, 0.4, 0.8], "frame": [0, 1, 2], "agent_id": [7, 7, 7],
                  "x": [1.0, 1.5, 2.0], "y": [0.0, 0.0, 0.0], "image": ["000000.png", "000001.png", ""],
                  "box_u0": [0, 0, 0], "box_v0": [0, 0, 0], "box_u1": [512, 64, 64], "box_v1": [512, 64, 64]}
                 ).to_csv(tmp_path / "tracks.csv", index=False)
    (tmp_path / "camera.json").write_text(json.dumps({"intrinsics": [[500, 0, 256], [0, 500, 256], [0, 0, 1]]}))
    out = tmp_path / "with_pose.parquet"
    assert main(["pose", "--images", str(images), "--tracks", str(tmp_path / "tracks.csv"), "--out", str(out),
                 "--camera", str(tmp_path / "camera.json")]) == 0
    rec = Recording.from_parquet(out)
    kp = rec.keypoints()
    assert np.isfinite(kp[0]).all() and np.isnan(kp[1:]).all()
    assert np.isfinite(rec.tracks.head_yaw[0]) and rec.tracks.head_yaw[1:].isna().all()
    np.testing.assert_allclose(rec.tracks[["x", "y"]].to_numpy(), [[1, 0], [1.5, 0], [2, 0]])
    # a missing image is named with its line in the table
    pd.DataFrame({"timestamp": [0.0], "frame": [0], "agent_id": [1], "x": [0.0], "y": [0.0],
                  "image": ["nope.png"]}).to_csv(tmp_path / "bad.csv", index=False)
    assert main(["pose", "--images", str(images), "--tracks", str(tmp_path / "bad.csv"),
                 "--out", str(tmp_path / "x.parquet")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv, line 2, column 'image'" in err and "nope.png" in err


def test_a_box_past_the_image_edge_is_seen_through_its_clipped_crop(astronaut, tmp_path):
    """A tracker's box of someone at the edge reaches past the image: the crop is clipped, and the viewing
    ray goes through the clipped crop's centre (the box's own centre lies off what the estimator saw)."""
    from PIL import Image

    from hstorch.pose.tracks import add_keypoints

    Image.fromarray(astronaut).save(tmp_path / "a.png")
    (tmp_path / "camera.json").write_text(json.dumps({"intrinsics": [[300, 0, 256], [0, 300, 256], [0, 0, 1]]}))
    for name, u1 in (("inside", 512), ("past", 900)):
        pd.DataFrame({"timestamp": [0.0], "frame": [0], "agent_id": [1], "x": [0.0], "y": [0.0], "image": ["a.png"],
                      "box_u0": [0], "box_v0": [0], "box_u1": [u1], "box_v1": [512]}).to_csv(tmp_path / f"{name}.csv",
                                                                                           index=False)
    inside, past = (add_keypoints(tmp_path / f"{n}.csv", tmp_path, tmp_path / "camera.json", progress=False)
                    for n in ("inside", "past"))
    assert np.isfinite(inside.keypoints()).all()
    np.testing.assert_allclose(past.keypoints(), inside.keypoints(), atol=1e-6)


def test_hst_pose_keeps_the_tables_own_values_where_it_estimates_nothing(astronaut, tmp_path):
    """A row with no image, or whose crop shows nobody, keeps the head yaw and keypoints the table had."""
    from PIL import Image

    from hstorch.data.schema import KEYPOINT_COLUMNS, Recording
    from hstorch.pose.tracks import add_keypoints

    Image.fromarray(astronaut).save(tmp_path / "a.png")
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "empty.png")
    own = np.arange(99, dtype=np.float64) / 100
    df = pd.DataFrame({"timestamp": [0.0, 0.4, 0.8, 1.2], "frame": [0, 1, 2, 3], "agent_id": [3] * 4,
                       "x": [0.0, 0.4, 0.8, 1.2], "y": [0.0] * 4, "image": ["a.png", "", "empty.png", ""],
                       "head_yaw": [0.5, 0.6, 0.7, np.nan]})
    df = pd.concat([df, pd.DataFrame([own, own, own, [np.nan] * 99], columns=list(KEYPOINT_COLUMNS))], axis=1)
    df.to_csv(tmp_path / "t.csv", index=False)
    rec = add_keypoints(tmp_path / "t.csv", tmp_path, progress=False)
    yaw, kp = rec.tracks.head_yaw.to_numpy(), rec.keypoints()
    assert rec.meta["pose"]["found"] == 1 and rec.meta["pose"]["kept"] == 2
    assert yaw[0] != 0.5 and np.isfinite(yaw[0]) and not np.allclose(kp[0].ravel(), own)  # estimated
    np.testing.assert_allclose(yaw[1:3], [0.6, 0.7])  # no image; nobody in the crop: the table's own
    np.testing.assert_allclose(kp[1].ravel(), own, rtol=1e-6)
    np.testing.assert_allclose(kp[2].ravel(), own, rtol=1e-6)
    assert np.isnan(yaw[3]) and np.isnan(kp[3]).all()
    assert isinstance(rec, Recording)


def test_hst_pose_bag_finds_a_person_in_a_robots_camera(astronaut, tmp_path, capsys):
    """A ROS bag (the ros extra, installed with the pose extra by scripts/test-pose.sh): a robot turned to
    face world +y, its camera 0.9 m up; a person 6 m ahead, where the astronaut photo is pasted into the
    camera's JPEG images (at the box of a person 1.8 m wide, so that the photo keeps its shape). The real
    estimator finds her in every image, and her head yaw points back at the robot (along world -y), through
    the camera's /tf."""
    from bag_writer import T0, Bag
    from PIL import Image

    from hstorch.cli import main
    from hstorch.data.schema import Recording
    from hstorch.pose.bag import person_boxes

    k = np.array([[1000.0, 0, 640], [0, 1000.0, 480], [0, 0, 1]])
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # base_footprint in odom: facing +y
    cam_rot, cam_pos = yaw @ LEVEL_CAMERA_TO_WORLD, np.array([0.0, 0.0, 0.9])
    box, why = person_boxes(np.array([[0.0, 6.0]]), 0.0, cam_rot, cam_pos, k, (1280, 960), radius=0.9)
    assert why[0] == ""
    u0, v0, u1, v1 = (int(round(b)) for b in box[0])
    frame = np.zeros((960, 1280, 3), np.uint8)
    frame[v0:v1, u0:u1] = np.asarray(Image.fromarray(astronaut).resize((u1 - u0, v1 - v0)))
    path = tmp_path / "robot.bag"
    bag = Bag(path, True)
    bag.transform(T0, "odom", "base_footprint", (0.0, 0.0, 0.0), yaw, static=True)
    bag.transform(T0, "base_footprint", "camera", (0.0, 0.0, 0.9), LEVEL_CAMERA_TO_WORLD, static=True)
    for j in range(3):
        t = T0 + 0.1 * j
        bag.people("/people", t, "odom", [(1, (0.0, 6.0))])
        bag.camera_info("/camera/camera_info", t, "camera", k, (1280, 960))
        bag.image("/camera/image_raw/compressed", t + 0.01, "camera", frame, compressed="jpeg")
    bag.close()
    out = tmp_path / "pose.parquet"
    assert main(["pose", "--bag", str(path), "--image-topic", "/camera/image_raw/compressed", "--out", str(out)]) == 0
    assert "keypoints at 3 of 3 rows from 3 crops of 3 images" in capsys.readouterr().out
    rec = Recording.from_parquet(out)  # the default box (0.3 m wide) crops the middle of her photo: still found
    assert rec.has_keypoints and rec.meta["pose"]["found"] == 3
    for h in rec.tracks["head_yaw"]:
        assert math.cos(float(h) + math.pi / 2) > math.cos(math.radians(45))
