import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.data.schema import KEYPOINT_COLUMNS, Recording
from hstorch.data.windows import WindowIndex, WindowSpec


def recording(presence: np.ndarray, dt: float = 0.4, keypoints: bool = False) -> Recording:
    """Agent a at step t present where presence[a, t]; x = 100 a + t, y = -t."""
    a, t = np.nonzero(presence)
    order = np.lexsort((a, t))
    a, t = a[order], t[order]
    df = pd.DataFrame({"timestamp": t * dt, "frame": t * 10, "agent_id": a + 100,
                       "x": 100.0 * a + t, "y": -t.astype(float)})
    if keypoints:
        kp = np.repeat((1000.0 * a + t)[:, None], 99, axis=1).astype(np.float32)
        df = pd.concat([df, pd.DataFrame(kp, columns=list(KEYPOINT_COLUMNS))], axis=1)
        df["head_yaw"] = 0.01 * t
    return Recording(df, dt=dt)


def test_hand_case():
    p = np.zeros((3, 22), bool)
    p[0, 0:20] = True  # full in window 0 only
    p[1, 2:22] = True  # full in window 2 only
    p[2, 5:9] = True  # seen in history of windows 0..2, never full
    ix = WindowIndex(recording(p), WindowSpec(8, 12))
    assert ix.starts.tolist() == [0, 2]  # window 1 has no agent present at all 20 steps
    s0 = ix.scene(0)
    assert s0.agent_ids.tolist() == [100, 101, 102] and s0.score_mask.tolist() == [True, False, False]
    assert s0.positions.shape == (3, 20, 2)
    np.testing.assert_array_equal(s0.positions[0, :, 0], np.arange(20))
    assert np.isnan(s0.positions[1, :2]).all() and np.isfinite(s0.positions[1, 2:]).all()
    assert s0.timestamp == pytest.approx(7 * 0.4)
    assert ix.scene(1).score_mask.tolist() == [False, True, False]
    assert ix.num_scored == 2


def test_future_rule_scores_partial_futures():
    p = np.zeros((3, 20), bool)
    p[0, 3:10] = True  # history + 2 future steps
    p[1, 0:5] = True  # history only
    p[2, 19] = True  # future only: not even context; it keeps the recording 20 steps long
    ix = WindowIndex(recording(p), WindowSpec(8, 12, score="future"))
    assert len(ix) == 1
    s = ix.scene(0)
    assert s.agent_ids.tolist() == [100, 101] and s.score_mask.tolist() == [True, False]


def test_short_rule_scores_whole_futures_after_short_histories():
    p = np.zeros((4, 20), bool)
    p[0, :] = True  # seen throughout: the protocol's, not short
    p[1, 5:] = True  # come into view 3 steps before the current step, then a whole future
    p[2, [2, 6, 7]] = True  # a gap in the history
    p[2, 8:] = True
    p[3, 4:15] = True  # short history, future cut short: not scored
    s = WindowIndex(recording(p), WindowSpec(8, 12, score="short")).scene(0)
    assert s.agent_ids.tolist() == [100, 101, 102, 103]
    assert s.score_mask.tolist() == [False, True, True, False]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), agents=st.integers(1, 6), steps=st.integers(20, 30))
def test_full_and_short_split_the_agents_with_a_whole_future(seed, agents, steps):
    """Per window, 'short' scores exactly the agents seen at 1..H-1 history steps and all F future steps,
    'full' those seen at all H + F: disjoint, and together every agent with a whole future that was seen."""
    H, F = 8, 12
    p = np.random.default_rng(seed).random((agents, steps)) < 0.8
    p[0, [0, -1]] = True  # keeps the recording `steps` long, from step 0
    rec = recording(p)
    for rule in ("full", "short"):
        ix = WindowIndex(rec, WindowSpec(H, F, score=rule))
        want = {}
        for t0 in range(steps - H - F + 1):
            n_hist, whole_future = p[:, t0:t0 + H].sum(1), p[:, t0 + H:t0 + H + F].all(1)
            scored = whole_future & ((n_hist == H) if rule == "full" else (n_hist > 0) & (n_hist < H))
            if scored.any():
                want[t0] = sorted(100 + np.flatnonzero(scored))
        assert ix.starts.tolist() == list(want)
        for i, t0 in enumerate(ix.starts):
            s = ix.scene(i)
            assert sorted(s.agent_ids[s.score_mask].tolist()) == want[t0]


def test_keypoints_and_yaw_follow_rows():
    p = np.zeros((2, 20), bool)
    p[0, :] = True
    p[1, 4:] = True
    s = WindowIndex(recording(p, keypoints=True), WindowSpec(8, 12)).scene(0)
    assert s.keypoints.shape == (2, 20, 33, 3) and s.head_yaw.shape == (2, 20, 1)
    np.testing.assert_allclose(s.keypoints[1, 4:, 0, 0], 1000 + np.arange(4, 20))
    assert np.isnan(s.keypoints[1, :4]).all() and np.isnan(s.head_yaw[1, :4]).all()
    np.testing.assert_allclose(s.head_yaw[0, :, 0], 0.01 * np.arange(20), rtol=1e-6)


def test_stride_and_empty():
    p = np.ones((1, 30), bool)
    assert WindowIndex(recording(p), WindowSpec(8, 12, stride=1)).starts.tolist() == list(range(11))
    assert WindowIndex(recording(p), WindowSpec(8, 12, stride=5)).starts.tolist() == [0, 5, 10]
    empty = Recording(recording(p).tracks.iloc[:0], dt=0.4)
    assert len(WindowIndex(empty, WindowSpec(8, 12))) == 0


def test_missing_position_rows_are_not_presence():
    p = np.ones((1, 20), bool)
    rec = recording(p)
    rec.tracks.loc[5, "x"] = np.nan
    ix = WindowIndex(rec, WindowSpec(8, 12))
    assert len(ix) == 0  # no longer present at all 20 steps


def naive_windows(presence, H, F, stride, rule):
    out = []
    N, S = presence.shape
    for s in range(0, S - H - F + 1, stride):
        agents, scored = [], []
        for a in range(N):
            h, f = presence[a, s:s + H].sum(), presence[a, s + H:s + H + F].sum()
            if h > 0:
                agents.append(a)
                scored.append(bool(h + f == H + F) if rule == "full" else bool(f > 0))
        if any(scored):
            out.append((s, agents, scored))
    return out


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 6), st.integers(5, 40), st.integers(1, 4), st.integers(1, 5), st.integers(1, 3),
       st.sampled_from(["full", "future"]), st.integers(0, 2**31))
def test_vectorised_windows_match_naive(n_agents, n_steps, H, F, stride, rule, seed):
    rng = np.random.default_rng(seed)
    p = rng.random((n_agents, n_steps)) < rng.uniform(0.3, 1.0)
    p[0, [0, -1]] = True  # the recording spans all n_steps (the grid runs from the first to the last row)
    ix = WindowIndex(recording(p), WindowSpec(H, F, stride, rule))
    got = []
    for i in range(len(ix)):
        s = ix.scene(i)
        got.append((int(ix.starts[i]), (s.agent_ids - 100).tolist(), s.score_mask.tolist()))
    assert got == naive_windows(p, H, F, stride, rule)


@pytest.mark.parametrize("scene, count", [("eth", 364), ("hotel", 1197), ("univ", 24334), ("zara1", 2356),
                                          ("zara2", 5910)])
def test_eth_ucy_protocol_counts(eth_ucy_root, scene, count):
    ds = WindowDataset(eth_ucy.load_split(eth_ucy_root, scene, "test"), eth_ucy.PROTOCOL)
    assert ds.num_scored == count


def test_split_files_match_the_standard_layout(eth_ucy_root):
    for scene in eth_ucy.SCENES:
        for split, names in eth_ucy.split_files(scene).items():
            on_disk = sorted(p.name for p in (eth_ucy_root / scene / split).glob("*.txt"))
            assert sorted(names) == on_disk, (scene, split)


def test_place_files_are_the_val_part_of_the_places_test_recordings(eth_ucy_root):
    """A place's files in another split's val folder: the same recordings as its test split, their
    validation part; never the held-out scene's own split, and byte-identical in every split."""
    for place in eth_ucy.SCENES:
        tests = sorted(n.removesuffix(".txt") for n in eth_ucy.split_files(place)["test"])
        holders = [s for s in eth_ucy.SCENES if s != place]
        for split in holders:
            names = eth_ucy.place_files(place, split)
            assert sorted(n.removesuffix("_val.txt") for n in names) == tests
            assert set(names) <= set(eth_ucy.split_files(split)["val"])
            assert [(eth_ucy_root / split / "val" / n).read_bytes() for n in names] == \
                [(eth_ucy_root / holders[0] / "val" / n).read_bytes() for n in names]
        with pytest.raises(ValueError, match="its test scene"):
            eth_ucy.place_files(place, place)
    with pytest.raises(ValueError, match="unknown ETH/UCY scene"):
        eth_ucy.place_files("mars", "eth")


def test_load_split_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="hst data download"):
        eth_ucy.load_split(tmp_path, "eth", "test")
    with pytest.raises(ValueError, match="unknown ETH/UCY scene"):
        eth_ucy.load_split(tmp_path, "mars", "test")


def random_walkers(n_agents: int, n_steps: int, seed: int) -> tuple[np.ndarray, Recording, np.ndarray]:
    """A random presence pattern [N, S], its recording with random positions, and those positions
    ``[N, S, 2]`` (NaN where absent)."""
    rng = np.random.default_rng(seed)
    p = rng.random((n_agents, n_steps)) < rng.uniform(0.3, 1.0)
    p[0, [0, -1]] = True
    rec = recording(p)
    rec.tracks["x"] = rng.normal(0, 3, len(rec.tracks))
    rec.tracks["y"] = rng.normal(0, 3, len(rec.tracks))
    xy = np.full((n_agents, n_steps, 2), np.nan)
    xy[rec.tracks["agent_id"].to_numpy() - 100, rec.steps()] = rec.tracks[["x", "y"]].to_numpy()
    return p, rec, xy


def naive_memory(p: np.ndarray, xy: np.ndarray, start: int, cell: float) -> np.ndarray:
    """The centres of the cells anyone was seen in before ``start``, by brute force."""
    a, t = np.nonzero(p)
    seen = {tuple(np.floor(xy[i, j] / cell).astype(int)) for i, j in zip(a, t, strict=True) if j < start}
    return (np.array(sorted(seen), float).reshape(-1, 2) + 0.5) * cell


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(6, 40), st.sampled_from([0.25, 0.5, 2.0]), st.integers(1, 30),
       st.integers(0, 2**31))
def test_scene_memory_holds_only_the_past_nearest_first(n_agents, n_steps, cell, P, seed):
    """Each window's memory points are the centres of the cells anyone was seen in before the window's
    first step, the P nearest to the agents' mean last observed position, nearest first; nothing from the
    window itself or its future."""
    p, rec, xy = random_walkers(n_agents, n_steps, seed)
    spec = WindowSpec(3, 2, 1, "future").with_memory(cell, P)
    ix = WindowIndex(rec, spec)
    for i in range(len(ix)):
        s, start = ix.scene(i), int(ix.starts[i])
        hist = s.positions[:, :3]
        last = np.array([h[np.isfinite(h).all(1)][-1] for h in hist if np.isfinite(h).all(1).any()])
        past = naive_memory(p, xy, start, cell)
        centre = last.mean(0)
        got = s.scene_points
        assert got.shape == (min(P, len(past)), 2)
        assert all(np.abs(past - q).max(1).min() < 1e-4 for q in got)  # each one a cell of the past
        d = ((got - centre) ** 2).sum(1)
        np.testing.assert_allclose(d, np.sort(((past - centre) ** 2).sum(1))[:len(got)], atol=1e-3)  # the nearest
        assert np.all(np.diff(d) >= -1e-4)  # nearest first


def naive_flow(p: np.ndarray, xy: np.ndarray, start: int, cell: float, dt: float) -> dict:
    """(cell centre x, cell centre y, quadrant) -> the mean velocity of the consecutive observation pairs
    whose second step is before ``start``, by brute force."""
    seen: dict = {}
    for i, j in zip(*np.nonzero(p[:, :-1] & p[:, 1:]), strict=True):
        if j + 1 < start:
            v = (xy[i, j + 1] - xy[i, j]) / dt
            q = min(int((math.atan2(v[1], v[0]) + math.pi) // (math.pi / 2)), 3)
            c = (np.floor(xy[i, j] / cell) + 0.5) * cell
            seen.setdefault((c[0], c[1], q), []).append(v)
    return {k: np.mean(v, 0) for k, v in seen.items()}


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(6, 40), st.sampled_from([0.5, 1.0, 3.0]), st.integers(1, 30),
       st.sampled_from([0.5, 2.0]), st.integers(0, 2**31))
def test_flow_memory_holds_the_past_mean_velocity_per_cell_and_heading(n_agents, n_steps, cell, P, flow, seed):
    """With ``memory_flow`` each window's scene points are ``[2 P, 2]``: the cell centres of the P (cell,
    heading quadrant) units nearest to the agents' mean last observed position, nearest first, then the same
    centres moved by the unit's mean velocity before the window's first step times ``flow``; NaN-padded."""
    p, rec, xy = random_walkers(n_agents, n_steps, seed)
    ix = WindowIndex(rec, WindowSpec(3, 2, 1, "future").with_memory(cell, P, flow))
    for i in range(len(ix)):
        s, start = ix.scene(i), int(ix.starts[i])
        expect = naive_flow(p, xy, start, cell, rec.dt)
        got = s.scene_points
        n = min(P, len(expect))
        assert got.shape == (2 * P, 2)
        assert np.isnan(got[n:P]).all() and np.isnan(got[P + n:]).all() and np.isfinite(got[:n]).all()
        tails, vel = got[:n], (got[P:P + n] - got[:n]) / flow
        matched = set()
        for t, v in zip(tails, vel, strict=True):  # each arrow is one unit of the past, with its mean velocity
            hits = [k for k, m in expect.items() if abs(k[0] - t[0]) < 1e-4 and abs(k[1] - t[1]) < 1e-4
                    and np.abs(m - v).max() < 1e-3 and k not in matched]
            assert hits, (t, v)
            matched.add(hits[0])
        hist = s.positions[:, :3]
        centre = np.array([h[np.isfinite(h).all(1)][-1] for h in hist if np.isfinite(h).all(1).any()]).mean(0)
        d = ((tails - centre) ** 2).sum(1)
        every = np.sort([(k[0] - centre[0]) ** 2 + (k[1] - centre[1]) ** 2 for k in expect])
        np.testing.assert_allclose(d, every[:n], atol=1e-3)  # the nearest, nearest first
        assert np.all(np.diff(d) >= -1e-4)


def test_flow_memory_keeps_opposite_directions_apart_and_refuses_static_points():
    """Two people crossing the same cells in opposite directions leave two arrows per cell, one each way,
    each as fast as its walker; static scene points and a flow field do not mix."""
    n = 30
    rows = [(0.4 * k, 10 * k, a, x, 0.1) for k in range(n) for a, x in ((0, 0.05 * k), (1, 1.5 - 0.1 * k))]
    rec = Recording(pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"]), dt=0.4)
    ix = WindowIndex(rec, eth_ucy.PROTOCOL.with_memory(0.5, 64, 1.0))
    pts = ix.scene(len(ix) - 1).scene_points
    k = np.isfinite(pts[:64, 0]).sum()
    vel = pts[64:64 + k] - pts[:k]
    np.testing.assert_allclose(sorted(set(np.round(vel[:, 0], 4))), [-0.25, 0.125], atol=1e-4)
    np.testing.assert_allclose(vel[:, 1], 0, atol=1e-5)
    assert k == np.unique(np.round(np.c_[pts[:k], np.sign(vel[:, 0])], 4), axis=0).shape[0]  # no unit twice
    rec.meta = {"scene_points": {"x": [1.0], "y": [3.0]}}
    with pytest.raises(ValueError, match="flow-field memory"):
        WindowIndex(rec, eth_ucy.PROTOCOL.with_memory(0.5, 64, 1.0)).scene(3)
    with pytest.raises(ValueError, match="memory_flow must be >= 0 and needs memory_cell"):
        WindowSpec(memory_flow=1.0)


def test_scene_memory_ignores_the_future_and_keeps_static_points():
    """Moving every position from the window's first step on leaves its memory as it was; static scene
    points come first."""
    p = np.ones((2, 30), bool)
    rec = recording(p)
    rec.meta = {"scene_points": {"x": [1.0, 2.0], "y": [3.0, 4.0]}}
    spec = eth_ucy.PROTOCOL.with_memory(0.5, 64)
    ix = WindowIndex(rec, spec)
    i = 5
    start = int(ix.starts[i])
    moved = rec.tracks.copy()
    later = rec.steps() >= start
    moved.loc[later, "x"] += 7.3
    ix2 = WindowIndex(Recording(moved, dt=rec.dt, meta=rec.meta), spec)
    a, b = ix.scene(i).scene_points, ix2.scene(i).scene_points
    np.testing.assert_array_equal(a[:2], [[1, 3], [2, 4]])
    assert len(a) == 2 + min(64, 2 * start) > 2  # each agent walks a new 0.5 m cell every step
    np.testing.assert_allclose(np.sort(a[2:], 0), np.sort(b[2:], 0))  # the same cells (only the centre moved)
    first = ix.scene(0).scene_points
    assert len(first) == 2  # the first window has no past
    with pytest.raises(ValueError, match="memory_cell must be >= 0"):
        WindowSpec(memory_cell=-1)


@pytest.mark.parametrize("shift", [(0.0, 0.0), (5.0e5, 4.0e6), (-3.2e5, 1.0e3)])
@pytest.mark.parametrize("cell", [0.0, 0.3])
def test_windows_far_from_the_origin_keep_centimetres(shift, cell):
    """UTM-sized coordinates: float32 alone keeps 0.25-0.5 m there. The windows are cut relative to a round
    offset, so that they keep millimetres, and a scene memory's cells stay those of the caller's frame."""
    p, rec, xy = random_walkers(4, 30, seed=3)
    moved = Recording(rec.tracks.assign(x=rec.tracks.x + shift[0], y=rec.tracks.y + shift[1]), dt=rec.dt)
    spec = WindowSpec(8, 12, 1, "future")
    if cell:
        spec = spec.with_memory(cell, 16)
    ix, ref = WindowIndex(moved, spec), WindowIndex(rec, spec)
    assert (ix.offset == 0).all() == (shift == (0.0, 0.0)) and (ref.offset == 0).all()
    truth = xy + np.array(shift)  # float64
    for i in range(len(ix)):
        s, r = ix.scene(i), ref.scene(i)
        start = int(ix.starts[i])
        rows = truth[s.agent_ids - 100, start:start + 20]
        np.testing.assert_allclose(s.positions + ix.offset, rows, atol=1e-3)
        np.testing.assert_allclose(s.positions - s.positions[:1, 7:8], r.positions - r.positions[:1, 7:8], atol=1e-3)
        if cell:  # the memory: cells of the caller's frame, shifted like the positions
            past = naive_memory(p, truth, start, cell)
            assert len(s.scene_points) == min(16, len(past))
            assert all(np.abs(past - (q + ix.offset)).max(1).min() < 1e-3 for q in s.scene_points)


def test_a_long_log_with_many_track_ids_indexes_in_little_memory():
    """A tracker that gives every person a new id: a day of it is tens of thousands of ids over a million
    steps. The index grows with the rows, not with ids x steps (2,000 ids x 40,000 steps here: 80 million
    cells, more than 1 GB for one int32 table of them)."""
    import tracemalloc

    n_ids, life = 2000, 20
    a = np.repeat(np.arange(n_ids), life)
    t = a * life + np.tile(np.arange(life), n_ids)  # one person after another, 20 steps each
    df = pd.DataFrame({"timestamp": t * 0.1, "frame": t, "agent_id": a, "x": t * 0.1, "y": a * 0.0})
    rec = Recording(df, 0.1)
    tracemalloc.start()
    ix = WindowIndex(rec, WindowSpec(8, 12, score="future"))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 50e6, f"{peak / 1e6:.0f} MB"
    # each person is scored in the 19 windows whose history sees them and whose future is not empty (starts
    # p - 7 .. p + 11), but the recording's first misses 7 of them and its last 11
    assert ix.num_scored == n_ids * (life - 1) - 7 - 11
    s = ix.scene(len(ix) // 2)
    assert s.positions.shape[1] == 20 and s.num_agents == 1


@settings(max_examples=40, deadline=None)
@given(radius=st.sampled_from([0.5, 2.5, 5.0]), speed=st.floats(0.2, 2.0), start=st.integers(0, 10))
def test_scene_radius_keeps_the_static_points_near_the_observed_history_only(radius, speed, start):
    """WindowSpec.scene_radius: each window's static points are those within the radius of the box
    around its agents' history positions, whatever lies near where they will walk (the future is not
    looked at); model_spec takes it from HSTConfig.scene_radius."""
    from hstorch.data.windows import within_box
    from hstorch.eval.runner import model_spec
    from hstorch.models.hst import PRESETS

    K = 30
    rows = [(0.4 * k, k, i, speed * 0.4 * k, 1.0 * i) for k in range(K) for i in range(2)]
    wall = np.stack([np.arange(-5.0, 40.0, 0.25), np.full(180, 3.0)], 1)  # along y = 3 m, beyond the future
    rec = Recording(pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"]), dt=0.4,
                    meta={"scene_points": {"x": wall[:, 0].tolist(), "y": wall[:, 1].tolist()}})
    index = WindowIndex(rec, WindowSpec(8, 12, scene_radius=radius))
    scene = index.scene(start)
    hist = scene.positions[:, :8] + index.offset  # [A, 8, 2] the recording's frame
    x0, x1 = hist[..., 0].min() - radius, hist[..., 0].max() + radius
    want = wall[(wall[:, 0] >= x0 - 1e-6) & (wall[:, 0] <= x1 + 1e-6)] if 1.0 + radius >= 3.0 else wall[:0]
    got = scene.scene_points + index.offset
    np.testing.assert_allclose(np.sort(got[:, 0]), want[:, 0], atol=1e-4)
    future = scene.positions[:, 8:] + index.offset
    assert future[..., 0].max() > hist[..., 0].max()  # they walk on, past the points kept
    np.testing.assert_allclose(within_box(wall, hist, radius), want, atol=1e-4)
    whole = WindowIndex(rec, WindowSpec(8, 12)).scene(start).scene_points
    assert len(whole) == len(wall)
    cfg = PRESETS["eth_ucy"].replace(scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"),
                                     scene_radius=radius)
    assert model_spec(cfg, WindowSpec(8, 12)).scene_radius == radius
    assert model_spec(cfg.replace(scene_radius=0.0), WindowSpec(8, 12)).scene_radius == 0.0


def test_scene_radius_is_checked():
    from hstorch.models.hst import PRESETS

    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="scene_radius must be a number of metres >= 0"):
            WindowSpec(8, 12, scene_radius=bad)
        with pytest.raises(ValueError, match="scene_radius must be a number of metres >= 0"):
            PRESETS["eth_ucy"].replace(scene_radius=bad)
