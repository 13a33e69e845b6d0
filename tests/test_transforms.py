import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.transforms import (
    Compose,
    FocusAgents,
    HistoryNoise,
    PoseDropout,
    RandomHistoryTruncation,
    RandomMirror,
    RandomRotation,
    RandomTranslation,
    last_observed,
    mirror,
    rotate,
    training_transforms,
    translate,
    truncate_history,
    wrap_angle,
)
from hstorch.data.windows import Scene
from hstorch.pose import EARS, EYES, head_yaw_from_keypoints
from hstorch.pose.skeleton import INDEX, walking_skeleton


def make_scene(seed: int = 0, A: int = 4, T: int = 20, H: int = 8) -> Scene:
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(A, T, 2)).cumsum(1).astype(np.float32) + 5
    yaw = rng.uniform(-math.pi, math.pi, size=(A, T)).astype(np.float32)
    kp = rng.normal(scale=0.3, size=(A, T, 33, 3)).astype(np.float32)
    # a head that looks along yaw: eyes 10 cm in front of the ears
    fwd = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    for i in EARS:
        kp[:, :, i, :2] = 0.0
    for i in EYES:
        kp[:, :, i, :2] = 0.1 * fwd
    pos[0, 2] = np.nan
    return Scene(positions=pos, score_mask=np.array([True] * (A - 1) + [False]), agent_ids=np.arange(A),
                 num_hist=H, dt=0.4, keypoints=kp, head_yaw=yaw[..., None], recording="t")


@settings(max_examples=40, deadline=None)
@given(st.floats(-math.pi, math.pi), st.integers(0, 1000))
def test_rotation_is_consistent_across_features(angle, seed):
    s = make_scene(seed)
    pivot = np.array([1.0, -2.0], np.float32)
    r = rotate(s, angle, pivot)
    c, si = math.cos(angle), math.sin(angle)
    R = np.array([[c, -si], [si, c]])
    np.testing.assert_allclose(r.positions, (s.positions - pivot) @ R.T + pivot, atol=1e-4)
    assert np.isnan(r.positions[0, 2]).all()  # missing stays missing
    # keypoints turn about the body, z is untouched
    np.testing.assert_allclose(r.keypoints[..., :2], s.keypoints[..., :2] @ R.T, atol=1e-5)
    np.testing.assert_array_equal(r.keypoints[..., 2], s.keypoints[..., 2])
    # head yaw turns by the angle and stays what the rotated keypoints say
    np.testing.assert_allclose(np.cos(r.head_yaw[..., 0] - head_yaw_from_keypoints(r.keypoints)), 1, atol=1e-4)
    d = wrap_angle(r.head_yaw - s.head_yaw - angle)
    np.testing.assert_allclose(d, 0, atol=1e-5)
    assert (r.head_yaw >= -math.pi).all() and (r.head_yaw < math.pi).all()


def test_translation_moves_positions_only():
    s = make_scene()
    t = translate(s, np.array([3.0, -1.0]))
    np.testing.assert_allclose(t.positions, s.positions + [3.0, -1.0], atol=1e-5)
    np.testing.assert_array_equal(t.keypoints, s.keypoints)
    np.testing.assert_array_equal(t.head_yaw, s.head_yaw)


def test_random_rotation_keeps_distances():
    s = make_scene()
    r = RandomRotation()(s, np.random.default_rng(1))
    d0 = np.linalg.norm(s.positions[1] - s.positions[2], axis=-1)
    d1 = np.linalg.norm(r.positions[1] - r.positions[2], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-4)
    assert not np.allclose(r.positions[1], s.positions[1])


def test_truncation_hides_history_start_and_unscores_empty_agents():
    s = make_scene()
    s.positions[1, 3:8] = np.nan  # agent 1 is only seen at steps 0..2 (and 2 is visible)
    t = truncate_history(s, 3)
    assert np.isnan(t.positions[:, :3]).all() and np.isnan(t.keypoints[:, :3]).all()
    assert np.isnan(t.head_yaw[:, :3]).all()
    np.testing.assert_array_equal(t.positions[2:, 3:], s.positions[2:, 3:])
    assert t.score_mask.tolist() == [True, False, True, False]
    with pytest.raises(ValueError):
        truncate_history(s, 8)


def test_random_truncation_keeps_the_current_step():
    s = make_scene()
    rng = np.random.default_rng(0)
    drops = set()
    for _ in range(200):
        t = RandomHistoryTruncation()(s, rng)
        drops.add(int(np.isnan(t.positions[3, :8, 0]).sum()))
        assert np.isfinite(t.positions[3, 7]).all()
    assert drops == set(range(8))


def test_focus_agents_keeps_focus_and_nearest():
    A = 10
    pos = np.full((A, 20, 2), np.nan, np.float32)
    pos[:, :, 0] = np.arange(A, dtype=np.float32)[:, None] ** 2  # agent i at x = i^2
    pos[:, :, 1] = 0
    s = Scene(pos, score_mask=np.eye(A, dtype=bool)[4], agent_ids=np.arange(A), num_hist=8, dt=0.4)
    kept = FocusAgents(3)(s, np.random.default_rng(0))
    assert kept.agent_ids.tolist() == [3, 4, 5]  # focus 4 (the only scored) at 16; 9 and 25 are nearest
    assert kept.score_mask.tolist() == [False, True, False]
    assert FocusAgents(20)(s, np.random.default_rng(0)) is s


def test_last_observed():
    pos = np.full((2, 5, 2), np.nan, np.float32)
    pos[0, 1] = [1, 1]
    pos[0, 3] = [3, 3]
    out = last_observed(pos, num_hist=4)
    np.testing.assert_array_equal(out[0], [3, 3])
    assert np.isnan(out[1]).all()


def test_compose_is_reproducible_by_seed():
    s = make_scene()
    aug = training_transforms(max_agents=3)
    a = aug(s, np.random.default_rng(5))
    b = aug(s, np.random.default_rng(5))
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.num_agents == 3
    assert isinstance(Compose([RandomTranslation(1.0)])(s, np.random.default_rng(0)), Scene)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.5, 2.0), st.integers(0, 1000))
def test_scale_stretches_positions_and_speeds_only(factor, seed):
    from hstorch.data.transforms import RandomScale, scale

    s = make_scene(seed)
    pivot = np.array([3.0, -1.0], np.float32)
    r = scale(s, factor, pivot)
    np.testing.assert_allclose(r.positions, (s.positions - pivot) * factor + pivot, rtol=1e-5, atol=1e-4)
    v, rv = np.diff(s.positions, axis=1), np.diff(r.positions, axis=1)
    np.testing.assert_allclose(np.linalg.norm(rv, axis=-1), factor * np.linalg.norm(v, axis=-1), rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(r.keypoints, s.keypoints)
    np.testing.assert_array_equal(r.head_yaw, s.head_yaw)
    out = RandomScale(1.2, 1.2)(s, np.random.default_rng(0))
    last = last_observed(s.positions, s.num_hist)
    np.testing.assert_allclose(np.nanmean(last_observed(out.positions, s.num_hist), 0), np.nanmean(last, 0),
                               atol=1e-4)  # about the scene's own centre
    with pytest.raises(ValueError):
        RandomScale(0.0, 1.0)


def test_history_truncation_one_step_share():
    s = make_scene(1)
    rng = np.random.default_rng(0)
    kept = [int(np.isfinite(RandomHistoryTruncation(p_one=0.5)(s, rng).positions[1, :s.num_hist, 0]).sum())
            for _ in range(400)]
    share_one = np.mean(np.array(kept) == 1)
    assert 0.5 < share_one < 0.65  # 0.5 forced plus 1/8 of the rest (the uniform draw can keep one step too)
    assert max(kept) == s.num_hist  # the uniform part still keeps full histories
    with pytest.raises(ValueError):
        RandomHistoryTruncation(p_one=1.5)


def _turn(p: np.ndarray) -> np.ndarray:
    """The signed turn (z of the cross product) between consecutive steps of each track, [A, T-2]."""
    d = np.diff(p, axis=1)
    return d[:, :-1, 0] * d[:, 1:, 1] - d[:, :-1, 1] * d[:, 1:, 0]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 1000), st.floats(-5, 5))
def test_mirror_reflects_every_feature_consistently(seed, py):
    s = make_scene(seed)
    pivot = np.array([3.0, py], np.float32)
    m = mirror(s, pivot)
    np.testing.assert_allclose(m.positions[..., 0], s.positions[..., 0])
    np.testing.assert_allclose(m.positions[..., 1], 2 * py - s.positions[..., 1], atol=1e-5)
    assert np.isnan(m.positions[0, 2]).all()  # missing stays missing
    # distances and speeds are kept, every turn changes its sign
    d0 = np.linalg.norm(s.positions[:, None] - s.positions[None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(m.positions[:, None] - m.positions[None], axis=-1), d0, atol=1e-4)
    np.testing.assert_allclose(_turn(m.positions), -_turn(s.positions), atol=1e-3)
    # the head yaw changes sign and still agrees with the mirrored keypoints
    np.testing.assert_allclose(np.cos(m.head_yaw[..., 0] - head_yaw_from_keypoints(m.keypoints)), 1, atol=1e-4)
    np.testing.assert_allclose(np.cos(m.head_yaw + s.head_yaw), 1, atol=1e-5)
    # twice is the identity
    mm = mirror(m, pivot)
    np.testing.assert_allclose(mm.positions, s.positions, atol=1e-5)
    np.testing.assert_allclose(mm.keypoints, s.keypoints, atol=1e-6)
    np.testing.assert_allclose(np.cos(mm.head_yaw - s.head_yaw), 1, atol=1e-5)
    np.testing.assert_array_equal(mm.score_mask, s.score_mask)


def test_mirror_keeps_a_left_hand_on_the_left():
    # a walker heading +x at yaw 0 has its left wrist at +y; heading +x in the mirror image it must still be
    # the left wrist that is on the walker's left (+y), though the landmark that was there is the right one
    kp = walking_skeleton(np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1))[None, :, None].repeat(20, 2)
    kp = kp[0].astype(np.float32)  # [1, 20, 33, 3]
    s = make_scene(0, A=1)
    s = Scene(positions=s.positions, score_mask=np.ones(1, bool), agent_ids=np.arange(1), num_hist=8, dt=0.4,
              keypoints=kp, head_yaw=np.zeros((1, 20, 1), np.float32), recording="t")
    lw, rw = INDEX["left_wrist"], INDEX["right_wrist"]
    assert (s.keypoints[..., lw, 1] > 0).all() and (s.keypoints[..., rw, 1] < 0).all()
    m = mirror(s)
    assert (m.keypoints[..., lw, 1] > 0).all() and (m.keypoints[..., rw, 1] < 0).all()
    np.testing.assert_allclose(m.keypoints[..., lw, :], s.keypoints[..., rw, :] * np.array([1, -1, 1]), atol=1e-6)


def test_random_mirror_probability_and_composition():
    s = make_scene(1)
    rng = np.random.default_rng(0)
    assert RandomMirror(0.0)(s, rng) is s
    flipped = RandomMirror(1.0)(s, rng)
    assert not np.allclose(np.nan_to_num(flipped.positions), np.nan_to_num(s.positions))
    hits = sum(RandomMirror(0.5)(s, rng) is not s for _ in range(400))
    assert 150 < hits < 250
    with pytest.raises(ValueError, match="p must be"):
        RandomMirror(1.5)
    names = [type(t).__name__ for t in training_transforms(14, mirror=True).transforms]
    assert names.index("RandomMirror") < names.index("RandomRotation")
    assert "RandomMirror" not in [type(t).__name__ for t in training_transforms(14).transforms]


def test_train_config_switches_the_mirror_on():
    from hstorch.train.data import augmentation
    from hstorch.train.trainer import TrainConfig

    on = [type(t).__name__ for t in augmentation(TrainConfig(mirror=True)).transforms]
    off = [type(t).__name__ for t in augmentation(TrainConfig()).transforms]
    assert "RandomMirror" in on and "RandomMirror" not in off


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), std=st.floats(0.01, 0.5))
def test_history_noise_moves_observed_history_only(seed, std):
    """history_noise: Gaussian noise on every observed history position, of about the asked std; the
    future (what the loss scores), missing positions and the other features stay as they were."""
    s = make_scene(seed % 7, A=6, T=20, H=8)
    out = HistoryNoise(std)(s, np.random.default_rng(seed))
    H = s.num_hist
    assert np.array_equal(np.isnan(out.positions), np.isnan(s.positions))  # missing stays missing
    np.testing.assert_array_equal(out.positions[:, H:], s.positions[:, H:])
    d = (out.positions[:, :H] - s.positions[:, :H])[np.isfinite(s.positions[:, :H])]
    # every one moved, but for a draw below float32's spacing at the position (seed 4827: one of 94)
    assert d.size and (d == 0).sum() <= max(1, d.size // 50)
    # 5 standard errors: a 3-sigma bound fails by chance in one example of 370, so in about one run of 15
    assert 0.4 * std < d.std() < 1.8 * std and abs(d.mean()) < 5 * std / math.sqrt(d.size) + 1e-6
    assert out.keypoints is s.keypoints and out.head_yaw is s.head_yaw
    assert np.array_equal(out.score_mask, s.score_mask)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), p=st.floats(0.05, 1.0))
def test_pose_dropout_hides_whole_agents_pose_and_nothing_else(seed, p):
    """pose_dropout: an agent's keypoints and head yaw go together over the whole window, for about a share p
    of the agents; positions, the score mask and the other agents' pose stay as they were."""
    s = make_scene(seed % 7, A=400, T=4, H=2)
    out = PoseDropout(p)(s, np.random.default_rng(seed))
    hidden = np.isnan(out.keypoints).all((1, 2, 3))  # [A]
    assert np.array_equal(hidden, np.isnan(out.head_yaw).all((1, 2)))  # the two together
    np.testing.assert_array_equal(out.keypoints[~hidden], s.keypoints[~hidden])
    np.testing.assert_array_equal(out.head_yaw[~hidden], s.head_yaw[~hidden])
    assert not np.isnan(out.keypoints[~hidden]).any()  # nobody half-hidden
    assert abs(hidden.mean() - p) < 5 * math.sqrt(p * (1 - p) / 400) + 1e-9
    assert out.positions is s.positions and np.array_equal(out.score_mask, s.score_mask)
    assert not np.isnan(s.keypoints).any()  # the input untouched


def test_pose_dropout_is_off_by_default_checked_and_leaves_a_scene_without_pose_alone():
    from dataclasses import replace

    from hstorch.train.data import augmentation
    from hstorch.train.trainer import TrainConfig

    assert "PoseDropout" not in [type(t).__name__ for t in augmentation(TrainConfig()).transforms]
    on = augmentation(TrainConfig(pose_dropout=0.3)).transforms
    assert [t.p for t in on if isinstance(t, PoseDropout)] == [0.3]
    bare = replace(make_scene(0), keypoints=None, head_yaw=None)
    assert PoseDropout(1.0)(bare, np.random.default_rng(0)) is bare
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="p must be in"):
            PoseDropout(bad)
    for bad in (-0.1, 2, True, "0.3"):
        with pytest.raises(ValueError, match="pose_dropout"):
            TrainConfig(pose_dropout=bad)


def test_history_noise_is_off_by_default_and_checked():
    from hstorch.train.data import augmentation
    from hstorch.train.trainer import TrainConfig

    assert "HistoryNoise" not in [type(t).__name__ for t in augmentation(TrainConfig()).transforms]
    on = augmentation(TrainConfig(history_noise=0.05)).transforms
    assert [t.std for t in on if isinstance(t, HistoryNoise)] == [0.05]
    with pytest.raises(ValueError, match="std must be positive"):
        HistoryNoise(0.0)
    with pytest.raises(ValueError, match="history_noise"):
        TrainConfig(history_noise=-0.1)
