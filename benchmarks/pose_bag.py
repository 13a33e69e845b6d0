"""What ``hst pose --bag`` spends beside the pose estimator: reading the bag, the people, /tf, decoding the
images, projecting boxes and cropping, per crop, against BlazePose's own time per crop in the same run.

    python benchmarks/pose_bag.py [--seconds 60] [--people 10] [--image jpeg|raw]

Writes a bag (in a temporary folder) of a robot driving with a camera at 15 Hz, 640 x 480, and people at
10 Hz (the scene of ``tests/test_pose_bag.py``), then runs ``add_keypoints_from_bag`` with a stand-in
estimator that costs nothing. In the pose environment (``.venv-pose``, with the ros extra) it also times
BlazePose on crops of the astronaut photo of the same median size, and prints the ratio. Needs the ros
extra; the test helpers under ``tests/`` write the bag.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bag_writer import T0, Bag  # noqa: E402
from test_pose_bag import MOUNT, OPTICAL, PITCH, SIZE, K, StandIn, draw, robot, rot_y, rot_z  # noqa: E402

from hstorch.pose.bag import add_keypoints_from_bag  # noqa: E402


def write(path: Path, seconds: int, people: int, image: str) -> None:
    rng = np.random.default_rng(0)
    bag = Bag(path, True)
    bag.transform(T0, "base_footprint", "camera_link", MOUNT, rot_y(PITCH), static=True)
    bag.transform(T0, "camera_link", "camera_color_optical_frame", (0.0, 0.0, 0.0), OPTICAL, static=True)
    for k in range(seconds * 50 + 1):
        t = k / 50
        x, y, yaw = robot(t)
        bag.transform(T0 + t, "odom", "base_footprint", (x, y, 0.0), rot_z(yaw))
    for k in range(seconds * 10):
        t = 0.1 * k + 0.003
        x, _, _ = robot(t)
        bag.people("/people", T0 + t, "odom", [(i, (x + 3 + i % 5, -2 + 0.8 * (i // 2))) for i in range(people)])
    frame = draw(1.0) + rng.integers(0, 30, (SIZE[1], SIZE[0], 3), dtype=np.uint8)  # some texture for JPEG
    for k in range(seconds * 15):
        t = k / 15 + 0.011
        bag.camera_info("/camera/color/camera_info", T0 + t, "camera_color_optical_frame", K, SIZE)
        bag.image(topic(image), T0 + t, "camera_color_optical_frame", frame,
                  compressed="jpeg" if image == "jpeg" else None)
    bag.close()


def topic(image: str) -> str:
    return "/camera/color/image_raw" + ("/compressed" if image == "jpeg" else "")


class Sizes(StandIn):
    """The stand-in, keeping each crop's size."""

    def __init__(self) -> None:
        super().__init__()
        self.shapes: list[tuple[int, int]] = []

    def estimate_one(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.shapes.append(image.shape[:2])
        return super().estimate_one(image)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--people", type=int, default=10)
    ap.add_argument("--image", choices=["jpeg", "raw"], default="jpeg")
    ap.add_argument("--crops", type=int, default=50, help="BlazePose timed on this many crops")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "drive.bag"
        write(path, args.seconds, args.people, args.image)
        print(f"bag: {args.seconds} s, {args.people} people at 10 Hz, a 15 Hz {SIZE[0]} x {SIZE[1]} {args.image} "
              f"camera: {path.stat().st_size / 1e6:.0f} MB")
        est = Sizes()
        t0 = time.perf_counter()
        rec = add_keypoints_from_bag(path, topic(args.image), progress=False, estimator=est)
        took = time.perf_counter() - t0
    crops = rec.meta["pose"]["crops"]
    around = 1000 * took / max(crops, 1)
    print(f"hst pose --bag without the estimator: {took:.2f} s for {crops} crops of {rec.meta['pose']['images']} "
          f"images ({rec.num_rows} rows): {around:.2f} ms a crop")
    try:
        from skimage import data as skdata

        from hstorch.pose.extract import PoseEstimator

        h, w = (int(v) for v in np.median(np.array(est.shapes), 0))
        from PIL import Image

        crop = np.asarray(Image.fromarray(skdata.astronaut()).resize((w, h)))
        with PoseEstimator() as real:
            real.estimate([crop])  # the model starts
            t0 = time.perf_counter()
            real.estimate([crop] * args.crops)
            per = 1000 * (time.perf_counter() - t0) / args.crops
    except ImportError as e:
        print(f"BlazePose: not timed here ({e}); run this in the pose environment for the ratio")
        return
    print(f"BlazePose on {args.crops} crops of {w} x {h} (the median crop): {per:.1f} ms a crop")
    print(f"ratio, the rest of hst pose --bag to the estimator: {around / per:.3f}")


if __name__ == "__main__":
    main()
