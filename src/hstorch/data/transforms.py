"""Training transforms on a :class:`~hstorch.data.windows.Scene`, and the focus-agent rule.

Every transform is a callable ``(scene, rng) -> scene`` and they compose with :class:`Compose`.
Geometry stays consistent across features: a rotation about z turns positions about a pivot, turns the
body-centred keypoints about the body's own origin and adds the angle to the head yaw; a translation
moves positions only (keypoints are body-centred, head yaw is a direction); a mirror image reflects
positions across a line, keypoints across the body's own plane (left and right landmarks swap names) and
negates the head yaw.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from ..pose.skeleton import LANDMARKS
from .windows import Scene, centre_of, last_observed

Transform = Callable[[Scene, np.random.Generator], Scene]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def scene_pivot(scene: Scene) -> np.ndarray:
    """The mean of the agents' last observed positions: a natural centre to rotate about."""
    return centre_of(scene.positions, scene.num_hist).astype(np.float32)


def rotate(scene: Scene, angle: float, pivot: np.ndarray | None = None) -> Scene:
    """Rotate the scene by ``angle`` radians about +z through ``pivot`` (default: the origin)."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]], np.float32)
    p0 = np.zeros(2, np.float32) if pivot is None else np.asarray(pivot, np.float32)
    pos = (scene.positions - p0) @ rot.T + p0
    kp = scene.keypoints
    if kp is not None:
        kp = kp.copy()
        kp[..., :2] = kp[..., :2] @ rot.T
    yaw = scene.head_yaw
    if yaw is not None:
        yaw = wrap_angle(yaw + np.float32(angle)).astype(np.float32)
    pts = scene.scene_points
    if pts is not None:
        pts = ((pts - p0) @ rot.T + p0).astype(np.float32)
    robot = None if scene.robot is None else ((scene.robot - p0) @ rot.T + p0).astype(np.float32)
    return replace(scene, positions=pos.astype(np.float32), keypoints=kp, head_yaw=yaw, scene_points=pts,
                   robot=robot)


def _swap_side(name: str) -> str:
    return name.replace("left", "\0").replace("right", "left").replace("\0", "right")


MIRRORED_LANDMARKS = np.array([LANDMARKS.index(_swap_side(n)) for n in LANDMARKS])
"""Landmark order of a mirror image: entry i is the landmark that becomes landmark i (left <-> right)."""


def mirror(scene: Scene, pivot: np.ndarray | None = None) -> Scene:
    """The scene's mirror image across the line through ``pivot`` (default: the origin) parallel to x:
    y -> 2 pivot_y - y for positions, scene points and the robot; keypoints y -> -y with left and right
    landmarks swapped (so a left hand stays a left hand); head yaw -> -yaw. Combined with a random rotation
    it reflects across a line of any direction."""
    py = np.float32(0.0 if pivot is None else np.asarray(pivot, np.float32)[1])

    def flip(x: np.ndarray | None) -> np.ndarray | None:
        if x is None:
            return None
        out = x.astype(np.float32, copy=True)
        out[..., 1] = 2 * py - out[..., 1]
        return out

    kp = scene.keypoints
    if kp is not None:
        kp = kp[:, :, MIRRORED_LANDMARKS].copy()
        kp[..., 1] = -kp[..., 1]
    yaw = None if scene.head_yaw is None else wrap_angle(-scene.head_yaw).astype(np.float32)
    return replace(scene, positions=flip(scene.positions), keypoints=kp, head_yaw=yaw,
                   scene_points=flip(scene.scene_points), robot=flip(scene.robot))


def translate(scene: Scene, shift: np.ndarray) -> Scene:
    """Move every position and scene point by ``shift`` (metres, ``[2]``); keypoints and yaw are unchanged."""
    shift = np.asarray(shift, np.float32)
    pts = None if scene.scene_points is None else (scene.scene_points + shift).astype(np.float32)
    robot = None if scene.robot is None else (scene.robot + shift).astype(np.float32)
    return replace(scene, positions=(scene.positions + shift).astype(np.float32), scene_points=pts, robot=robot)


def scale(scene: Scene, factor: float, pivot: np.ndarray | None = None) -> Scene:
    """Stretch positions, the robot and scene points about ``pivot`` by ``factor`` (so speeds scale by it too);
    keypoints (postures) and head yaw are unchanged."""
    p0 = np.zeros(2, np.float32) if pivot is None else np.asarray(pivot, np.float32)
    f = np.float32(factor)

    def about(x: np.ndarray | None) -> np.ndarray | None:
        return None if x is None else ((x - p0) * f + p0).astype(np.float32)

    return replace(scene, positions=about(scene.positions), scene_points=about(scene.scene_points),
                   robot=about(scene.robot))


def jitter_history(scene: Scene, std: float, rng: np.random.Generator) -> Scene:
    """Gaussian noise of ``std`` metres on every observed history position (x and y independently); the
    future, what the loss scores, stays as recorded. Missing positions stay missing."""
    pos = scene.positions.copy()
    H = scene.num_hist
    pos[:, :H] += rng.normal(0.0, std, size=pos[:, :H].shape).astype(np.float32)
    return replace(scene, positions=pos)


def truncate_history(scene: Scene, drop: int) -> Scene:
    """Hide the first ``drop`` history steps of every agent and feature (set them to NaN)."""
    if not 0 <= drop < scene.num_hist:
        raise ValueError(f"drop must be in [0, {scene.num_hist - 1}], got {drop}")
    pos = scene.positions.copy()
    pos[:, :drop] = np.nan
    kp, yaw = scene.keypoints, scene.head_yaw
    if kp is not None:
        kp = kp.copy()
        kp[:, :drop] = np.nan
    if yaw is not None:
        yaw = yaw.copy()
        yaw[:, :drop] = np.nan
    # an agent left with no history can no longer be scored
    still_seen = np.isfinite(pos[:, :scene.num_hist]).all(-1).any(1)
    return replace(scene, positions=pos, keypoints=kp, head_yaw=yaw, score_mask=scene.score_mask & still_seen)


class NearRobot:
    """Keep the agents that come within ``max_distance`` m of the robot at some step of the window (the
    authors' JRDB rule, 7 m). A scene without robot positions is returned unchanged."""

    def __init__(self, max_distance: float = 7.0) -> None:
        self.max_distance = max_distance

    def __call__(self, scene: Scene, rng: np.random.Generator | None = None) -> Scene:
        if scene.robot is None:
            return scene
        d = np.linalg.norm(scene.positions - scene.robot[None], axis=-1)  # [A, T], NaN where unknown
        near = (np.nan_to_num(d, nan=np.inf) <= self.max_distance).any(1)
        return scene.take(np.flatnonzero(near))


class RandomRotation:
    """Rotation by U(-max_angle, max_angle) about z through the scene pivot."""

    def __init__(self, max_angle: float = math.pi) -> None:
        self.max_angle = max_angle

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        return rotate(scene, float(rng.uniform(-self.max_angle, self.max_angle)), scene_pivot(scene))


class RandomMirror:
    """With probability ``p``, the scene's mirror image across a line through its pivot (:func:`mirror`)."""

    def __init__(self, p: float = 0.5) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {p}")
        self.p = p

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        return mirror(scene, scene_pivot(scene)) if rng.random() < self.p else scene


class RandomTranslation:
    """Translation by U(-max_shift, max_shift) metres in x and y."""

    def __init__(self, max_shift: float = 10.0) -> None:
        self.max_shift = max_shift

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        return translate(scene, rng.uniform(-self.max_shift, self.max_shift, size=2))


class RandomScale:
    """Stretch the scene about its pivot by U(lo, hi): faster or slower walkers, wider or tighter crowds."""

    def __init__(self, lo: float, hi: float) -> None:
        if not 0 < lo <= hi:
            raise ValueError(f"need 0 < lo <= hi, got {lo}, {hi}")
        self.lo, self.hi = lo, hi

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        return scale(scene, float(rng.uniform(self.lo, self.hi)), scene_pivot(scene))


class HistoryNoise:
    """Noise on the observed history positions (:func:`jitter_history`): tracks as noisy as a detector's,
    futures as clean as the labels."""

    def __init__(self, std: float) -> None:
        if not std > 0:
            raise ValueError(f"std must be positive, got {std}")
        self.std = std

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        return jitter_history(scene, self.std, rng)


class PoseDropout:
    """Hide each agent's keypoints and head yaw for the whole window with probability ``p`` (ours): a model
    that reads pose then also learns to predict without it, as on a robot whose camera misses people, and
    cannot lean on pose alone where the position history tells as much."""

    def __init__(self, p: float) -> None:
        if not 0.0 < p <= 1.0:
            raise ValueError(f"p must be in (0, 1], got {p}")
        self.p = p

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        if scene.keypoints is None and scene.head_yaw is None:
            return scene
        hide = rng.random(scene.num_agents) < self.p  # [A]
        kp, yaw = scene.keypoints, scene.head_yaw
        if kp is not None:
            kp = kp.copy()
            kp[hide] = np.nan
        if yaw is not None:
            yaw = yaw.copy()
            yaw[hide] = np.nan
        return replace(scene, keypoints=kp, head_yaw=yaw)


class RandomHistoryTruncation:
    """Hide the first k history steps, k ~ U{0, ..., H - min_keep}; with probability ``p_one`` (ours, 0 for the
    authors) keep only the current step instead: more practice for people who have just come into view."""

    def __init__(self, min_keep: int = 1, p_one: float = 0.0) -> None:
        if min_keep < 1:
            raise ValueError("min_keep must be >= 1")
        if not 0.0 <= p_one <= 1.0:
            raise ValueError(f"p_one must be in [0, 1], got {p_one}")
        self.min_keep, self.p_one = min_keep, p_one

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        hi = max(scene.num_hist - self.min_keep, 0)
        drop = int(rng.integers(0, hi + 1))
        if self.p_one and rng.random() < self.p_one:
            drop = scene.num_hist - 1
        return truncate_history(scene, drop)


class ObservedSteps:
    """Evaluation at exactly ``k`` observed steps: hide every feature before the last ``k`` history steps
    and score only the agents whose position is observed at all of those ``k`` steps (the paper's
    Figure 7: people who have just come into view)."""

    def __init__(self, k: int) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = k

    def __call__(self, scene: Scene, rng: np.random.Generator | None = None) -> Scene:
        if self.k > scene.num_hist:
            raise ValueError(f"k={self.k} exceeds the {scene.num_hist} history steps")
        out = truncate_history(scene, scene.num_hist - self.k)
        full = np.isfinite(out.positions[:, scene.num_hist - self.k:scene.num_hist]).all((-1, -2))  # [A]
        return replace(out, score_mask=out.score_mask & full)


class FocusAgents:
    """The paper's agent cap: a random scored focus agent plus its ``max_agents - 1`` closest agents.

    Distance is between last observed history positions. Scenes with at most ``max_agents`` agents
    pass unchanged.
    """

    def __init__(self, max_agents: int) -> None:
        if max_agents < 1:
            raise ValueError("max_agents must be >= 1")
        self.max_agents = max_agents

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        if scene.num_agents <= self.max_agents:
            return scene
        candidates = np.flatnonzero(scene.score_mask)
        if candidates.size == 0:
            candidates = np.arange(scene.num_agents)
        focus = int(rng.choice(candidates))
        last = last_observed(scene.positions, scene.num_hist)
        dist = np.linalg.norm(last - last[focus], axis=1)
        dist = np.where(np.isfinite(dist), dist, np.inf)
        dist[focus] = -1.0  # the focus agent always stays
        keep = np.sort(np.argsort(dist, kind="stable")[: self.max_agents])
        return scene.take(keep)


class Compose:
    def __init__(self, transforms: Sequence[Transform]) -> None:
        self.transforms = list(transforms)

    def __call__(self, scene: Scene, rng: np.random.Generator) -> Scene:
        for t in self.transforms:
            scene = t(scene, rng)
        return scene


def training_transforms(max_agents: int | None = None, rotation: bool = True, translation: float = 10.0,
                        truncation: bool = True, scale_range: Sequence[float] | None = None,
                        one_step_share: float = 0.0, mirror: bool = False, history_noise: float = 0.0,
                        pose_dropout: float = 0.0) -> Compose:
    """The authors' training augmentation: focus agents, rotation, translation, history truncation; and
    optionally (ours) a random stretch by U(*scale_range), a mirror image half of the time, Gaussian
    noise of ``history_noise`` metres on the observed history positions and each agent's pose hidden
    with probability ``pose_dropout`` (:class:`PoseDropout`)."""
    ts: list[Transform] = []
    if max_agents:
        ts.append(FocusAgents(max_agents))
    if scale_range:
        ts.append(RandomScale(*scale_range))
    if mirror:
        ts.append(RandomMirror())
    if rotation:
        ts.append(RandomRotation())
    if translation:
        ts.append(RandomTranslation(translation))
    if truncation:
        ts.append(RandomHistoryTruncation(p_one=one_step_share))
    if history_noise:
        ts.append(HistoryNoise(history_noise))
    if pose_dropout:
        ts.append(PoseDropout(pose_dropout))
    return Compose(ts)
