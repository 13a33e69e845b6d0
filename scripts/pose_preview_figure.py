"""The picture in docs/pose.md of what ``hst pose --bag --preview`` draws: a bag (written here) of a robot
whose camera sees two people (the astronaut photo of scikit-image, and her mirror image, pasted where they
stand), one hidden behind the first, one far away, one partly out of view and one behind the camera;
the real BlazePose then poses the crops.

    .venv-pose/bin/python scripts/pose_preview_figure.py [--out docs/img/pose-preview.png]

Needs the pose environment with the ros extra (``pip install -e ".[pose,ros]"``); prints the command's
summary line.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image
from skimage import data as skdata

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bag_writer import T0, Bag  # noqa: E402

from hstorch.cli import main as hst  # noqa: E402
from hstorch.pose.bag import person_boxes  # noqa: E402
from hstorch.pose.extract import LEVEL_CAMERA_TO_WORLD  # noqa: E402

K = np.array([[700.0, 0, 640], [0, 700.0, 360], [0, 0, 1]])
SIZE = (1280, 720)
CAMERA_Z = 1.1
PEOPLE = {"ana": (4.5, 0.9), "ben": (8.0, 1.55), "cai": (5.0, -1.3), "dee": (35.0, -3.0), "eli": (2.6, 3.0),
          "fay": (-2.0, 0.3)}
PHOTOS = {"ana": False, "cai": True}  # who is pasted (the astronaut; mirrored for cai)


def frame() -> np.ndarray:
    img = np.full((SIZE[1], SIZE[0], 3), 70, np.uint8)
    img[int(SIZE[1] * 0.55):] = 110  # a floor
    photo = skdata.astronaut()
    for name, mirrored in PHOTOS.items():
        # the photo at the box of a person 1.8 m wide, so that it keeps its shape
        box, _ = person_boxes(np.array([PEOPLE[name]]), 0.0, LEVEL_CAMERA_TO_WORLD, np.array([0.0, 0.0, CAMERA_Z]),
                              K, SIZE, radius=0.9)
        u0, v0, u1, v1 = (int(round(b)) for b in box[0])
        p = photo[:, ::-1] if mirrored else photo
        img[v0:v1, u0:u1] = np.asarray(Image.fromarray(np.ascontiguousarray(p)).resize((u1 - u0, v1 - v0)))
    return img


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/img/pose-preview.png")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "robot.bag"
        bag = Bag(path, True)
        bag.transform(T0, "odom", "base_footprint", (0.0, 0.0, 0.0), np.eye(3), static=True)
        bag.transform(T0, "base_footprint", "camera_optical", (0.0, 0.0, CAMERA_Z), LEVEL_CAMERA_TO_WORLD,
                      static=True)
        img = frame()
        for j in range(3):
            t = T0 + 0.1 * j
            bag.people("/people", t, "odom", list(PEOPLE.items()))
            bag.camera_info("/camera/camera_info", t, "camera_optical", K, SIZE)
            bag.image("/camera/image_raw/compressed", t + 0.01, "camera_optical", img, compressed="jpeg")
        bag.close()
        pics = Path(d) / "pics"
        code = hst(["pose", "--bag", str(path), "--image-topic", "/camera/image_raw/compressed", "--preview",
                    str(pics), "--preview-count", "1", "--out", str(Path(d) / "pose.parquet")])
        if code:
            raise SystemExit(code)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(next(pics.glob("*.png")), out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
