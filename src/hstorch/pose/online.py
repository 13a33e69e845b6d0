"""Keypoints online, from a robot's camera: the tracked people found in one image through the camera's
pose, as ``hst pose --bag`` finds them in a bag (:mod:`hstorch.pose.bag`), for a model that reads them.

BlazePose takes 33 to 48 ms a crop on two CPU cores (docs/pose.md), so a frame poses at most
``max_people`` of the people in view, the nearest first (the largest boxes), and a node calls this on
some of the camera's images, not all.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from typing import Any

import numpy as np

from .bag import person_boxes
from .extract import PoseEstimator
from .skeleton import head_yaw_from_keypoints
from .tracks import crop_and_rotation


class CameraKeypoints:
    """Keypoints and head yaw for tracked people from one camera image at a time.

    ``max_people``: how many of the people in view are posed per image, the nearest first;
    ``box_margin``, ``person_height``, ``person_radius`` and ``min_box_height`` as in
    :func:`hstorch.pose.bag.add_keypoints_from_bag`. ``estimator``: default a :class:`PoseEstimator`
    (the pose extra), made on first use.
    """

    def __init__(self, max_people: int = 3, min_confidence: float = 0.5, box_margin: float = 0.1,
                 person_height: float = 1.8, person_radius: float = 0.3, min_box_height: float = 40.0,
                 estimator: Any = None) -> None:
        if max_people < 1:
            raise ValueError(f"max_people must be at least 1, got {max_people}")
        self.max_people, self.min_confidence, self.box_margin = max_people, min_confidence, box_margin
        self.person_height, self.person_radius, self.min_box_height = person_height, person_radius, min_box_height
        self.estimator = estimator

    def estimate(self, image: np.ndarray, intrinsics: np.ndarray, cam_rot: np.ndarray, cam_pos: np.ndarray,
                 people: Mapping[Hashable, tuple[float, float]], ground: float = 0.0
                 ) -> dict[Hashable, tuple[np.ndarray, float]]:
        """``{track: (keypoints [33, 3], head yaw)}`` in the fixed frame's axes, for the people (``{track:
        (x, y)}`` in the fixed frame) posed in ``image`` (RGB uint8 ``[H, W, 3]``), seen by a camera with
        matrix ``intrinsics`` whose optical frame has rotation ``cam_rot`` [3, 3] and origin ``cam_pos``
        [3] in that frame. People not in view, hidden, too far, beyond ``max_people`` or not found by the
        estimator are left out."""
        if not people:
            return {}
        ids = list(people)
        xy = np.asarray([people[i] for i in ids], np.float64).reshape(len(ids), 2)
        h, w = image.shape[:2]
        boxes, why = person_boxes(xy, ground, np.asarray(cam_rot, np.float64), np.asarray(cam_pos, np.float64),
                                  np.asarray(intrinsics, np.float64), (w, h), self.person_height,
                                  self.person_radius, self.min_box_height)
        seen = np.flatnonzero(why == "")
        seen = seen[np.argsort(-(boxes[seen, 3] - boxes[seen, 1]), kind="stable")][: self.max_people]  # nearest
        picked, crops, rotations = [], [], []
        for j in seen:
            cut = crop_and_rotation(image, boxes[j], self.box_margin, intrinsics, cam_rot)
            if cut is not None:
                picked.append(ids[j])
                crops.append(cut[0])
                rotations.append(cut[1])
        if not crops:
            return {}
        if self.estimator is None:
            self.estimator = PoseEstimator(min_confidence=self.min_confidence)
        kp = self.estimator.estimate(crops, camera_to_world=np.stack(rotations)).keypoints  # [P, 33, 3]
        yaw = head_yaw_from_keypoints(kp)
        return {i: (kp[k], float(yaw[k])) for k, i in enumerate(picked) if np.isfinite(kp[k]).all()}

    def close(self) -> None:
        if self.estimator is not None and hasattr(self.estimator, "close"):
            self.estimator.close()
