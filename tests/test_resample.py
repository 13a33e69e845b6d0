
import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.resample import resample, reverse_time, stretch_time
from hstorch.data.schema import Recording


def track(times, x0, vx, agent=0, yaw=None):
    t = np.asarray(times, float)
    d = {"timestamp": t, "frame": np.rint(t / 0.4).astype(int), "agent_id": agent, "x": x0 + vx * t, "y": -vx * t}
    if yaw is not None:
        d["head_yaw"] = yaw
    return pd.DataFrame(d)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=2, max_size=30, unique=True), st.floats(-5, 5), st.floats(-2, 2),
       st.sampled_from([0.25, 0.4, 2 / 3, 1.0]))
def test_linear_motion_stays_exact_and_gaps_stay_gaps(steps, x0, vx, new_dt):
    steps = sorted(steps)
    rec = Recording(track(np.array(steps) * 0.4, x0, vx), dt=0.4)
    out = resample(rec, new_dt)
    t = out.tracks.timestamp.to_numpy()
    np.testing.assert_allclose(out.tracks.x, x0 + vx * t, atol=1e-9)
    np.testing.assert_allclose(out.tracks.y, -vx * t, atol=1e-9)
    out.steps()  # on the new grid
    # no new time lies inside a gap longer than 2 old steps
    s = np.array(steps) * 0.4
    for ti in t:
        i = np.searchsorted(s, ti + 1e-9) - 1
        assert abs(ti - s[i]) < 1e-9 or s[i + 1] - s[i] <= 0.8 + 1e-9


def test_same_step_is_identity_and_a_dt_is_needed():
    yaw = np.array([3.0, -3.0, -2.9])
    rec = Recording(track([0.0, 0.4, 0.8], 1.0, 1.0, yaw=yaw), dt=0.4)
    same = resample(rec, 0.4)
    pd.testing.assert_frame_equal(same.tracks[["timestamp", "x", "y", "head_yaw"]],
                                  rec.tracks[["timestamp", "x", "y", "head_yaw"]])
    with pytest.raises(ValueError):
        resample(Recording(rec.tracks, dt=None), 0.2)


@settings(max_examples=30, deadline=None)
@given(st.integers(12, 40), st.floats(-2, 2), st.sampled_from([4 / 3, 5 / 3, 2.0]))
def test_stretch_moves_people_farther_per_step_under_the_same_label(n, vx, f):
    t = np.arange(n) * 0.4 + 8.0
    tracks = track(t, 1.0, vx)
    tracks["frame"] = np.arange(n) + 20
    robot = {"timestamp": t.tolist(), "x": (0.1 * t).tolist(), "y": [0.0] * n}
    rec = Recording(tracks, dt=0.4, meta={"robot": robot})
    out = stretch_time(rec, f)
    assert out.dt == 0.4 and out.meta["time_stretch"] == f
    g = out.tracks.sort_values("frame")
    np.testing.assert_allclose(np.diff(g.timestamp), 0.4)  # labelled with the old step ...
    np.testing.assert_allclose(np.diff(g.x), vx * 0.4 * f, atol=1e-9)  # ... covering f times as much time
    assert len(g) == int(np.floor((n - 1) / f + 1e-9)) + 1
    # the robot's clock is relabelled the same way: at label time t', it is where it was at real 8 + (t'-8) f
    rt = np.asarray(out.meta["robot"]["timestamp"])
    np.testing.assert_allclose(np.asarray(out.meta["robot"]["x"]), 0.1 * (8.0 + (rt - 8.0) * f), atol=1e-9)
    assert stretch_time(rec, 1.0) is rec
    with pytest.raises(ValueError, match="positive"):
        stretch_time(rec, 0.0)


def test_retime_resamples_only_the_named_recordings_in_train_and_val():
    from hstorch.train.data import stretched
    from hstorch.train.trainer import TrainConfig

    t = np.arange(30) * 0.4
    fast = Recording(track(t, 0.0, 2.5), dt=0.4, name="biwi_eth_train")
    other = Recording(track(t, 0.0, 1.0), dt=0.4, name="crowds_zara01_train")
    cfg = TrainConfig(retime={"biwi_eth": 0.6}, time_scales=(1.0, 2.0))
    train = stretched([fast, other], cfg, "train")
    assert [r.name for r in train] == ["biwi_eth_train@x0.6", "crowds_zara01_train",
                                       "biwi_eth_train@x0.6@x2", "crowds_zara01_train@x2"]
    step = np.diff(train[0].tracks.x.to_numpy())
    np.testing.assert_allclose(step, 2.5 * 0.4 * 0.6, atol=1e-9)  # per labelled step: 0.6 of the distance
    assert train[1] is other  # not named: untouched
    val = stretched([fast, other], cfg, "val")  # val: retimed too, no time-scale copies
    assert [r.name for r in val] == ["biwi_eth_train@x0.6", "crowds_zara01_train"]
    assert stretched([fast], TrainConfig(), "val")[0] is fast
    for bad in ({"biwi_eth": 0}, {"biwi_eth": -1.0}, ["biwi_eth"], {1: 0.6}):
        with pytest.raises(ValueError, match="retime"):
            TrainConfig(retime=bad)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 30), st.floats(-9, 9), st.floats(-9, 9)),
                min_size=1, max_size=60, unique_by=lambda r: r[:2]), st.floats(-100, 100))
def test_reverse_plays_every_track_backwards_on_the_same_grid(rows, t_start):
    a, k, x, y = (np.array(c) for c in zip(*rows, strict=True))
    tracks = pd.DataFrame({"timestamp": t_start + 0.4 * k, "frame": 10 * k + 7, "agent_id": a, "x": x, "y": y,
                           "head_yaw": 0.5})
    robot = {"timestamp": (t_start + 0.4 * np.arange(31)).tolist(), "x": np.arange(31.0).tolist(), "y": [0.0] * 31}
    rec = Recording(tracks, dt=0.4, name="r", meta={"robot": robot, "truth": {"frame": [1]}})
    out = reverse_time(rec)
    assert out.name == "r@reversed" and out.dt == 0.4 and out.meta["time_reversed"]
    assert "head_yaw" not in out.tracks.columns and "truth" not in out.meta  # positions only
    k0, k1 = k.min(), k.max()
    want = {(ai, k0 + k1 - ki): (xi, yi) for ai, ki, xi, yi in rows}  # step k -> step k0 + k1 - k
    steps = out.steps() + k0
    got = {(ai, si): (xi, yi) for ai, si, xi, yi in zip(out.tracks.agent_id, steps, out.tracks.x, out.tracks.y,
                                                          strict=True)}
    assert got == want
    assert (np.diff(out.tracks.frame.to_numpy()) >= 0).all()  # sorted by frame again
    np.testing.assert_allclose(out.tracks.timestamp.min(), tracks.timestamp.min(), atol=1e-9)  # the same span
    np.testing.assert_allclose(out.tracks.timestamp.max(), tracks.timestamp.max(), atol=1e-9)
    # the robot's clock is mirrored about the tracks' span, its positions follow their times
    rt, rx = np.asarray(out.meta["robot"]["timestamp"]), np.asarray(out.meta["robot"]["x"])
    assert (np.diff(rt) > 0).all()
    np.testing.assert_allclose(t_start + 0.4 * rx, tracks.timestamp.min() + tracks.timestamp.max() - rt, atol=1e-6)
    back = reverse_time(out)  # twice is the original
    cols = ["timestamp", "frame", "agent_id", "x", "y"]
    pd.testing.assert_frame_equal(back.tracks[cols].reset_index(drop=True),
                                  tracks.sort_values(["frame", "agent_id"], kind="stable")[cols].reset_index(drop=True),
                                  check_exact=False, atol=1e-9)


def test_time_reverse_adds_a_backwards_copy_of_every_training_recording_only():
    from hstorch.train.data import stretched
    from hstorch.train.trainer import TrainConfig

    t = np.arange(30) * 0.4
    rec = Recording(track(t, 0.0, 1.0), dt=0.4, name="z")
    cfg = TrainConfig(time_reverse=True, time_scales=(1.0, 2.0))
    train = stretched([rec], cfg, "train")
    assert [r.name for r in train] == ["z", "z@x2", "z@reversed", "z@x2@reversed"]
    np.testing.assert_allclose(np.diff(train[2].tracks.x.to_numpy()), -0.4, atol=1e-9)  # walking the other way
    assert [r.name for r in stretched([rec], cfg, "val")] == ["z"]


def jittered_log(n_agents, steps, step, jitter, seed, vx=0.7):
    """A robot log timestamped detection by detection: each track at its own times, ``step`` apart give or
    take ``jitter``, walking straight on (x = x0 + vx t); rows in time order, as a logger writes them."""
    rng = np.random.default_rng(seed)
    rows = []
    for a in range(n_agents):
        start = rng.uniform(0, 3)
        t = start + np.arange(steps) * step + rng.uniform(-jitter, jitter, steps)
        rows.append(pd.DataFrame({"timestamp": t, "frame": 0, "agent_id": a, "x": a + vx * t, "y": -vx * t}))
    df = pd.concat(rows).sort_values("timestamp", kind="stable", ignore_index=True)
    df["frame"] = np.arange(len(df))
    return df


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 5), st.integers(3, 40), st.sampled_from([1 / 15, 0.1, 0.25]), st.floats(0, 0.3),
       st.sampled_from([0.1, 0.4, 0.5]), st.integers(0, 10 ** 6))
def test_to_grid_puts_a_log_with_no_grid_on_one(n_agents, steps, step, jitter, dt, seed):
    """Tracks timestamped one by one (no common grid) land on the ``dt`` grid: every row on it, positions on
    each straight walk exactly, and no grid time inside a gap wider than ``max(2 x step, dt)``."""
    from hstorch.data.resample import to_grid
    from hstorch.data.schema import track_step

    df = jittered_log(n_agents, steps, step, jitter * step, seed)
    src = track_step(df)
    out = to_grid(Recording(df, dt=src), dt)
    assert out.dt == dt and out.on_grid()
    out.steps()
    t, x = out.tracks.timestamp.to_numpy(), out.tracks.x.to_numpy()
    a = out.tracks.agent_id.to_numpy()
    np.testing.assert_allclose(x, a + 0.7 * t, atol=1e-9)
    np.testing.assert_allclose(out.tracks.y, -0.7 * t, atol=1e-9)
    assert not out.tracks.duplicated(["frame", "agent_id"]).any()
    for agent, g in df.groupby("agent_id"):
        s = g.timestamp.to_numpy()
        for ti in t[a == agent]:
            i = np.searchsorted(s, ti + 1e-9) - 1
            assert abs(ti - s[i]) < 1e-9 or s[i + 1] - s[i] <= max(2 * src, dt) + 1e-9


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([1 / 15, 0.1, 1 / 3]), st.floats(0, 0.2), st.floats(0, 0.4), st.integers(0, 10 ** 6))
def test_to_grid_bridges_one_missed_detection_of_a_jittered_log(step, jitter, dropped, seed):
    """A jittered log (up to a fifth of a step) with single detections missing, put on its own step: every
    grid time within each track's span is there (no rows lost), positions on the straight walk."""
    from hstorch.data.resample import to_grid
    from hstorch.data.schema import infer_step

    df = jittered_log(4, 40, step, jitter * step, seed)
    rng = np.random.default_rng(seed + 1)
    drop = np.zeros(len(df), bool)
    for _, rows in df.groupby("agent_id").groups.items():
        rows = np.asarray(rows)
        pick = rng.random(len(rows)) < dropped
        pick[[0, -1]] = False
        pick[1:] &= ~pick[:-1]  # never two in a row
        drop[rows] = pick
    df = df[~drop].reset_index(drop=True)
    dt, _ = infer_step(df)
    assert dt == pytest.approx(step, rel=1e-12)
    out = to_grid(Recording(df, dt=dt), dt)
    t0 = df.timestamp.min()
    for agent, g in df.groupby("agent_id"):
        k0 = np.ceil((g.timestamp.min() - t0) / dt - 1e-9)
        k1 = np.floor((g.timestamp.max() - t0) / dt + 1e-9)
        got = out.tracks[out.tracks.agent_id == agent]
        assert len(got) == k1 - k0 + 1, (agent, len(got), k1 - k0 + 1, len(g))
        np.testing.assert_allclose(got.x, agent + 0.7 * got.timestamp, atol=1e-9)


def test_to_grid_keeps_a_recording_already_on_its_grid():
    from hstorch.data.resample import to_grid

    rec = Recording(track([0.0, 0.4, 0.8, 1.2], 1.0, 1.0), dt=0.4)
    assert to_grid(rec) is rec and to_grid(rec, 0.4) is rec
    near = to_grid(rec, 0.4 + 1e-12)  # a step that differs in its last bits: the same rows, relabelled
    assert near.tracks is rec.tracks and near.dt == 0.4 + 1e-12
    half = to_grid(rec, 0.2)
    assert half is not rec and half.dt == 0.2 and len(half.tracks) == 7
    off = Recording(track([0.0, 0.4, 0.9], 1.0, 1.0), dt=0.4)  # one timestamp off the grid
    assert not off.on_grid() and to_grid(off).on_grid()
    with pytest.raises(ValueError, match=r"its step \(dt\) is unknown: .*pass --dt"):
        to_grid(Recording(rec.tracks, dt=None))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 3), st.booleans(), st.booleans()), min_size=1, max_size=25),
       st.sampled_from([0.05, 0.1, 0.4]))
def test_keypoints_and_yaw_come_from_the_nearest_observation_that_has_them(obs, dt):
    """A log with postures and head yaw on some detections: each grid row takes them from the nearest
    detection that has them within half a new step (NaN if none), as the Predictor reads them online;
    whole postures, never a blend of two. Checked against a brute-force search."""
    from hstorch.data.resample import to_grid
    from hstorch.data.schema import KEYPOINT_COLUMNS

    has = {round(o[0], 3): o[1:] for o in obs}  # one detection per millisecond at most
    t = np.array(sorted(has))
    kp_on = np.array([has[ti][0] for ti in t])
    yaw_on = np.array([has[ti][1] for ti in t])
    df = track(t, 0.0, 1.0, yaw=np.where(yaw_on, np.arange(len(t)) * 0.1, np.nan))
    kp = np.repeat(np.arange(len(t), dtype=np.float32)[:, None], len(KEYPOINT_COLUMNS), 1)  # detection i: all i
    kp[~kp_on] = np.nan
    df = pd.concat([df, pd.DataFrame(kp, columns=list(KEYPOINT_COLUMNS))], axis=1)
    out = to_grid(Recording(df, dt=0.1), dt, max_gap=10.0)
    tn = out.tracks.timestamp.to_numpy()
    np.testing.assert_allclose(out.tracks.x, tn, atol=1e-9)  # positions interpolate
    for got, on, scale in ((out.tracks[list(KEYPOINT_COLUMNS)].to_numpy(), kp_on, 1.0),
                           (out.tracks[["head_yaw"]].to_numpy(), yaw_on, 0.1)):
        for row, ti in zip(got, tn, strict=True):
            d = np.where(on, np.abs(t - ti), np.inf)
            i = int(np.argmin(d))  # the earlier on a tie
            if d[i] <= dt / 2 + 1e-9:
                np.testing.assert_allclose(row, i * scale, atol=1e-6)
            else:
                assert np.all(np.isnan(row)), (ti, row[:3])
