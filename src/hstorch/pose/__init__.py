"""Pose: the BlazePose skeleton, head yaw from keypoints, and 3-D keypoints from camera crops.

:mod:`.skeleton` needs only numpy. :mod:`.extract` needs the ``pose`` extra (mediapipe 0.10.21).
"""

from .skeleton import (
    BONES,
    EARS,
    EYES,
    LANDMARKS,
    NUM_LANDMARKS,
    head_yaw_from_keypoints,
    walking_skeleton,
)

__all__ = ["BONES", "EARS", "EYES", "LANDMARKS", "NUM_LANDMARKS", "head_yaw_from_keypoints", "walking_skeleton"]
