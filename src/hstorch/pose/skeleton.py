"""The BlazePose 33-landmark skeleton: names, head yaw from the keypoints, and a parametric walking body.

Keypoints in hstorch are ``[..., 33, 3]`` in metres, in BlazePose order, centred on the mid-hip point, with
axes aligned with the world frame (x, y in the ground plane, z up). :func:`walking_skeleton` builds such a
skeleton from a body state (body yaw, head yaw, gait phase, speed, height): the synthetic crowd uses it.
"""

from __future__ import annotations

import numpy as np

LANDMARKS = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
NUM_LANDMARKS = len(LANDMARKS)
INDEX = {name: i for i, name in enumerate(LANDMARKS)}
EARS = (INDEX["left_ear"], INDEX["right_ear"])  # 7, 8
EYES = (INDEX["left_eye"], INDEX["right_eye"])  # 2, 5
HIPS = (INDEX["left_hip"], INDEX["right_hip"])  # 23, 24
SHOULDERS = (INDEX["left_shoulder"], INDEX["right_shoulder"])  # 11, 12
HEAD = tuple(range(11))  # nose, eyes, ears, mouth: they turn with the head
BONES = (  # pairs to draw
    (11, 12), (11, 13), (13, 15), (12, 14), (14, 16), (11, 23), (12, 24), (23, 24), (23, 25), (25, 27),
    (27, 29), (29, 31), (27, 31), (24, 26), (26, 28), (28, 30), (30, 32), (28, 32), (7, 2), (2, 0), (0, 5),
    (5, 8), (9, 10), (15, 17), (15, 19), (15, 21), (16, 18), (16, 20), (16, 22),
)


def head_yaw_from_keypoints(kp: np.ndarray) -> np.ndarray:
    """``[..., 33, 3] -> [...]``: yaw of the ground-plane vector from between the ears to between the eyes
    (the paper's definition of head orientation). NaN where an ear or an eye is missing."""
    kp = np.asarray(kp)
    ears = kp[..., list(EARS), :2].mean(-2)
    eyes = kp[..., list(EYES), :2].mean(-2)
    d = eyes - ears
    return np.arctan2(d[..., 1], d[..., 0])


# --- a parametric walking body --------------------------------------------------------------------------
# Template for a 1.75 m person in the body frame: x forward, y left, z up, origin at the mid-hip point.
_HEAD_CENTRE = np.array([0.0, 0.0, 0.68])
_HEAD_POINTS = np.array([  # relative to the head centre, in the head frame
    [0.100, 0.000, 0.000],  # nose
    [0.085, 0.015, 0.030], [0.080, 0.032, 0.035], [0.075, 0.050, 0.035],  # left eye inner / eye / outer
    [0.085, -0.015, 0.030], [0.080, -0.032, 0.035], [0.075, -0.050, 0.035],  # right eye
    [0.000, 0.075, 0.010], [0.000, -0.075, 0.010],  # ears
    [0.085, 0.025, -0.040], [0.085, -0.025, -0.040],  # mouth
])
_SHOULDER = np.array([0.0, 0.19, 0.50])
_HIP = np.array([0.0, 0.10, 0.0])
_UPPER_ARM, _FOREARM = 0.28, 0.25
_THIGH, _SHIN = 0.45, 0.42
TEMPLATE_HEIGHT = 1.75


def _rot_z(a: np.ndarray) -> np.ndarray:
    """[...] -> [..., 3, 3] rotations about +z."""
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _pitch(points: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Lean points [..., P, 3] forward by ``angle`` [...] about the body's y axis through the origin."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], -1)


def walking_skeleton(body_yaw: np.ndarray, head_yaw: np.ndarray, phase: np.ndarray, speed: np.ndarray,
                     height: np.ndarray | float = TEMPLATE_HEIGHT) -> np.ndarray:
    """33 BlazePose keypoints ``[..., 33, 3]`` (metres, mid-hip origin, world axes) of a walking person.

    ``body_yaw`` and ``head_yaw`` are world-frame angles (radians); ``phase`` is the gait phase (radians,
    one stride per 2 pi); ``speed`` (m/s) sets the leg and arm swing amplitude and the forward lean of the
    upper body. All arguments broadcast to one shape ``[...]``.
    """
    body_yaw, head_yaw, phase, speed, height = np.broadcast_arrays(
        *(np.asarray(v, np.float64) for v in (body_yaw, head_yaw, phase, speed, height)))
    shape = body_yaw.shape
    out = np.zeros((*shape, NUM_LANDMARKS, 3))
    swing = np.clip(0.32 * speed, 0.0, 0.5)  # leg swing amplitude, radians
    lean = np.clip(0.06 * speed, 0.0, 0.12)  # forward lean of the upper body, radians

    # legs: thigh angle from vertical, knee bent most in the swing phase
    for side, sign, leg in ((+1, 1.0, (23, 25, 27, 29, 31)), (-1, -1.0, (24, 26, 28, 30, 32))):
        hip = np.broadcast_to(_HIP * np.array([1, side, 1]), (*shape, 3))
        thigh = sign * swing * np.sin(phase)
        knee_bend = 1.2 * swing * np.clip(np.cos(phase) * sign, 0.0, None)
        knee = hip + _THIGH * np.stack([np.sin(thigh), np.zeros(shape), -np.cos(thigh)], -1)
        shin = thigh - knee_bend
        ankle = knee + _SHIN * np.stack([np.sin(shin), np.zeros(shape), -np.cos(shin)], -1)
        heel = ankle + np.array([-0.05, 0.0, -0.05])
        toe = ankle + np.array([0.15, 0.0, -0.06])
        for i, p in zip(leg, (hip, knee, ankle, heel, toe), strict=True):
            out[..., i, :] = p

    # arms swing against the legs
    upper = np.zeros((*shape, 23, 3))  # landmarks 0..22: head, arms and hands
    for side, sign, (sh_i, el_i, wr_i, pk_i, ix_i, th_i) in ((+1, -1.0, (11, 13, 15, 17, 19, 21)),
                                                              (-1, 1.0, (12, 14, 16, 18, 20, 22))):
        shoulder = np.broadcast_to(_SHOULDER * np.array([1, side, 1]), (*shape, 3))
        arm = sign * 0.7 * swing * np.sin(phase)
        elbow = shoulder + _UPPER_ARM * np.stack([np.sin(arm), np.full(shape, 0.02 * side), -np.cos(arm)], -1)
        fore = arm + 0.25
        wrist = elbow + _FOREARM * np.stack([np.sin(fore), np.zeros(shape), -np.cos(fore)], -1)
        for i, p in ((sh_i, shoulder), (el_i, elbow), (wr_i, wrist), (pk_i, wrist + [0.02, 0.02 * side, -0.07]),
                     (ix_i, wrist + [0.04, 0.0, -0.08]), (th_i, wrist + [0.04, -0.02 * side, -0.03])):
            upper[..., i, :] = p
    # the head in its own yaw relative to the body, on top of the neck
    rel = _rot_z(head_yaw - body_yaw)  # [..., 3, 3]
    upper[..., :11, :] = _HEAD_CENTRE + np.einsum("...ij,pj->...pi", rel, _HEAD_POINTS)
    upper = _pitch(upper, lean)
    out[..., :23, :] = upper

    # scale to the person's height, then turn the body frame into the world axes
    out *= (height / TEMPLATE_HEIGHT)[..., None, None]
    return np.einsum("...ij,...pj->...pi", _rot_z(body_yaw), out)

