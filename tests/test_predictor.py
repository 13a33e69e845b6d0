import math
import warnings

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch import Detection, Predictor, create_model
from hstorch.data import eth_ucy
from hstorch.data.dataset import SceneBatch
from hstorch.deploy import DetectionError
from hstorch.deploy.predictor import grid_density, mixture_density
from hstorch.models.hst import PRESETS, HumanSceneTransformer

TINY = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0)
TINY_KP = TINY.replace(features=["position", "keypoints", "head_yaw"])


def tiny(cfg=TINY) -> HumanSceneTransformer:
    torch.manual_seed(0)
    return HumanSceneTransformer(cfg).eval()


def walk(k: int, i: int) -> tuple[float, float]:
    """Person i at step k of a regular 0.4 s stream: a straight walk."""
    return (0.5 * i + 1.1 * k * 0.4, 2.0 - 0.3 * i * k * 0.4)


def test_predict_matches_the_model_on_the_same_history():
    model = tiny()
    p = Predictor(model, dt=0.4)
    for k in range(8):
        p.update(10 + 0.4 * k, {f"p{i}": walk(k, i) for i in range(3)})
    out = p.predict()
    assert out.track_ids == ["p0", "p1", "p2"]
    pos = torch.tensor([[[walk(k, i) for k in range(8)] for i in range(3)]], dtype=torch.float32)
    pos = torch.cat([pos, torch.full((1, 3, 12, 2), math.nan)], 2)
    ref = model.forecast(SceneBatch(pos, torch.ones(1, 3, dtype=torch.bool), num_hist=8, dt=0.4))
    assert out.means.shape == (3, 12, 3, 2) and out.covariances.shape == (3, 12, 3, 2, 2)
    np.testing.assert_allclose(out.means, ref.means[0].double().numpy(), atol=1e-4)
    np.testing.assert_allclose(out.covariances, ref.covariance[0].double().numpy(), atol=1e-4)
    np.testing.assert_allclose(out.weights, ref.probs[0].double().numpy(), atol=1e-6)
    assert out.weights.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(out.times, 10 + 0.4 * 7 + 0.4 * np.arange(1, 13))
    t = out["p1"]
    np.testing.assert_allclose(t.most_likely, t.means[:, int(np.argmax(t.weights))])
    assert t.last_seen == pytest.approx(12.8)
    assert dict(out.items()).keys() == {"p0", "p1", "p2"}
    with pytest.raises(KeyError, match="nobody"):
        out["nobody"]


def test_caller_frame_far_from_the_origin_keeps_precision():
    """The same scene 1000 km away predicts the same relative futures (the predictor works in float64
    relative to the scene before the model sees float32)."""
    outs = []
    for offset in (0.0, 1e6):
        p = Predictor(tiny(), dt=0.4)
        for k in range(8):
            p.update(0.4 * k, {i: np.add(walk(k, i), offset) for i in range(3)})
        outs.append(p.predict().means - offset)
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-4)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.05, 0.35), min_size=12, max_size=40), st.floats(-2, 2), st.floats(-2, 2))
def test_irregular_timestamps_resample_a_linear_walk_exactly(gaps, vx, vy):
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    times = np.cumsum([1.0, *gaps])
    for t in times:
        p.update(t, {"a": (3 + vx * t, -1 + vy * t)})
    ids, pos, kp, yaw = p.history()
    grid = times[-1] - 0.4 * np.arange(7, -1, -1)
    expect = np.stack([3 + vx * grid, -1 + vy * grid], -1)
    seen = grid >= times[0] - 1e-9
    assert ids == ["a"] and kp is None and yaw is None
    np.testing.assert_allclose(pos[0][seen], expect[seen], atol=1e-9)
    assert np.isnan(pos[0][~seen]).all()


def reference_history(obs: dict, now: float, dt: float, H: int, max_gap: float) -> dict:
    """Per track, one grid time at a time: what ``Predictor.history`` promises (module docstring)."""
    eps = 1e-6 * dt
    grid = now - dt * np.arange(H - 1, -1, -1)
    out = {}
    for tid, rows in obs.items():
        ts = [r[0] for r in rows]
        pos = np.full((H, 2), np.nan)
        kp = np.full((H, 33, 3), np.nan, dtype=np.float32)
        for h, g in enumerate(grid):
            on = [r for r in rows if abs(r[0] - g) <= eps]
            before = [r for r in rows if r[0] <= g + eps]
            after = [r for r in rows if r[0] > g + eps]
            if on:
                pos[h] = on[-1][1]
            elif before and after and after[0][0] - before[-1][0] <= max_gap + eps:
                (t0, p0, _), (t1, p1, _) = before[-1], after[0]
                pos[h] = p0 + (g - t0) / (t1 - t0) * (p1 - p0)
            best = None  # the nearest observation with keypoints, the earliest on a tie
            for t, _, k in rows:
                if k is not None and abs(t - g) <= dt / 2 + eps and (best is None or abs(t - g) < abs(best[0] - g)):
                    best = (t, k)
            if best is not None:
                kp[h] = best[1]
        if np.isfinite(pos).any() and ts:
            out[tid] = (pos, kp)
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.03, 0.6), st.sets(st.integers(0, 4), max_size=5), st.booleans()),
                min_size=8, max_size=60))
def test_history_matches_a_per_track_reference(frames):
    """Irregular rates, gaps shorter and longer than max_gap, tracks that come, go and come back, keypoints
    on some detections: the vectorised resampling equals the plain per-track one."""
    dt, H = 0.4, 8
    # the paths wiggle by up to 2 m between frames 1/16 s apart, faster than anyone moves: the jump rule
    # (tested on its own) would restart them, which the reference does not model
    p = Predictor(create_model("constant-velocity"), dt=dt, num_hist=H, num_future=12, buffer=32,
                  restart_on_jump=False)
    obs: dict = {}
    t = 0.0
    for step, (gap, ids, with_kp) in enumerate(frames):
        t += gap
        # forget as the predictor does: a track whose newest observation can no longer reach the grid
        horizon = t - (H - 1) * dt - p.max_gap
        obs = {i: rows for i, rows in obs.items() if rows[-1][0] >= horizon}
        frame = {}
        for i in sorted(ids):
            xy = np.array([i + 0.7 * t, -0.2 * i * t + math.sin(step)])
            # a marker per detection, within a body's reach of its centre (metres)
            k = np.full((33, 3), 0.02 * step + 0.001 * i, dtype=np.float32) if with_kp and i % 2 == 0 else None
            frame[i] = Detection(i, xy, keypoints=k)
            obs.setdefault(i, []).append((t, xy, k))
        p.update(t, list(frame.values()))  # the buffer starts at 32 observations and grows: none is lost
    ids, pos, kp, _ = p.history()
    ref = reference_history(obs, t, dt, H, p.max_gap)
    assert sorted(ids) == sorted(ref)
    for j, i in enumerate(ids):
        np.testing.assert_allclose(pos[j], ref[i][0], atol=1e-9)
        if kp is not None:
            np.testing.assert_array_equal(kp[j], ref[i][1])
        else:
            assert np.isnan(ref[i][1]).all()


@pytest.mark.parametrize("hz", [60, 100, 250])
def test_a_fast_tracker_keeps_its_whole_history(hz):
    """At a detection rate whose history span holds more observations than the buffer, the buffer grows:
    every grid step is seen, with the keypoints and yaw of the nearest observation, as with a buffer that
    never needed to grow."""
    small = Predictor(tiny(TINY_KP), dt=0.4, buffer=16)
    big = Predictor(tiny(TINY_KP), dt=0.4, buffer=4096)
    for k in range(int(6 * hz)):
        t = k / hz
        frame = [Detection("a", (t, 0.5 * t), keypoints=np.full((33, 3), k / 1024, np.float32) if k % 7 == 0 else None,
                           head_yaw=0.01 * k if k % 5 == 0 else None), Detection("b", (-t, 1.0))]
        small.update(t, frame)
        big.update(t, frame)
    assert small.buffer > 16
    (ids, pos, kp, yaw), ref = small.history(), big.history()
    assert ids == ref[0] and np.isfinite(pos).all()
    np.testing.assert_array_equal(pos, ref[1])
    np.testing.assert_array_equal(kp, ref[2])
    np.testing.assert_array_equal(yaw, ref[3])
    assert np.isfinite(kp[0, :, 0, 0]).all() and np.isfinite(yaw[0]).all()


def test_forecast_is_a_mapping_of_tracks():
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(3):
        p.update(0.4 * k, {"a": walk(k, 0), 7: walk(k, 1)})
    f = p.predict()
    assert list(f.keys()) == ["a", 7] and f.get("nobody") is None and 7 in f and "b" not in f
    assert [v.track_id for v in f.values()] == ["a", 7]
    np.testing.assert_array_equal(dict(f.items())[7].most_likely, f.most_likely[1])
    with pytest.raises(KeyError, match="not in this forecast"):
        f["b"]


def test_a_forecast_as_a_table_holds_every_track_step_and_mode():
    p = Predictor(tiny(), dt=0.4)
    for k in range(3):
        p.update(0.4 * k, {"a": walk(k, 0), 7: walk(k, 1)})
    f = p.predict()
    df = f.to_frame()
    A, F, M = f.means.shape[:3]
    assert len(df) == A * F * M and df.agent_id.tolist()[:: F * M] == ["a", 7]
    assert (df.future_time.to_numpy() == np.tile(np.repeat(f.times, M), A)).all()
    for a, track in enumerate(f.track_ids):
        mine = df[df.agent_id == track]
        np.testing.assert_allclose(mine[["mean_x", "mean_y"]].to_numpy().reshape(F, M, 2), f.means[a])
        np.testing.assert_allclose(mine[mine.most_likely][["mean_x", "mean_y"]].to_numpy(), f.most_likely[a])
        np.testing.assert_allclose(mine.cov_xy.to_numpy().reshape(F, M), f.covariances[a, :, :, 0, 1], rtol=1e-6)
    np.testing.assert_allclose(df.weight.to_numpy()[:M], f.weights)
    top = f.to_frame(modes=2)  # the two most likely modes' rows only, as they are in the whole table
    kept = sorted(np.argsort(-f.weights)[:2].tolist())
    assert len(top) == A * F * 2 and sorted(top["mode"].unique().tolist()) == kept
    assert int(np.argmax(f.weights)) in kept and top.most_likely.sum() == A * F
    pd.testing.assert_frame_equal(top, df[df["mode"].isin(kept)].reset_index(drop=True))
    assert len(f.to_frame(modes=M + 5)) == len(df)
    with pytest.raises(ValueError, match="modes must be >= 1"):
        f.to_frame(modes=0)
    p.update(10.0, {})  # everyone forgotten
    assert p.predict().to_frame().empty


def test_keypoints_just_before_the_history_span_are_still_the_nearest():
    """The resampling reads only the newest columns of its buffers; an observation with keypoints a little
    more than the last one before the span's start, but within dt / 2 of it, is still found."""
    p = Predictor(tiny(TINY_KP), dt=0.4)
    kp = np.full((33, 3), 0.7, dtype=np.float32)
    now = 10.0
    start = now - 0.4 * 7  # the first grid time
    p.update(start - 0.18, [Detection("a", (0.0, 0.0), keypoints=kp)])
    p.update(start - 0.08, [Detection("a", (0.1, 0.0))])
    for k in range(8):
        p.update(start + 0.4 * k, [Detection("a", (0.2 + 0.4 * k, 0.0))])
    _, _, kps, _ = p.history()
    assert (kps[0, 0] == np.float32(0.7)).all() and np.isnan(kps[0, 1:]).all()


def test_tracks_appear_vanish_and_reappear():
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(8):
        frame = {"stay": walk(k, 0)}
        if k in (0, 1, 5, 6, 7):  # away for three steps: a gap wider than max_gap (0.8 s)
            frame["gap"] = walk(k, 1)
        if k >= 6:
            frame["new"] = walk(k, 2)
        p.update(0.4 * k, frame)
    ids, pos, _, _ = p.history()
    assert set(ids) == {"stay", "gap", "new"}
    gap = pos[ids.index("gap")]
    assert np.isfinite(gap[[0, 1, 5, 6, 7]]).all() and np.isnan(gap[2:5]).all()
    new = pos[ids.index("new")]
    assert np.isnan(new[:6]).all() and np.isfinite(new[6:]).all()
    # a one-step miss is bridged by interpolation
    p.update(0.4 * 8, {"stay": walk(8, 0), "new": walk(8, 2)})
    p.update(0.4 * 9, {"stay": walk(9, 0), "new": walk(9, 2), "gap": walk(9, 1)})
    ids, pos, _, _ = p.history()
    np.testing.assert_allclose(pos[ids.index("gap")][-2], walk(8, 1), atol=1e-9)
    # a track not seen for longer than the history span is forgotten; the others remain
    for k in range(10, 20):
        p.update(0.4 * k, {"stay": walk(k, 0)})
    assert p.track_ids == ["stay"]
    out = p.predict()
    assert out.track_ids == ["stay"]
    assert np.isfinite(out.means).all()


def test_frames_further_apart_than_max_gap_warn_once_and_the_advice_fills_the_history():
    """A 1 Hz detector for a 0.4 s model (max_gap 0.8 s): most history steps stay missing, and the
    predictor says so once, with the max_gap that bridges its frames; with that, every step is filled.
    Frames at the model's rate, or faster, say nothing."""
    def stream(p, period, n=10):
        for k in range(n):
            p.update(period * k, {"a": (1.3 * period * k, -0.2 * period * k)})
        return p.history()[1][0]

    model = create_model("constant-velocity")
    with pytest.warns(UserWarning, match=r"every 1 s .* max_gap=0\.8 s.* about 2\.5 times .*\(here 2\.5\)") as got:
        pos = stream(Predictor(model, dt=0.4, num_hist=8, num_future=12), 1.0)
    assert len(got) == 1 and np.isnan(pos).all(-1).sum() >= 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pos = stream(Predictor(model, dt=0.4, num_hist=8, num_future=12, max_gap=2.5), 1.0)
        assert np.isfinite(pos).all()
        np.testing.assert_allclose(pos[-1] - pos[-2], [1.3 * 0.4, -0.2 * 0.4], atol=1e-9)  # a straight walk
        for period in (0.4, 0.1, 0.75):
            stream(Predictor(model, dt=0.4, num_hist=8, num_future=12), period, n=30)


def test_a_track_missing_now_is_still_predicted_from_its_last_observations():
    p = Predictor(tiny(), dt=0.4)
    for k in range(8):
        p.update(0.4 * k, {"a": walk(k, 0), **({"b": walk(k, 1)} if k < 6 else {})})
    out = p.predict()
    assert out.track_ids == ["a", "b"]
    assert out["b"].last_seen == pytest.approx(0.4 * 5)
    assert np.isfinite(out.means).all()


def test_too_many_people_keeps_those_closest_to_the_robot():
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12, max_agents=3)
    for k in range(8):
        p.update(0.4 * k, {i: (float(i), 0.1 * k) for i in range(40)}, robot_position=(30.2, 0.0))
    out = p.predict()
    assert sorted(out.track_ids) == [29, 30, 31]
    assert len(p.track_ids) == 40  # all are still tracked (more than the 16 initial slots)


@settings(max_examples=20, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.1, 3.1), st.floats(-0.5, 0.5))
def test_detections_in_the_robots_frame_with_its_pose_equal_those_in_the_fixed_frame(x0, y0, yaw0, turn):
    """robot_pose: a tracker's base_link detections of a robot driving an arc, turned into the fixed frame,
    give the histories and forecast of the same people given in that frame (with robot_position)."""
    rng = np.random.default_rng(0)
    start, vel = rng.uniform(-6, 6, (4, 2)), rng.normal(0, 1, (4, 2))
    kp, yaw = rng.normal(0, 0.3, (4, 33, 3)).astype(np.float32), rng.uniform(-3, 3, 4)
    fixed, robot = Predictor(tiny(TINY_KP), dt=0.4, max_agents=3), Predictor(tiny(TINY_KP), dt=0.4, max_agents=3)
    for k in range(10):
        t = 0.4 * k
        th = yaw0 + turn * t  # the robot's pose in the fixed frame
        rx, ry = x0 + 0.8 * t * math.cos(th), y0 + 0.8 * t * math.sin(th)
        c, s = math.cos(th), math.sin(th)
        world = start + vel * t + np.array([x0, y0])
        kp_world = kp.copy()
        kp_world[..., :2] = kp[..., :2] @ np.array([[c, s], [-s, c]], np.float32)
        fixed.update(t, [Detection(i, world[i], kp_world[i], (yaw[i] + th + math.pi) % (2 * math.pi) - math.pi)
                         for i in range(4)], robot_position=(rx, ry))
        rel = world - (rx, ry)  # the same people as the robot's tracker reports them
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
        robot.update(t, [Detection(i, local[i], kp[i], yaw[i]) for i in range(4)], robot_pose=(rx, ry, th))
    a, b = fixed.history(), robot.history()
    assert a[0] == b[0] and len(a[0]) == 3  # the same three closest to the robot
    np.testing.assert_allclose(b[1], a[1], atol=1e-9)
    np.testing.assert_allclose(b[2], a[2], atol=1e-5)
    np.testing.assert_allclose(np.cos(b[3]), np.cos(a[3]), atol=1e-5)
    np.testing.assert_allclose(robot.predict().means, fixed.predict().means, atol=1e-3)


def test_robot_pose_is_checked():
    p = Predictor(tiny(), dt=0.4)
    with pytest.raises(DetectionError, match="not both"):
        p.update(0.0, {1: (0.0, 0.0)}, robot_position=(0, 0), robot_pose=(0, 0, 0))
    for bad in ((0.0, 0.0), (0.0, math.nan, 1.0), "north"):
        with pytest.raises(DetectionError, match="robot_pose must be a finite"):
            p.update(0.0, {1: (0.0, 0.0)}, robot_pose=bad)
    assert p.timestamp is None  # a rejected frame changes nothing


def test_keypoints_and_head_yaw_take_the_nearest_observation():
    p = Predictor(tiny(TINY_KP), dt=0.4)
    kp = np.ones((33, 3), dtype=np.float32)
    for k in range(16):  # detections at 5 Hz; keypoints only on even detections
        t = 0.2 * k
        det = [Detection("a", (t, 0.0), keypoints=kp * (k / 16) if k % 2 == 0 else None, head_yaw=0.1 * k),
               Detection("b", (0.0, t))]
        p.update(t, det)
    ids, pos, kps, yaw = p.history()
    assert ids == ["a", "b"]
    assert kps.shape == (2, 8, 33, 3) and yaw.shape == (2, 8, 1)
    # the grid is t = 0.2, 0.6, ..., 3.0: detections k = 1, 3, ..., 15, all odd: no keypoints on the grid
    # time itself, but the even neighbours are 0.2 s away (<= dt / 2) and one of them is taken
    assert np.isfinite(kps[0]).all()
    assert set(np.unique(kps[0][:, 0, 0]).tolist()) <= {k / 16 for k in range(0, 16, 2)}
    np.testing.assert_allclose(yaw[0, :, 0], 0.1 * np.arange(1, 16, 2), atol=1e-6)
    assert np.isnan(kps[1]).all() and np.isnan(yaw[1]).all()
    out = p.predict()
    assert np.isfinite(out.means).all()


def test_bad_detections_fail_clearly():
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    with pytest.raises(RuntimeError, match="before any update"):
        p.predict()
    with pytest.raises(DetectionError, match="track 'x'.*not finite"):
        p.update(0.0, {"x": (math.nan, 1.0)})
    with pytest.raises(DetectionError, match="track 7 appears twice"):
        p.update(0.0, [Detection(7, (0, 0)), Detection(7, (1, 1))])
    with pytest.raises(DetectionError, match=r"position must be \(x, y\)"):
        p.update(0.0, {"x": (1.0, 2.0, 3.0)})
    with pytest.raises(DetectionError, match="keypoints must be"):
        p.update(0.0, [Detection("x", (0, 0), keypoints=np.zeros((17, 2)))])
    with pytest.raises(DetectionError, match="needs 'position'"):
        p.update(0.0, {"x": {"pos": (0, 0)}})
    with pytest.raises(DetectionError, match="Detection objects"):
        p.update(0.0, [(0, 0)])
    with pytest.raises(DetectionError, match="not numeric"):
        p.update(0.0, {"x": ("a", "b")})
    with pytest.raises(DetectionError, match="track 'x': keypoints are not numeric"):
        p.update(0.0, {"x": {"position": (0, 0), "keypoints": [["a"] * 3] * 33}})
    mm = np.zeros((33, 3))
    mm[16] = (420.0, -35.0, 310.0)  # a right wrist in millimetres
    with pytest.raises(DetectionError, match=r"track 'x': keypoint kp16 \(right_wrist\) is at \(420, -35, 310\), "
                                             r"523 m from the body centre.*no body reaches 3 m.*Millimetres"):
        p.update(0.0, {"x": {"position": (0, 0), "keypoints": mm}})
    for yaw in ("north", np.array([0.1, 0.2])):
        with pytest.raises(DetectionError, match=r"track 'x': head_yaw must be one number \(radians\)"):
            p.update(0.0, {"x": {"position": (0, 0), "head_yaw": yaw}})
    for missing in (None, math.nan, np.float64("nan")):
        with pytest.raises(DetectionError, match="a detection with no track id"):
            p.update(0.0, {missing: (0, 0), "y": (1, 1)})
    with pytest.raises(DetectionError, match="no track id"):  # a table's row with an empty agent_id
        p.update(0.0, pd.DataFrame({"agent_id": [1.0, math.nan], "x": [0.0, 1.0], "y": [0.0, 1.0]}))
    log = pd.DataFrame({"t": [0.0, 0.0, 0.1], "id": [1, 2, 1], "x": [0.0, 1.0, 0.1], "y": [0.0, 0.0, 0.0]})
    with pytest.raises(DetectionError, match="the frame's table holds 2 timestamps; update.. takes one frame"):
        p.update(0.0, log)  # a whole log in one call
    with pytest.raises(DetectionError, match="the key 'a' holds a Detection of track 'b'"):
        p.update(0.0, {"a": Detection("b", (0.0, 0.0))})  # the key said one track, the detection another
    assert p.timestamp is None  # a rejected frame changes nothing
    p.update(0.5, {"a": Detection("a", (0.0, 0.0))})
    p.reset()
    p.update(1.0, {"x": (0, 0)})
    with pytest.raises(DetectionError, match="time went backwards"):
        p.update(0.5, {"x": (0, 0)})
    with pytest.raises(DetectionError, match="time went backwards or stood still"):
        p.update(1.0, {"x": (0, 0)})
    p.update(3.2, {"x": (0, 0)})
    with pytest.raises(DetectionError, match=r"^at t=3\.6: track 'x' appears twice"):  # not 3.5999999999999996
        p.update(1.2 * 3, [Detection("x", (0, 0)), Detection("x", (1, 1))])
    with pytest.raises(DetectionError, match="finite number"):
        p.update(math.inf, {})
    with pytest.raises(DetectionError, match="is a float32, which there resolves only 128 s"):
        p.update(np.float32(1.7e9), {})
    p.update(3.7, {})  # an empty frame is fine
    p.update(3.8, {"x": {"position": (0, 0), "head_yaw": np.array([0.5])}})  # an array of one number is one
    assert p.predict().track_ids == ["x"]
    with pytest.raises(ValueError, match="dt must be"):
        Predictor(create_model("constant-velocity"), dt=0.0)


def test_from_pretrained_and_from_checkpoint(tmp_path):
    from hstorch.train.checkpoint import save_checkpoint

    p = Predictor.from_pretrained("eth_ucy-zara1")
    assert p.dt == 0.4 and p.num_hist == 8 and p.num_future == 12
    model = tiny()
    save_checkpoint(tmp_path / "ck", model, {"dt": 0.5})
    q = Predictor.from_checkpoint(tmp_path / "ck")
    assert q.dt == 0.5
    lone = tmp_path / "robot" / "hst.safetensors"  # the model file alone, copied onto a robot
    lone.parent.mkdir()
    lone.write_bytes((tmp_path / "ck" / "model.safetensors").read_bytes())
    assert Predictor.from_checkpoint(lone).dt == 0.5
    save_checkpoint(tmp_path / "nodt", model, {})
    with pytest.raises(ValueError, match="pass dt="):
        Predictor.from_checkpoint(tmp_path / "nodt")
    assert Predictor.from_checkpoint(tmp_path / "nodt", dt=0.25).dt == 0.25
    # dt is the model's step, not the detection rate: another one is refused, the same one accepted
    for make in (lambda **kw: Predictor.from_pretrained("eth_ucy-zara1", **kw),
                 lambda **kw: Predictor.from_checkpoint(tmp_path / "ck", **kw)):
        with pytest.raises(ValueError, match="trained on steps of 0.[45] s.*any rate"):
            make(dt=0.1)
    assert Predictor.from_checkpoint(tmp_path / "ck", dt=0.5).dt == 0.5
    # the steps the model reads and predicts are its own
    with pytest.raises(ValueError, match="num_hist=3: this model reads 8 history steps"):
        Predictor(model, dt=0.4, num_hist=3)
    with pytest.raises(ValueError, match="num_future=20: this model predicts 12 steps"):
        Predictor(model, dt=0.4, num_future=20)
    assert Predictor(model, dt=0.4, num_future=6).num_future == 6


def test_the_constructor_loads_what_a_name_or_path_names(tmp_path):
    from hstorch.train.checkpoint import save_checkpoint

    frames = [(0.4 * k, {i: walk(k, i) for i in range(3)}) for k in range(8)]

    def forecast(p: Predictor) -> np.ndarray:
        for t, people in frames:
            p.update(t, people)
        return p.predict().means

    by_name = Predictor("eth_ucy-zara1")  # a pretrained name, as from_pretrained takes it
    assert by_name.dt == 0.4 and by_name.num_hist == 8
    np.testing.assert_array_equal(forecast(by_name), forecast(Predictor.from_pretrained("eth_ucy-zara1")))
    model = tiny()
    save_checkpoint(tmp_path / "ck", model, {"dt": 0.5})
    for spec in (tmp_path / "ck", str(tmp_path / "ck"), tmp_path / "ck" / "model.safetensors"):
        assert Predictor(spec).dt == 0.5  # a run folder or a model file, as a Path or a str
    with pytest.raises(ValueError, match="trained on steps of 0.4 s"):
        Predictor("eth_ucy-zara1", dt=0.1)
    with pytest.raises(FileNotFoundError, match="nor is 'eth_ucy-zar1' a pretrained name.*eth_ucy-zara1"):
        Predictor("eth_ucy-zar1")
    with pytest.raises(ValueError, match="'eth_ucy-zar1' is not a pretrained name.*eth_ucy-zara1"):
        Predictor.from_pretrained("eth_ucy-zar1")


def test_bf16_predictions_stay_close_to_float32():
    preds = []
    for bf16 in (False, True):
        p = Predictor.from_pretrained("eth_ucy-zara1", bf16=bf16)
        for k in range(8):
            p.update(0.4 * k, {i: walk(k, i) for i in range(6)})
        preds.append(p.predict())
    f32, b16 = preds
    assert b16.means.dtype == np.float64 and np.isfinite(b16.means).all()
    assert 0 < np.abs(b16.means - f32.means).max() < 0.1  # bf16 changes the numbers, by centimetres
    np.testing.assert_allclose(b16.weights, f32.weights, atol=0.05)
    # an HST runs as a bf16 copy; the caller's model stays float32
    model = Predictor.from_pretrained("eth_ucy-zara1").model
    p = Predictor(model, dt=0.4, bf16=True)
    assert p.model is not model and p.model.dtype == torch.bfloat16 and model.dtype == torch.float32


def test_replay_of_a_single_frame_and_of_nothing(tmp_path, capsys):
    """One frame: replayed, its step said to be unknown (it crashed formatting None); no rows: refused."""
    from hstorch.cli import main

    (tmp_path / "one.csv").write_text("timestamp,agent_id,x,y\n0.0,1,0.5,0.5\n")
    assert main(["replay", "--recording", str(tmp_path / "one.csv"), "--pretrained", "eth_ucy-zara1",
                 "--out", str(tmp_path / "r1"), "--gif-frames", "1"]) == 0
    assert "replayed 1 frames of one (dt unknown: a single frame" in capsys.readouterr().out
    (tmp_path / "none.csv").write_text("timestamp,agent_id,x,y\n")
    with pytest.warns(UserWarning, match="no data rows"):
        assert main(["replay", "--recording", str(tmp_path / "none.csv"), "--pretrained", "eth_ucy-zara1",
                     "--out", str(tmp_path / "r0")]) == 2
    assert "recording 'none' has no observed positions to replay" in capsys.readouterr().err


def test_replay_of_a_slow_log_warns_and_max_gap_bridges_its_frames(tmp_path):
    """A 1 Hz log for a 0.4 s model: `hst replay` passes on the predictor's warning, and --max-gap 2.5
    bridges the frames (no warning)."""
    import pandas as pd

    from hstorch.cli import main

    rows = [(float(k), i, 1.2 * k, 2.0 * i) for k in range(12) for i in range(3)]
    pd.DataFrame(rows, columns=["timestamp", "agent_id", "x", "y"]).to_csv(tmp_path / "slow.csv", index=False)
    base = ["replay", "--recording", str(tmp_path / "slow.csv"), "--pretrained", "eth_ucy-zara1", "--gif-frames", "0"]
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "replay.gif").write_bytes(b"GIF89a, an earlier replay's")
    with pytest.warns(UserWarning, match=r"more than max_gap=0\.8 s.*--max-gap"):
        assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert not (tmp_path / "a" / "replay.gif").exists()  # --gif-frames 0: no stale GIF left beside the table
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main([*base, "--out", str(tmp_path / "b"), "--max-gap", "2.5"]) == 0


def test_replay_writes_predictions_summary_and_gif(tmp_path, capsys):
    import json

    import pandas as pd
    from PIL import Image

    from hstorch.cli import main

    def grey_image(path):  # noqa: ANN001, ANN202
        with Image.open(path) as im:
            return np.asarray(im.convert("L"), dtype=float)
    from hstorch.data.synthetic import make_demo_recording

    rec = make_demo_recording(num_agents=4, num_steps=14, seed=1)
    rec.to_parquet(tmp_path / "rec.parquet")
    out = tmp_path / "replay"
    assert main(["replay", "--recording", str(tmp_path / "rec.parquet"), "--pretrained", "eth_ucy-zara1",
                 "--out", str(out), "--gif-frames", "3", "--every", "2"]) == 0
    table = pd.read_parquet(out / "predictions.parquet")
    summary = json.loads((out / "summary.json").read_text())
    frames = sorted(rec.tracks["timestamp"].unique())
    assert summary["frames"] == len(frames) and summary["predictions"] == (len(frames) + 1) // 2
    assert set(table["timestamp"].unique()) <= set(frames[::2])
    assert set(table["step"]) == set(range(1, 13)) and set(table["mode"]) == set(range(20))
    assert table.groupby(["timestamp", "agent_id", "step"])["weight"].sum().round(5).eq(1.0).all()
    assert table.groupby(["timestamp", "agent_id", "step"])["most_likely"].sum().eq(1).all()
    assert (table["cov_xx"] > 0).all() and np.isfinite(table[["mean_x", "mean_y"]].to_numpy()).all()
    # a track is predicted at a frame only once it has been seen
    first_seen = rec.tracks.groupby("agent_id")["timestamp"].min()
    assert (table["timestamp"].to_numpy() >= first_seen[table["agent_id"]].to_numpy() - 1e-9).all()
    with Image.open(out / "replay.gif") as gif:
        assert gif.n_frames == 3
    # the cost map beneath: the same frames, darker where people are expected
    shaded = tmp_path / "shaded"
    assert main(["replay", "--recording", str(tmp_path / "rec.parquet"), "--pretrained", "eth_ucy-zara1",
                 "--out", str(shaded), "--gif-frames", "3", "--every", "2", "--occupancy", "0.3"]) == 0
    plain, grey = (grey_image(d / "replay.gif") for d in (out, shaded))
    assert plain.shape == grey.shape and grey.mean() < plain.mean() - 1.0
    assert main(["replay", "--recording", str(tmp_path / "rec.parquet"), "--pretrained", "eth_ucy-zara1",
                 "--out", str(tmp_path / "bad"), "--gif-frames", "2", "--occupancy", "0"]) == 2
    assert "cell size in metres" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_replay_keeps_those_closest_to_the_robot_on_the_path_the_recording_carries(tmp_path):
    import pandas as pd

    from hstorch.data.schema import Recording
    from hstorch.deploy.replay import replay

    n, steps = 12, 10  # people standing 1 m apart on a line; the robot drives along it at 1 m per step
    t = np.repeat(0.4 * np.arange(steps), n)
    rec = Recording(pd.DataFrame({"timestamp": t, "frame": np.repeat(np.arange(steps), n),
                                  "agent_id": np.tile(np.arange(n), steps), "x": np.tile(np.arange(n) * 1.0, steps),
                                  "y": 0.0}), dt=0.4, name="line",
                    meta={"robot": {"timestamp": [0.0, 3.6], "x": [0.3, 9.3], "y": [1.0, 1.0]}})
    pred = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12, max_agents=3)
    res = replay(rec, pred, tmp_path / "r", gif_frames=0, progress=False)
    # and from the file, as `hst replay` reads it (the path travels in the Parquet file's metadata)
    from hstorch.cli import main

    rec.to_parquet(tmp_path / "line.parquet")
    assert main(["replay", "--recording", str(tmp_path / "line.parquet"), "--pretrained", "eth_ucy-zara1",
                 "--max-agents", "3", "--gif-frames", "0", "--out", str(tmp_path / "cli")]) == 0
    for table in (pd.read_parquet(res.predictions), pd.read_parquet(tmp_path / "cli" / "predictions.parquet")):
        for ts, rows in table.groupby("timestamp"):
            robot_x = 0.3 + 2.5 * ts  # 9 m in 3.6 s
            assert set(rows["agent_id"]) == set(np.argsort(np.abs(np.arange(n) - robot_x))[:3]), ts


def test_replay_scores_the_chance_of_a_collision_on_the_robots_own_path(tmp_path, capsys):
    """--collision-radius on a log with the robot's path: a person walking at 1 m/s straight through where the
    robot stands, another 5 m off. Each forecast's chance of anyone within the radius at each step is the
    Forecast's own (collision_probability, every track known); what happened is the truth's distance; the
    steps after the robot's path ends are NaN; a log without a path is refused."""
    import json

    import pandas as pd

    from hstorch.cli import main
    from hstorch.data.schema import Recording
    from hstorch.deploy.replay import replay

    steps = 25
    t = 0.4 * np.arange(steps)
    tracks = pd.concat([pd.DataFrame({"timestamp": t, "agent_id": 1, "x": -5.0 + 0.4 * np.arange(steps), "y": 0.0}),
                        pd.DataFrame({"timestamp": t, "agent_id": 2, "x": -5.0 + 0.4 * np.arange(steps), "y": 5.0})])
    tracks["frame"] = np.rint(tracks["timestamp"] / 0.4).astype(int)
    rec = Recording(tracks.sort_values(["timestamp", "agent_id"]).reset_index(drop=True), dt=0.4, name="cross",
                    meta={"robot": {"timestamp": [0.0, 8.0], "x": [0.0, 0.0], "y": [0.0, 0.0]}})
    pred = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    res = replay(rec, pred, tmp_path / "r", gif_frames=0, progress=False, collision_radius=0.5)
    table = pd.read_csv(res.collisions)
    assert len(table) == steps * 12
    # at 4.0 s (after 10 frames) the walker is 1 m short of the robot: the forecast as a Predictor gives it
    check = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(11):
        check.update(0.4 * k, {1: (-5.0 + 0.4 * k, 0.0), 2: (-5.0 + 0.4 * k, 5.0)})
    want = check.predict().collision_probability([0.0, 0.0], 0.5).anyone
    rows = table[np.isclose(table["timestamp"], 4.0)].sort_values("step")
    np.testing.assert_allclose(rows["chance"][:10], want[:10], atol=1e-9)  # (8.4 and 8.8 s: past the path)
    assert rows["happened"].tolist()[:10] == [0, 1, 1, 0, 0, 0, 0, 0, 0, 0]  # 0.2 m off at 4.8 and 5.2 s
    np.testing.assert_allclose(rows["nearest"][:10], np.abs(-1.0 + 0.4 * np.arange(1, 11)), atol=1e-9)
    assert rows["chance"].iloc[1] > 0.5 and rows["chance"].iloc[8:10].max() < 0.01
    past = table["future_time"] > 8.0 + 1e-9  # the robot's path ends at 8 s: nothing known after
    assert table.loc[past, "chance"].isna().all() and table.loc[~past, "chance"].notna().all()
    summary = json.loads(res.summary.read_text())["collision"]
    assert summary["radius"] == 0.5 and summary["steps"] == int((~past).sum())
    assert res.collision_plot == tmp_path / "r" / "collisions.png" and res.collision_plot.stat().st_size > 10_000
    assert summary["observed"] == pytest.approx(table.loc[~past, "happened"].mean())
    assert summary["skill"] > 0.3
    rec.to_parquet(tmp_path / "cross.parquet")
    assert main(["replay", "--recording", str(tmp_path / "cross.parquet"), "--pretrained", "eth_ucy-zara1",
                 "--gif-frames", "0", "--out", str(tmp_path / "cli"), "--collision-radius", "0.5"]) == 0
    assert "within 0.5 m of the robot on its own path" in capsys.readouterr().out
    bare = Recording(rec.tracks, dt=0.4, name="bare")
    with pytest.raises(ValueError, match="carries no robot path"):
        replay(bare, pred, tmp_path / "b", gif_frames=0, progress=False, collision_radius=0.5)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0, 20), min_size=1, max_size=60), st.floats(0.05, 2.0))
def test_prediction_frames_follow_the_period(times, period):
    """With a period: the first frame, then each first frame at least a period after the last prediction;
    no frame skipped that would have been due."""
    from hstorch.deploy.replay import prediction_frames

    t = np.sort(np.asarray(times))
    k = prediction_frames(t, period=period)
    assert k[0] == 0 and np.all(np.diff(t[k]) >= period * (1 - 1e-9))
    for a, b in zip(k, [*k[1:], len(t)], strict=True):  # the frames between two predictions were not due
        assert np.all(t[a + 1:b] - t[a] < period)
    np.testing.assert_array_equal(prediction_frames(t, every=3), np.arange(0, len(t), 3))


def test_replay_with_a_period_predicts_at_a_robots_cycle(tmp_path, capsys):
    """A log stamped detection by detection (each distinct timestamp a frame): --period 0.4 predicts about
    every 0.4 s, not at each of the hundreds of stamps; --every and --period together are refused."""
    import json

    from test_resample import jittered_log

    from hstorch.cli import main

    jittered_log(4, 60, 0.1, 0.01, seed=5).drop(columns="frame").to_csv(tmp_path / "log.csv", index=False)
    assert main(["replay", "--recording", str(tmp_path / "log.csv"), "--pretrained", "eth_ucy-zara1", "--out",
                 str(tmp_path / "r"), "--gif-frames", "0", "--period", "0.4"]) == 0
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    span = 60 * 0.1 + 3  # the tracks start within 3 s and last 6 s
    assert summary["frames"] > 200 and 6 / 0.4 <= summary["predictions"] <= span / 0.4 + 1
    every_mode = pd.read_parquet(tmp_path / "r" / "predictions.parquet")
    assert main(["replay", "--recording", str(tmp_path / "log.csv"), "--pretrained", "eth_ucy-zara1", "--out",
                 str(tmp_path / "r3"), "--gif-frames", "0", "--period", "0.4", "--modes", "3"]) == 0
    three = pd.read_parquet(tmp_path / "r3" / "predictions.parquet")  # the three most likely modes' rows
    assert len(three) * 20 == len(every_mode) * 3 and three.groupby("timestamp")["mode"].nunique().eq(3).all()
    weights = every_mode.drop_duplicates(["timestamp", "mode"]).sort_values(["timestamp", "weight"],
                                                                           ascending=[True, False])
    top = every_mode.merge(weights.groupby("timestamp").head(3)[["timestamp", "mode"]], on=["timestamp", "mode"])
    pd.testing.assert_frame_equal(three, top)
    capsys.readouterr()
    assert main(["replay", "--recording", str(tmp_path / "log.csv"), "--pretrained", "eth_ucy-zara1", "--out",
                 str(tmp_path / "bad"), "--period", "0"]) == 2
    with pytest.raises(SystemExit, match="--every or --period"):
        main(["replay", "--recording", str(tmp_path / "log.csv"), "--pretrained", "eth_ucy-zara1", "--out",
              str(tmp_path / "bad2"), "--period", "0.4", "--every", "2"])


@pytest.mark.parametrize("ids", ["int", "str"])
def test_replay_writes_its_table_a_row_group_at_a_time(tmp_path, monkeypatch, ids):
    """The predictions go to disk in row groups (a long log does not pile up in memory): the table is the
    same whatever the group size, every forecast's rows in order, with the recording's id type."""
    import pandas as pd
    import pyarrow.parquet as pq

    from hstorch.data.schema import Recording
    from hstorch.data.synthetic import make_demo_recording
    from hstorch.deploy import replay as rp

    rec = make_demo_recording(num_agents=3, num_steps=12, seed=2)
    if ids == "str":
        rec = Recording(rec.tracks.assign(agent_id="p" + rec.tracks["agent_id"].astype(str)), dt=rec.dt,
                        name=rec.name)
    predictor = Predictor.from_pretrained("eth_ucy-zara1")
    whole = rp.replay(rec, predictor, tmp_path / "whole", gif_frames=0, progress=False)
    monkeypatch.setattr(rp, "CHUNK_ROWS", 500)
    parts = rp.replay(rec, predictor, tmp_path / "parts", gif_frames=2, progress=False)
    a, b = pd.read_parquet(whole.predictions), pd.read_parquet(parts.predictions)
    pd.testing.assert_frame_equal(a, b)
    assert pq.ParquetFile(parts.predictions).num_row_groups > 1 == pq.ParquetFile(whole.predictions).num_row_groups
    assert a["agent_id"].map(type).eq(str if ids == "str" else int).all()
    assert list(a["timestamp"]) == sorted(a["timestamp"]) and parts.animation is not None
    assert not list((tmp_path / "parts").glob("*.tmp"))
    calls = {"n": 0}
    predict = predictor.predict

    def failing():  # the model fails half-way through: no table, whole or half, is left behind
        calls["n"] += 1
        if calls["n"] > 6:
            raise RuntimeError("out of memory")
        return predict()

    monkeypatch.setattr(predictor, "predict", failing)
    with pytest.raises(RuntimeError, match="out of memory"):
        rp.replay(rec, predictor, tmp_path / "failed", gif_frames=0, progress=False)
    assert list((tmp_path / "failed").iterdir()) == []


def test_scene_memory_matches_the_windows_the_model_was_trained_on():
    """A model with a scene memory: the Predictor fed a recording frame by frame remembers the same cells
    as the training windows (anyone seen before the history span, the nearest first) and predicts what the
    model predicts on that window."""
    import pandas as pd

    from hstorch.data.dataset import collate_scenes
    from hstorch.data.schema import Recording
    from hstorch.data.windows import WindowIndex
    from hstorch.eval.runner import model_spec

    cfg = TINY.replace(anchor="velocity", scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"),
                       scene_memory=0.5, scene_memory_points=16)
    model = tiny(cfg)
    n, K = 3, 24
    rows = [(0.4 * k, k * 10, i, *walk(k, i)) for k in range(K) for i in range(n)]
    rec = Recording(pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"]), dt=0.4)
    index = WindowIndex(rec, model_spec(model, eth_ucy.PROTOCOL))
    p = Predictor(model, dt=0.4)
    for c in range(K - 12):
        p.update(0.4 * c, {i: walk(c, i) for i in range(n)})
    scene = index.scene(c - 7)  # the window whose current step is c
    assert int(index.starts[c - 7]) == c - 7 and 0 < len(scene.scene_points) <= 16
    centre = np.array([walk(c, i) for i in range(n)]).mean(0)
    np.testing.assert_allclose(p.memory(centre), scene.scene_points, atol=1e-5)
    early = np.floor(np.array([walk(k, i) for k in range(c - 7) for i in range(n)]) / 0.5)
    assert {tuple(q) for q in np.floor(p.memory(centre) / 0.5)} <= {tuple(q) for q in early}  # only the past
    out = p.predict()
    ref = model.forecast(collate_scenes([scene]))
    np.testing.assert_allclose(out.means, ref.means[0].double().numpy(), atol=1e-4)
    p.reset()
    p.update(0.0, {0: (1.0, 1.0)})
    assert p.memory(np.zeros(2)).shape == (0, 2) and np.isfinite(p.predict().means).all()  # nothing remembered yet


WALLS = np.stack([np.linspace(-2.0, 8.0, 21), np.full(21, 3.0)], 1)  # [21, 2] a wall along y = 3 m


@pytest.mark.parametrize(("memory", "radius"), [(0.0, 0.0), (0.5, 0.0), (0.0, 1.0), (0.5, 1.0)])
def test_static_scene_points_reach_the_model_as_in_the_training_windows(memory, radius):
    """A model with a point-cloud scene encoder: the Predictor given the recording's static points (and,
    with a scene memory, remembering the cells; with HSTConfig.scene_radius, keeping those near the people,
    as the windows do) predicts what the model predicts on the same window."""
    from hstorch.data.dataset import collate_scenes
    from hstorch.data.schema import Recording
    from hstorch.data.windows import WindowIndex
    from hstorch.eval.runner import model_spec

    cfg = TINY.replace(anchor="velocity", scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"),
                       scene_memory=memory, scene_memory_points=16, scene_radius=radius)
    model = tiny(cfg)
    n, K = 3, 24
    rows = [(0.4 * k, k * 10, i, *walk(k, i)) for k in range(K) for i in range(n)]
    rec = Recording(pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"]), dt=0.4,
                    meta={"scene_points": {"x": WALLS[:, 0].tolist(), "y": WALLS[:, 1].tolist()}})
    index = WindowIndex(rec, model_spec(model, eth_ucy.PROTOCOL))
    p = Predictor(model, dt=0.4, scene_points=rec.scene_points())
    for c in range(K - 12):
        p.update(0.4 * c, {i: walk(c, i) for i in range(n)})
    scene = index.scene(c - 7)  # the window whose current step is c
    seen = np.array([walk(k, i) for k in range(c - 7, c + 1) for i in range(n)])  # the window's history
    near = ((WALLS >= seen.min(0) - radius) & (WALLS <= seen.max(0) + radius)).all(1)  # y up to 3 m: the wall
    walls = 21 if not radius else int(near.sum())
    assert radius == 0 or 0 < walls < 21
    assert p.scene_radius == (radius or None)  # the model's own
    assert len(scene.scene_points) == walls + (len(p.memory(np.array(walk(c, 1)))) if memory else 0)  # walls, memory
    assert not memory or len(scene.scene_points) > walls
    out = p.predict()
    ref = model.forecast(collate_scenes([scene]))
    np.testing.assert_allclose(out.means, ref.means[0].double().numpy(), atol=1e-4)
    np.testing.assert_allclose(out.weights, ref.probs[0].double().numpy(), atol=1e-5)
    # the points matter: the wall a metre further off changes the forecast; reset() keeps the points
    p.set_scene_points(WALLS + [0.0, 1.0])
    assert np.abs(p.predict().means - out.means).max() > 1e-4
    p.reset()
    np.testing.assert_array_equal(p.scene_points, WALLS + [0.0, 1.0])


def test_scene_points_are_checked_and_needed():
    cfg = TINY.replace(anchor="velocity", scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    p = Predictor(tiny(cfg), dt=0.4)
    p.update(0.0, {1: (0.0, 0.0)})
    with pytest.raises(RuntimeError, match="reads static scene points.*set_scene_points"):
        p.predict()
    for bad, match in ((np.zeros((4, 3)), r"\[P, 2\].*shape \(4, 3\)"), (np.zeros((0, 2)), "P >= 1"),
                       ([["a", 0]], "numbers"), ([[0, 0], [1, np.nan], [2, np.inf]], r"row 1 is not finite.*2 rows")):
        with pytest.raises(ValueError, match=match):
            p.set_scene_points(bad)
    assert p.scene_points is None  # a refused set changes nothing
    p.set_scene_points(WALLS)
    assert np.isfinite(p.predict().means).all()
    p.set_scene_points(None)
    with pytest.raises(RuntimeError, match="reads static scene points"):
        p.predict()
    with pytest.raises(ValueError, match="reads no scene points"):
        Predictor(tiny(), dt=0.4, scene_points=WALLS)
    grid = TINY.replace(scene_encoder="grid", layers=("fsa", "scene", "mi", "fsa", "mode"))
    with pytest.raises(ValueError, match="scene encoder of kind 'grid'"):
        Predictor(tiny(grid), dt=0.4)


def test_scene_radius_hands_the_model_only_the_points_near_the_people():
    """With scene_radius the model gets the static points within that many metres of the box around the
    people's observed positions: a far-off second room changes nothing, and the forecast is that of a
    Predictor given only the near points; without it every point counts."""
    cfg = TINY.replace(anchor="velocity", scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    model = tiny(cfg)
    far = WALLS + [60.0, 40.0]
    both = np.concatenate([far[:5], WALLS, far[5:]])

    def forecast(points, radius=None):  # noqa: ANN001, ANN202
        p = Predictor(model, dt=0.4, scene_points=points, scene_radius=radius)
        for k in range(6):
            p.update(0.4 * k, {i: walk(k, i) for i in range(3)})
        return p.predict().means

    seen = np.array([walk(k, i) for k in range(6) for i in range(3)])  # the box: x 0 to 3.2, y 0.8 to 2
    near = WALLS[(WALLS[:, 0] >= seen[:, 0].min() - 2.0) & (WALLS[:, 0] <= seen[:, 0].max() + 2.0)]
    assert 0 < len(near) < len(WALLS)
    np.testing.assert_allclose(forecast(both, 2.0), forecast(near), atol=1e-6)
    np.testing.assert_allclose(forecast(both, 30.0), forecast(WALLS), atol=1e-6)
    assert np.abs(forecast(both) - forecast(WALLS)).max() > 1e-4  # (the far room does count without a radius)
    assert np.isfinite(forecast(far, 5.0)).all()  # no point that near: the model sees none
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="scene_radius must be a number of metres >= 0"):
            Predictor(model, dt=0.4, scene_radius=bad)


def test_replay_hands_a_scene_model_the_recordings_points(tmp_path):
    """hst replay's library call: a model that reads scene points gets the recording's (its first forecast
    equals a Predictor given them by hand); a recording without points is refused before anything is
    written."""
    from hstorch.data.schema import Recording
    from hstorch.deploy.replay import replay

    cfg = TINY.replace(anchor="velocity", scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    model = tiny(cfg)
    rows = [(0.4 * k, k * 10, i, *walk(k, i)) for k in range(10) for i in range(2)]
    table = pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"])
    walls = {"scene_points": {"x": WALLS[:, 0].tolist(), "y": WALLS[:, 1].tolist()}}
    res = replay(Recording(table, dt=0.4, meta=walls, name="hall"), Predictor(model, dt=0.4), tmp_path / "r",
                 gif_frames=0, progress=False)
    got = pd.read_parquet(res.predictions)
    by_hand = Predictor(model, dt=0.4, scene_points=WALLS)
    by_hand.update(0.0, {i: walk(0, i) for i in range(2)})
    first = got[got["timestamp"] == got["timestamp"].min()]
    assert np.isfinite(got.filter(like="mean").to_numpy()).all()
    want = by_hand.predict().means  # [A, F, M, 2]
    row = first[(first["agent_id"] == 0) & (first["mode"] == 0)].sort_values("step")
    np.testing.assert_allclose(row[["mean_x", "mean_y"]].to_numpy(), want[0, :, 0], atol=1e-4)
    with pytest.raises(ValueError, match="'bare' holds no static scene points .*hst replay --scene-points FILE"):
        replay(Recording(table, dt=0.4, name="bare"), Predictor(model, dt=0.4), tmp_path / "r2", progress=False)
    assert not (tmp_path / "r2").exists()


def test_a_flow_field_memory_model_is_refused_with_a_reason():
    cfg = TINY.replace(scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"), scene_memory=0.5,
                       scene_memory_flow=1.0)
    with pytest.raises(ValueError, match="flow-field memory"):
        Predictor(tiny(cfg), dt=0.4)


def test_density_is_the_mixture_and_occupancy_counts_the_people():
    """A track's density equals torch.distributions' mixture at the same points; the occupancy grid,
    summed over a grid that holds the predictions, integrates to the number of tracks at every step."""
    model = tiny()
    p = Predictor(model, dt=0.4)
    for k in range(8):
        p.update(0.4 * k, {f"p{i}": walk(k, i) for i in range(3)})
    out = p.predict()
    t = out["p2"]
    pts = np.random.default_rng(0).normal(t.means[5, 0], 1.0, size=(50, 2))
    mix = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(probs=torch.tensor(t.weights)),
        torch.distributions.MultivariateNormal(torch.tensor(t.means), covariance_matrix=torch.tensor(t.covariances)))
    ref = mix.log_prob(torch.tensor(pts)[:, None]).exp().T.numpy()  # [F, N]
    np.testing.assert_allclose(t.density(pts), ref, rtol=1e-6)
    lo = out.means.reshape(-1, 2).min(0) - 6 * np.sqrt(out.covariances.max())
    hi = out.means.reshape(-1, 2).max(0) + 6 * np.sqrt(out.covariances.max())
    xs, ys = np.linspace(lo[0], hi[0], 300), np.linspace(lo[1], hi[1], 280)
    occ = out.occupancy(xs, ys)
    assert occ.shape == (12, 280, 300) and (occ >= 0).all()
    cell = (xs[1] - xs[0]) * (ys[1] - ys[0])
    np.testing.assert_allclose(occ.sum((1, 2)) * cell, 3.0, rtol=0.02)
    coarse_x, coarse_y = np.arange(lo[0], hi[0], 0.5), np.arange(lo[1], hi[1], 0.5)  # cells wider than the modes
    coarse = out.occupancy(coarse_x, coarse_y)
    np.testing.assert_allclose(coarse.sum((1, 2)) * 0.25, 3.0, rtol=0.02)  # the cells keep the count
    np.testing.assert_array_equal(out.occupancy(coarse_x, coarse_y, steps=[11, 0]), coarse[[11, 0]])
    plain = out.occupancy(coarse_x, coarse_y, cells=False)
    np.testing.assert_allclose(plain[0].ravel(), sum(out[k].density(np.stack(np.meshgrid(coarse_x, coarse_y), -1)
                                                                      .reshape(-1, 2))[0] for k in out), rtol=1e-9)
    off = np.array([5.0e5, 4.2e6])  # UTM-sized coordinates lose nothing
    np.testing.assert_allclose(mixture_density(pts + off, t.means + off, t.covariances, t.weights), ref, rtol=1e-6)
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        t.density(np.zeros(3))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.integers(1, 40), st.floats(0.05, 1.0), st.booleans())
def test_grid_density_equals_the_dense_sum_everywhere(seed, nx, ny, cell, descending):
    """Boxed per component or dense, the grid holds the same densities (to exp(-20) of a component's peak):
    modes far narrower and far wider than a cell, inside, astride and outside the grid, correlated."""
    rng = np.random.default_rng(seed)
    xs = 100.0 + cell * np.arange(nx)
    ys = -50.0 + cell * np.arange(ny)
    if descending:
        ys = ys[::-1].copy()
    S, K = 3, 12
    means = np.stack([rng.uniform(xs.min() - 3, xs.max() + 3, (S, K)),
                      rng.uniform(ys.min() - 3, ys.max() + 3, (S, K))], -1)
    L = rng.normal(size=(S, K, 2, 2)) * np.exp(rng.uniform(np.log(0.01), np.log(5.0), (S, K, 1, 1)))
    cov = L @ np.swapaxes(L, -1, -2) + 1e-6 * np.eye(2)
    w = rng.uniform(0.1, 1.0, (S, K))
    gx, gy = np.meshgrid(xs, ys)
    dense = mixture_density(np.stack([gx.ravel(), gy.ravel()], -1), means, cov, w).reshape(S, ny, nx)
    boxed = grid_density(xs, ys, means, cov, w)
    peak = (w / (2 * np.pi * np.sqrt(np.linalg.det(cov)))).sum(-1)  # [S] a bound on any value
    assert (np.abs(boxed - dense) <= 1e-7 * dense + 3e-9 * peak[:, None, None]).all()


def test_grid_density_refuses_uneven_grids():
    with pytest.raises(ValueError, match="evenly spaced"):
        grid_density(np.array([0.0, 1.0, 3.0]), np.arange(3.0), np.zeros((1, 1, 2)), np.eye(2)[None, None], np.ones(1))
    with pytest.raises(ValueError, match="non-empty"):
        grid_density(np.array([]), np.arange(3.0), np.zeros((1, 1, 2)), np.eye(2)[None, None], np.ones(1))


def test_timestamps_may_be_datetimes():
    """datetime, numpy datetime64 and pandas Timestamp are seconds since the epoch: the same forecast."""
    import datetime

    import pandas as pd

    t0 = datetime.datetime(2026, 12, 21, 10, 0, tzinfo=datetime.UTC)
    stamps = [t0 + datetime.timedelta(seconds=0.4 * k) for k in range(8)]
    kinds = [stamps, [np.datetime64(s.replace(tzinfo=None), "ns") for s in stamps], [pd.Timestamp(s) for s in stamps],
             [s.timestamp() for s in stamps]]
    out = []
    for ts in kinds:
        p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
        for k, t in enumerate(ts):
            p.update(t, {"a": walk(k, 0)})
        out.append(p.predict())
    for f in out:
        assert f.timestamp == pytest.approx(t0.timestamp() + 2.8, abs=1e-6)
        np.testing.assert_allclose(f.means, out[-1].means, atol=1e-9)
    with pytest.raises(DetectionError, match="neither seconds"):
        Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12).update(None, {})


def test_a_frame_may_be_a_table_of_its_rows():
    """A DataFrame of one frame's rows (a track table's columns, aliases and case as the readers take them)
    gives the same history as the mapping of the same detections."""
    import pandas as pd

    from hstorch.data.schema import KEYPOINT_COLUMNS

    a, b = Predictor(tiny(TINY_KP), dt=0.4), Predictor(tiny(TINY_KP), dt=0.4)
    for k in range(8):
        kp = np.full((33, 3), 0.1 * k, np.float32)
        rows = pd.DataFrame({"Track_ID": ["p", "q"], "X": [0.4 * k, 3.0], "y": [0.0, -0.3 * k],
                             "head_yaw": [0.1 * k, np.nan]})
        rows = pd.concat([rows, pd.DataFrame(np.stack([kp.ravel(), np.full(99, np.nan)]),
                                             columns=list(KEYPOINT_COLUMNS))], axis=1)
        a.update(0.4 * k, rows)
        b.update(0.4 * k, {"p": {"position": (0.4 * k, 0.0), "keypoints": kp, "head_yaw": 0.1 * k},
                           "q": (3.0, -0.3 * k)})
    for x, y in zip(a.history(), b.history(), strict=True):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y
    with pytest.raises(DetectionError, match="needs the columns agent_id, x and y"):
        a.update(4.0, pd.DataFrame({"agent_id": [1], "x": [0.0]}))


def test_reprs_are_one_line_summaries():
    p = Predictor(tiny(), dt=0.4)
    assert repr(p).startswith("Predictor(HumanSceneTransformer, dt 0.4 s, 8 observed -> 12 predicted")
    for k in range(3):
        p.update(10 + 0.4 * k, {f"p{i}": walk(k, i) for i in range(12)})
    out = p.predict()
    for text in (repr(p), repr(out), repr(out["p1"])):
        assert "\n" not in text and len(text) < 300, text  # never the arrays (thousands of lines)
    assert "12 tracks ['p0', 'p1'," in repr(p) and ", ...]" in repr(p) and "last update at 10.8 s" in repr(p)
    assert repr(out) == "Forecast(at 10.8 s, 12 tracks ['p0', 'p1', 'p2', 'p3', 'p4', 'p5', 'p6', 'p7', ...], " \
                        "12 steps to 15.6 s, 3 modes)"
    end = out["p1"].most_likely[-1]
    assert repr(out["p1"]) == (f"TrackForecast(track 'p1', last seen 10.8 s, 12 steps to 15.6 s, 3 modes, most "
                               f"likely ends at ({end[0]:.2f}, {end[1]:.2f}) m)")


def test_a_placeholder_detection_is_refused_and_the_frame_changes_nothing():
    """One detection at a tracker's 1e9 (a lost track) moved another person's 4.8 s prediction by metres: the
    model works in float32 about the scene's mean position."""
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(4):
        p.update(0.4 * k, {"a": (5e5 + 0.5 * k, 4e6), "b": (5e5, 4e6 + 0.4 * k), "c": (5e5 + 9e4, 4e6)})
    before = p.history()
    with pytest.raises(DetectionError, match=r"at t=1.6, track 'c': position \[1000000000.0, 1000000000.0\] is "
                                             r"1.4\d+e\+09 m from the median of this frame's 3 detections"):
        p.update(1.6, {"a": (5e5 + 2.0, 4e6), "b": (5e5, 4e6 + 1.6), "c": (1e9, 1e9)})
    with pytest.raises(DetectionError, match=r"tracks 'a' at .* and 'c' at \[-1000000000.0, 0.0\] are 1e\+09 m apart"):
        p.update(1.6, {"a": (0.0, 0.0), "c": (-1e9, 0.0)})  # two: the frame cannot tell which is wrong
    after = p.history()
    assert p.timestamp == pytest.approx(1.2) and before[0] == after[0]
    assert np.array_equal(before[1], after[1], equal_nan=True)
    p.update(1.6, {"a": (5e5 + 2.0, 4e6), "b": (5e5, 4e6 + 1.6)})  # 'c' left out of the frame: fine


def test_a_track_that_jumps_starts_a_new_history():
    """An id switch: the track's history starts again at its new position (warned once, counted); a person
    back after a long gap at walking speed, or people standing still while the robot turns under them, keep
    theirs."""
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(8):
        p.update(0.4 * k, {"a": (0.5 * k, 0.0), "b": (0.0, 0.5 * k)} if k < 5 else {"a": (0.5 * k, 0.0)})
    with pytest.warns(UserWarning, match=r"track 'a' moved 16.5 m in 0.4 s, faster than anyone walks"):
        p.update(3.2, {"a": (20.0, 0.0), "b": (0.0, 4.0)})  # a jumps; b is back after 1.6 s, 2 m on
    ids, pos, _, _ = p.history()
    assert p.jumps == 1
    np.testing.assert_array_equal(pos[ids.index("a"), :-1], np.nan)
    assert pos[ids.index("a"), -1].tolist() == [20.0, 0.0]
    assert np.isfinite(pos[ids.index("b")]).sum() >= 6
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # later jumps restart quietly
        p.update(3.6, {"a": (0.0, 30.0), "b": (0.0, 4.2)})
    assert p.jumps == 2
    keep = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12, restart_on_jump=False)
    robot = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(9):
            keep.update(0.4 * k, {"a": (0.5 * k + (20.0 if k == 8 else 0.0), 0.0)})
            yaw = 1.5 * k  # the robot spins: people 10 m away sweep 15 m through its frame per step
            c, s = math.cos(yaw), math.sin(yaw)
            robot.update(0.4 * k, {"p": (c * 10.0, -s * 10.0)}, robot_pose=(0.0, 0.0, yaw))
    assert keep.jumps == 0 and np.isfinite(keep.history()[1][0]).all()
    assert robot.jumps == 0 and np.isfinite(robot.history()[1][0]).all()


def test_keypoints_and_head_yaw_given_to_a_model_that_does_not_read_them_are_warned_about_once():
    kp = np.zeros((33, 3), dtype=np.float32)
    det = {"position": (1.0, 2.0), "keypoints": kp, "head_yaw": 0.3}
    p = Predictor(tiny(), dt=0.4)  # positions only
    with pytest.warns(UserWarning, match=r"reads position: the keypoints and head yaw of the detections are not used"):
        p.update(0.0, {1: det})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p.update(0.4, {1: det})  # once is enough
        Predictor(tiny(TINY_KP), dt=0.4).update(0.0, {1: det})  # a model that reads both: nothing to say
    only_yaw = Predictor(tiny(TINY.replace(features=["position", "keypoints"])), dt=0.4)
    with pytest.warns(UserWarning, match=r"reads position, keypoints: the head yaw of the detections is not used"):
        only_yaw.update(0.0, {1: det})
    only_kp = Predictor(tiny(), dt=0.4)
    with pytest.warns(UserWarning, match=r"reads position: the keypoints of the detections are not used"):
        only_kp.update(0.0, {1: {"position": (1.0, 2.0), "keypoints": kp}})
