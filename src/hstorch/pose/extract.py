"""3-D keypoints from RGB crops with BlazePose GHUM "full" (the model inside the mediapipe 0.10.21 wheel).

Needs the ``pose`` extra: ``pip install -e ".[pose]"`` in its own environment (docs/pose.md). Nothing is
downloaded at run time: only the bundled "full" model is used.

Frames. mediapipe returns *world landmarks*: metres, centred between the hips, with the axes of the
camera that looked straight at the crop (x right, y down, z away from the camera). hstorch keypoints
keep the hip centre but take the world's axes (z up). :class:`PoseEstimator` gets there in two steps:

1. With ``intrinsics`` and the crop's box in the full image, the landmarks are turned from the crop's
   straight-ahead view onto the actual viewing ray through the box centre.
2. With ``camera_to_world`` (the rotation of the camera's optical frame, x right, y down, z forward, into
   the world), they are rotated into the world axes. Without it the camera is taken as level, looking
   along world +x (so world x = forward, y = left, z = up).

Keypoints are body-centred, so no translation is applied: the track gives the position.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..data.schema import beyond_reach
from .skeleton import NUM_LANDMARKS, head_yaw_from_keypoints

# the optical frame (x right, y down, z forward) of a level camera looking along world +x
LEVEL_CAMERA_TO_WORLD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CONFIDENCE_LANDMARKS = (0, 11, 12, 23, 24)  # nose, shoulders, hips


class PoseUnavailableError(ImportError):
    """The ``pose`` extra (mediapipe 0.10.21) is not installed."""


def _mediapipe():  # noqa: ANN202
    try:
        import mediapipe as mp
    except ImportError as e:
        raise PoseUnavailableError(
            "hstorch.pose needs mediapipe 0.10.21, which pins numpy<2 and protobuf 4: install the extra in its "
            "own environment, `python3 -m venv .venv-pose && . .venv-pose/bin/activate && pip install "
            "torch==2.13.0 && pip install -e \".[pose]\"` (see docs/pose.md)") from e
    return mp


@dataclass
class PoseResult:
    """Keypoints of a batch of crops. NaN rows where no person was found or the confidence was low."""

    keypoints: np.ndarray  # [N, 33, 3] metres, hip-centred, world axes
    visibility: np.ndarray  # [N, 33] mediapipe's per-landmark visibility (NaN where nothing was found)
    confidence: np.ndarray  # [N] mean visibility of the nose, shoulders and hips (0 where nothing was found)

    @property
    def head_yaw(self) -> np.ndarray:
        """[N] head yaw in the world frame (ears to eyes), NaN where the keypoints are."""
        return head_yaw_from_keypoints(self.keypoints)


def ray_rotation(box: Sequence[float], intrinsics: np.ndarray) -> np.ndarray:
    """The rotation (in the optical frame) that turns the optical axis onto the ray through the centre of
    ``box`` = (u0, v0, u1, v1) pixels of the full image, for camera matrix ``intrinsics`` [3, 3]."""
    u = 0.5 * (box[0] + box[2])
    v = 0.5 * (box[1] + box[3])
    d = np.linalg.solve(np.asarray(intrinsics, np.float64), np.array([u, v, 1.0]))
    d /= np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s, c = np.linalg.norm(axis), float(np.dot(z, d))
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx  # Rodrigues


class PoseEstimator:
    """BlazePose GHUM full on RGB crops; ``estimate`` runs a batch (e.g. a track's crops over time).

    ``min_confidence``: a result whose mean visibility over the nose, shoulders and hips is lower
    becomes NaN (the pose estimator "failed" for that agent-timestep), as does one with a landmark more
    than ``hstorch.data.schema.KEYPOINT_REACH`` (3 m) from the body centre, which the readers would refuse.
    """

    def __init__(self, min_confidence: float = 0.5, min_detection_confidence: float = 0.5) -> None:
        mp = _mediapipe()
        self.min_confidence = min_confidence
        self._pose = mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1, smooth_landmarks=False,
                                            enable_segmentation=False,
                                            min_detection_confidence=min_detection_confidence)

    def close(self) -> None:
        self._pose.close()

    def __enter__(self) -> PoseEstimator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def estimate_one(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One RGB crop ``[H, W, 3]`` uint8 -> (landmarks ``[33, 3]`` in the crop's camera frame, visibility
        ``[33]``); NaN when no person is found."""
        image = np.ascontiguousarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image [H, W, 3], got {image.dtype} {image.shape}")
        res = self._pose.process(image)
        if res.pose_world_landmarks is None:
            return np.full((NUM_LANDMARKS, 3), np.nan), np.full(NUM_LANDMARKS, np.nan)
        lm = res.pose_world_landmarks.landmark
        return (np.array([(p.x, p.y, p.z) for p in lm], np.float64),
                np.array([p.visibility for p in lm], np.float64))

    def estimate(self, crops: Iterable[np.ndarray], boxes: Sequence[Sequence[float]] | None = None,
                 intrinsics: np.ndarray | None = None, camera_to_world: np.ndarray | None = None,
                 progress: bool = False) -> PoseResult:
        """Keypoints for each crop, in the world axes (see the module docstring). ``camera_to_world`` is
        one ``[3, 3]`` rotation for all crops or one per crop ``[N, 3, 3]`` (crops from a moving camera)."""
        from tqdm import tqdm

        crops = list(crops)
        n = len(crops)
        if boxes is not None and len(boxes) != n:
            raise ValueError(f"{len(boxes)} boxes for {n} crops")
        if (boxes is None) != (intrinsics is None):
            raise ValueError("pass boxes and intrinsics together (the crop's place in the image sets its ray)")
        to_world = np.asarray(LEVEL_CAMERA_TO_WORLD if camera_to_world is None else camera_to_world, np.float64)
        if to_world.shape == (3, 3):
            to_world = np.broadcast_to(to_world, (n, 3, 3))
        if to_world.shape != (n, 3, 3):
            raise ValueError(f"camera_to_world must be a 3x3 rotation or one per crop [{n}, 3, 3], got shape "
                             f"{to_world.shape}")
        kp = np.full((n, NUM_LANDMARKS, 3), np.nan)
        vis = np.full((n, NUM_LANDMARKS), np.nan)
        for i, crop in enumerate(tqdm(crops, desc="pose", unit="crop", disable=not progress)):
            pts, v = self.estimate_one(crop)
            rot = to_world[i] @ (ray_rotation(boxes[i], intrinsics) if boxes is not None else np.eye(3))
            kp[i], vis[i] = pts @ rot.T, v
        conf = np.nan_to_num(vis[:, list(CONFIDENCE_LANDMARKS)].mean(1), nan=0.0) if n else np.zeros(0)
        kp[conf < self.min_confidence] = np.nan
        # a landmark out of a body's reach of its centre is no pose: the readers would refuse the table
        kp[beyond_reach(kp).any(-1)] = np.nan
        return PoseResult(kp.astype(np.float32), vis, conf)

