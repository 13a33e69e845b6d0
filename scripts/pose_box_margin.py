"""What a tight box does to the 3-D landmarks (docs/pose.md, `hst pose --box-margin`).

On the astronaut photo of tests/test_pose.py: the box of the landmarks the estimator sees in the whole photo
(visibility > 0.5), widened by each margin, is cropped and estimated again; the table gives the confidence and
the mean distance of the visible landmarks (each set centred on its mean) to those of the whole photo.

Run in the pose environment (`bash scripts/test-pose.sh` makes it): .venv-pose/bin/python scripts/pose_box_margin.py
"""

from __future__ import annotations

import numpy as np
from skimage import data as skdata

from hstorch.pose.extract import PoseEstimator
from hstorch.pose.tracks import _crop

MARGINS = (0.0, 0.05, 0.1, 0.2, 0.3)


def main() -> None:
    img = skdata.astronaut()
    h, w = img.shape[:2]
    with PoseEstimator(min_confidence=0.0) as est:
        found = est._pose.process(np.ascontiguousarray(img)).pose_landmarks
        if found is None:
            raise SystemExit("no person found in the whole photo")
        lm = np.array([(p.x * w, p.y * h, p.visibility) for p in found.landmark])
        seen = lm[:, 2] > 0.5
        box = np.array([lm[seen, 0].min(), lm[seen, 1].min(), lm[seen, 0].max(), lm[seen, 1].max()])
        ref = est.estimate([img]).keypoints[0][seen]
        ref = ref - ref.mean(0)
        print(f"box of the {int(seen.sum())} visible landmarks: {np.round(box).astype(int).tolist()} "
              f"in a {w} x {h} photo")
        print("margin  crop (h x w)  confidence  visible landmarks to the whole photo's [m]")
        for margin in MARGINS:
            crop, _ = _crop(img, box, margin)
            res = est.estimate([crop])
            kp = res.keypoints[0][seen]
            gap = np.linalg.norm(kp - kp.mean(0) - ref, axis=-1).mean() if np.isfinite(kp).all() else float("nan")
            print(f"{margin:6.2f}  {crop.shape[0]:4d} x {crop.shape[1]:<4d}  {res.confidence[0]:10.3f}  {gap:.3f}")


if __name__ == "__main__":
    main()
