"""The synthetic crowd with pose cues, the walking skeleton, and the studies built on them."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch import create_model
from hstorch.cli import main
from hstorch.data import crowd
from hstorch.data import jrdb_protocol as jp
from hstorch.data.dataset import WindowDataset
from hstorch.data.schema import Recording
from hstorch.data.transforms import ObservedSteps, wrap_angle
from hstorch.eval.studies import history_study, plot_history_study, study_table
from hstorch.pose import head_yaw_from_keypoints, walking_skeleton
from hstorch.pose.skeleton import HIPS, SHOULDERS

SHORT = crowd.CrowdConfig(duration_s=60.0)


@pytest.fixture(scope="module")
def rec() -> Recording:
    return crowd.make_crowd_recording(3, SHORT)


@pytest.fixture(scope="module")
def truth(rec: Recording) -> pd.DataFrame:
    return pd.DataFrame(rec.meta["truth"])


# --- skeleton ---------------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-1.2, 1.2), st.floats(0, 2 * math.pi), st.floats(0, 2.0),
       st.floats(1.5, 2.0), st.floats(-math.pi, math.pi))
def test_skeleton_is_plausible_and_turns_with_the_body(body, head_rel, phase, speed, height, turn):
    kp = walking_skeleton(body, body + head_rel, phase, speed, height)
    assert kp.shape == (33, 3) and np.isfinite(kp).all()
    np.testing.assert_allclose(kp[list(HIPS)].mean(0), 0, atol=1e-9)  # hip-centred
    shoulders = np.linalg.norm(kp[SHOULDERS[0]] - kp[SHOULDERS[1]])
    assert 0.3 * height / 1.75 < shoulders < 0.45 * height / 1.75
    assert kp[0, 2] > 0.5 * height / 1.75  # the nose is well above the hips
    assert kp[27:33, 2].max() < -0.7 * height / 1.75  # the feet are well below them
    # head yaw read back from the keypoints is the head yaw put in (within 3 degrees: the upper body leans)
    assert math.cos(head_yaw_from_keypoints(kp) - (body + head_rel)) > math.cos(math.radians(3))
    # turning the body about z turns every keypoint about the hip centre
    c, s = math.cos(turn), math.sin(turn)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(walking_skeleton(body + turn, body + head_rel + turn, phase, speed, height),
                               kp @ R.T, atol=1e-9)


def test_skeleton_gait_and_lean_follow_speed():
    phases = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    slow = walking_skeleton(0.0, 0.0, phases, 0.3)
    fast = walking_skeleton(0.0, 0.0, phases, 1.5)
    step = lambda kp: np.ptp(kp[:, 27, 0] - kp[:, 28, 0])  # noqa: E731  ankle separation along x
    assert step(fast) > 2 * step(slow)
    assert fast[:, 0, 0].mean() > slow[:, 0, 0].mean() + 0.02  # the head leans forward with speed
    standing = walking_skeleton(0.0, 0.0, phases, 0.0)
    np.testing.assert_allclose(standing, standing[:1].repeat(32, 0), atol=1e-12)  # no swing standing still


# --- the generator ------------------------------------------------------------------------------------------
def test_deterministic_by_seed(rec):
    again = crowd.make_crowd_recording(3, SHORT)
    pd.testing.assert_frame_equal(rec.tracks, again.tracks)
    other = crowd.make_crowd_recording(4, SHORT)
    assert not rec.tracks[["x", "y"]].head(50).equals(other.tracks[["x", "y"]].head(50))


def test_canonical_and_round_trips(rec, tmp_path):
    assert rec.dt == pytest.approx(1 / 3) and rec.has_keypoints and rec.has_head_yaw
    rec.steps()  # every row on the grid
    assert not rec.tracks.duplicated(["frame", "agent_id"]).any()
    back = Recording.from_parquet(rec.to_parquet(tmp_path / "c.parquet"))
    pd.testing.assert_frame_equal(back.tracks, rec.tracks)
    assert back.meta["robot"] == rec.meta["robot"] and back.meta["scene_points"] == rec.meta["scene_points"]


def test_observations_match_the_truth_with_the_stated_noise(rec, truth):
    seen = truth[truth.visible]
    m = rec.tracks.merge(seen, on=["frame", "agent_id"], suffixes=("", "_true"))
    assert len(m) == len(rec.tracks) == len(seen)  # exactly the visible people are observed
    err = np.concatenate([m.x - m.x_true, m.y - m.y_true])
    assert 0.02 < err.std() < 0.04 and abs(err.mean()) < 0.005
    # head yaw from the (noisy) keypoints agrees with the true head yaw, closely for people nearby
    robot = np.array([rec.meta["robot"]["x"][0], rec.meta["robot"]["y"][0]])
    near = (np.hypot(m.x - robot[0], m.y - robot[1]) < 4) & m.head_yaw.notna()
    assert near.sum() > 50
    assert np.median(np.abs(wrap_angle((m.head_yaw - m.head_yaw_true)[near].to_numpy()))) < 0.25


def test_keypoints_drop_out_with_distance(rec):
    t = rec.tracks
    robot = np.array([rec.meta["robot"]["x"][0], rec.meta["robot"]["y"][0]])
    d = np.hypot(t.x - robot[0], t.y - robot[1])
    has = np.isfinite(t.kp00_x.to_numpy())
    assert has[d < 3].mean() > has[d > 7].mean() + 0.2
    assert 0.35 < has[d < 7].mean() < 0.75  # about half within 7 m, as in the authors' data
    assert np.array_equal(np.isfinite(t.head_yaw.to_numpy()), has)  # head yaw comes from the keypoints
    kp = rec.keypoints()[has]
    assert np.abs(kp[:, list(HIPS)].mean(1)).max() < 0.2  # body-centred


def test_nobody_walks_through_a_wall(truth):
    t = truth.sort_values(["agent_id", "frame"])
    same = (t.agent_id.to_numpy()[1:] == t.agent_id.to_numpy()[:-1])
    xy = t[["x", "y"]].to_numpy()
    crossed = crowd.segments_intersect(xy[:-1][same], xy[1:][same])
    assert not crossed.any()


def test_people_keep_out_of_the_robots_way_only_when_told_to(truth):
    """robot_repulsion: with the people's own strength, nobody comes within 0.3 m of the robot's centre, as
    people of the same seed's crowd that ignores it (the benchmark's) do; 0 leaves the crowd as it was."""
    def near(t: pd.DataFrame, rec: Recording, r: float) -> float:
        robot = np.array([rec.meta["robot"]["x"][0], rec.meta["robot"]["y"][0]])
        return float((np.hypot(t.x - robot[0], t.y - robot[1]) < r).mean())

    avoid = crowd.make_crowd_recording(5, crowd.CrowdConfig(duration_s=90.0, robot_repulsion=2.0))
    plain = crowd.make_crowd_recording(5, crowd.CrowdConfig(duration_s=90.0))
    ta, tp = pd.DataFrame(avoid.meta["truth"]), pd.DataFrame(plain.meta["truth"])
    assert near(ta, avoid, 0.3) == 0 < near(tp, plain, 0.3)
    same = crowd.make_crowd_recording(5, crowd.CrowdConfig(duration_s=90.0, robot_repulsion=0.0))
    pd.testing.assert_frame_equal(same.tracks, plain.tracks)


def test_people_appear_close_to_the_robot_and_stop(rec, truth):
    robot = np.array([rec.meta["robot"]["x"][0], rec.meta["robot"]["y"][0]])
    first = rec.tracks.sort_values("frame").groupby("agent_id").first()
    d0 = np.hypot(first.x - robot[0], first.y - robot[1])
    assert (d0 < 5).sum() >= 2  # round a blind corner, already close
    assert 0.05 < truth.standing.mean() < 0.5


def test_the_head_turns_before_the_body(truth):
    """Where the head points away from the body, the body turns that way in the next second."""
    t = truth.sort_values(["agent_id", "frame"]).reset_index(drop=True)
    ahead = t.groupby("agent_id").body_yaw.shift(-3)  # 1 s later
    lead = wrap_angle((t.head_yaw - t.body_yaw).to_numpy())
    turn = wrap_angle((ahead - t.body_yaw).to_numpy())
    ok = np.isfinite(turn) & (np.abs(lead) > 0.2) & ~t.standing.to_numpy()
    assert ok.sum() > 30
    assert np.mean(np.sign(lead[ok]) == np.sign(turn[ok])) > 0.8


def test_windows_carry_the_walls_and_the_robot(rec):
    ds = WindowDataset([rec], jp.PROTOCOL)
    s = ds[len(ds) // 2]
    assert s.scene_points is not None and s.scene_points.shape[1] == 2 and len(s.scene_points) > 100
    assert s.robot.shape == (19, 2) and np.isfinite(s.robot).all()


def test_write_benchmark_and_load_split(tmp_path):
    written = crowd.write_benchmark(tmp_path, seed=1, cfg=crowd.CrowdConfig(duration_s=20.0),
                                    splits={"train": 2, "val": 1, "test": 1}, progress=False)
    assert [len(written[s]) for s in ("train", "val", "test")] == [2, 1, 1]
    recs = crowd.load_split(tmp_path, "train")
    assert len(recs) == 2 and recs[0].meta["seed"] != recs[1].meta["seed"]
    with pytest.raises(FileNotFoundError, match="hst data synth"):
        crowd.load_split(tmp_path / "nothing", "val")


# --- halls of other shapes -----------------------------------------------------------------------------------
def test_the_benchmark_hall_is_the_one_its_data_were_made_in():
    """The outline with its three door gaps (0.8 m half widths) and the two partitions, segment by segment."""
    expected = [((0, 0), (20, 0)), ((20, 0), (20, 2.2)), ((20, 3.8), (20, 14)), ((20, 14), (5.8, 14)),
                ((4.2, 14), (0, 14)), ((0, 14), (0, 7.8)), ((0, 6.2), (0, 0)), ((7, 0), (7, 5)), ((13, 14), (13, 8.5))]
    np.testing.assert_allclose(crowd.HALL.wall_array, np.array(expected, float), atol=1e-12)
    # path nodes only off the partitions' free ends, 0.6 m out and to each side
    np.testing.assert_allclose(crowd.HALL.nodes, [[6.4, 5.6], [7.6, 5.6], [13.6, 7.9], [12.4, 7.9]], atol=1e-12)
    assert crowd.HALL.unreachable() == []


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**31))
def test_random_halls_are_usable(seed):
    hall = crowd.random_hall(np.random.default_rng(seed))
    assert hall == crowd.random_hall(np.random.default_rng(seed))  # deterministic by seed
    assert 12 <= hall.width <= 28 and 10 <= hall.height <= 18 and 2 <= len(hall.doors) <= 4
    assert hall.unreachable() == []  # every stop from every door and hidden spawn, every door from every stop
    for d in hall.doors:  # a gap in the outline, its normal into the hall
        c, n = np.array(d.centre), np.array(d.normal)
        assert hall.on_outline(c) and 0 < c[0] + n[0] < hall.width + 1e-9 and 0 < c[1] + n[1] < hall.height + 1e-9
        assert not hall.crosses(c - 0.5 * n, c + 0.5 * n)[0]  # walkable through
    places = np.array([*hall.stops, *hall.robot_stations, *hall.hidden_spawns])
    assert (places > 0).all() and (places[:, 0] < hall.width).all() and (places[:, 1] < hall.height).all()
    assert hall.clearance(places).min() > 1.0
    for spawn in hall.hidden_spawns:  # out of every station's sight
        assert hall.crosses(np.array(hall.robot_stations), np.repeat(np.array(spawn)[None], 3, 0)).all()
    parts = np.array(hall.partitions).reshape(-1, 2, 2)
    for i in range(len(parts)):  # partitions neither cross nor end within 2 m of another
        others = np.delete(parts, i, 0)
        assert not crowd.segments_intersect(parts[i, :1], parts[i, 1:], others).any()
        for a, b in others:
            t = np.clip((parts[i] - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)  # [2] each end's nearest point
            assert np.linalg.norm(parts[i] - (a + t[:, None] * (b - a)), axis=1).min() >= 2.0


def _inside(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Which of ``points`` [N, 2] lie inside the convex polygon ``poly`` [K, 2] (its corners in order)."""
    edge = np.roll(poly, -1, 0) - poly  # [K, 2]
    side = edge[None, :, 0] * (points[:, None, 1] - poly[None, :, 1]) - edge[None, :, 1] * (points[:, None, 0]
                                                                                          - poly[None, :, 0])
    return (side > 0).all(1) | (side < 0).all(1)


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**31))
def test_cluttered_halls_are_usable_and_their_obstacles_stand_clear(seed):
    hall = crowd.random_hall(np.random.default_rng(seed), clutter=True)
    assert hall == crowd.random_hall(np.random.default_rng(seed), clutter=True)
    assert not crowd.random_hall(np.random.default_rng(seed)).obstacles  # (the random halls have none)
    assert hall.unreachable() == [] and 1 <= len(hall.obstacles) <= 8
    places = np.array([*hall.stops, *hall.robot_stations, *hall.hidden_spawns])
    assert hall.clearance(places).min() > 1.0
    doors = np.array([d.centre for d in hall.doors])
    outline_and_partitions = crowd._segments_array([*hall.outline(), *hall.partitions])
    edges = {len(poly) for poly in hall.obstacles}
    assert edges <= {4, 8}  # tables and octagonal pillars
    for k, poly in enumerate(hall.obstacles):
        corners = np.array(poly)
        u, v = np.roll(corners, -1, 0) - corners, np.roll(corners, -2, 0) - np.roll(corners, -1, 0)
        turn = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
        assert (turn > 0).all() or (turn < 0).all()  # convex, corners in order
        assert not _inside(places, corners).any()
        assert np.linalg.norm(doors[:, None] - corners[None], axis=-1).min() >= 2.5
        assert crowd._closest_on_walls(corners, outline_and_partitions)[1].min() >= 1.2
        for other in hall.obstacles[k + 1:]:  # 1.2 m between any two, to walk between them
            assert crowd._closest_on_walls(corners, crowd._segments_array(crowd._edges(other)))[1].min() >= 1.2 - 1e-9
    # their edges are walls (the people's repulsion, the robot's sight, the scene points) and their corners
    # path nodes; a path is the same from a fresh hall as from one whose lines between nodes are known
    assert len(hall.walls) == len(hall.outline()) + len(hall.partitions) + sum(len(p) for p in hall.obstacles)
    fresh = crowd.Hall.from_meta(hall.to_meta())
    assert fresh == hall
    for stop in hall.stops[::-1]:
        a, b = hall.shortest_path(hall.entry(hall.doors[0]), np.array(stop)), fresh.shortest_path(
            hall.entry(hall.doors[0]), np.array(stop))
        np.testing.assert_array_equal(np.array(a), np.array(b))
    assert not crowd.HALL.obstacles and "obstacles" not in crowd.HALL.to_meta()


def test_clutter_is_for_random_halls():
    with pytest.raises(ValueError, match="random halls"):
        crowd.make_crowd_recording(0, crowd.CrowdConfig(duration_s=1.0, clutter=True))


def test_people_keep_out_of_the_pillars_and_tables():
    rec = crowd.make_crowd_recording(5, crowd.CrowdConfig(duration_s=60.0, random_hall=True, clutter=True))
    hall = crowd.Hall.from_meta(rec.meta["hall"])
    assert hall.obstacles and hall == crowd.random_hall(np.random.default_rng([5, 1]), clutter=True)
    t = pd.DataFrame(rec.meta["truth"]).sort_values(["agent_id", "frame"])
    same = t.agent_id.to_numpy()[1:] == t.agent_id.to_numpy()[:-1]
    xy = t[["x", "y"]].to_numpy()
    assert same.sum() > 1000 and not hall.crosses(xy[:-1][same], xy[1:][same]).any()
    assert not any(_inside(xy, np.array(p)).any() for p in hall.obstacles)
    near = min(crowd._closest_on_walls(xy, crowd._segments_array(crowd._edges(p)))[1].min() for p in hall.obstacles)
    assert near < 1.0  # people do walk past them
    seen = t[t.visible].to_numpy()  # a pillar hides a person as a wall does
    robot = np.array([rec.meta["robot"]["x"][0], rec.meta["robot"]["y"][0]])
    assert len(seen) > 100 and not hall.crosses(np.repeat(robot[None], len(seen), 0), seen[:, 2:4].astype(float)).any()
    pts = np.stack([rec.meta["scene_points"]["x"], rec.meta["scene_points"]["y"]], 1)
    np.testing.assert_array_equal(pts, hall.wall_points())  # the pillars and tables among the scene points
    assert len(pts) > len(crowd.Hall.from_meta({**hall.to_meta(), "obstacles": []}).wall_points())


@pytest.fixture(scope="module")
def random_rec() -> Recording:
    return crowd.make_crowd_recording(23, crowd.CrowdConfig(duration_s=60.0, random_hall=True))  # one is pushed out


def test_a_random_hall_recording_keeps_to_its_own_hall(random_rec):
    hall = crowd.Hall.from_meta(random_rec.meta["hall"])
    assert hall == crowd.random_hall(np.random.default_rng([23, 1]))
    assert hall != crowd.HALL and hall != crowd.Hall.from_meta(
        crowd.make_crowd_recording(6, crowd.CrowdConfig(duration_s=1.0, random_hall=True)).meta["hall"])
    pts = np.stack([random_rec.meta["scene_points"]["x"], random_rec.meta["scene_points"]["y"]], 1)
    np.testing.assert_array_equal(pts, hall.wall_points())  # the model's scene points are this hall's walls
    robot = (random_rec.meta["robot"]["x"][0], random_rec.meta["robot"]["y"][0])
    assert robot in hall.robot_stations
    t = pd.DataFrame(random_rec.meta["truth"]).sort_values(["agent_id", "frame"])
    same = t.agent_id.to_numpy()[1:] == t.agent_id.to_numpy()[:-1]
    xy = t[["x", "y"]].to_numpy()
    assert same.sum() > 1000
    assert not hall.crosses(xy[:-1][same], xy[1:][same]).any()  # nobody walks through its walls
    assert not crowd.segments_intersect(xy[:-1][same], xy[1:][same], hall.wall_array).any()
    assert (xy > -0.5).all() and (xy[:, 0] < hall.width + 0.5).all() and (xy[:, 1] < hall.height + 0.5).all()
    seen = t[t.visible].to_numpy()  # the robot sees nobody through a wall
    robot_xy = np.repeat(np.array(robot)[None], len(seen), 0)
    assert len(seen) > 100 and not hall.crosses(robot_xy, seen[:, 2:4].astype(float)).any()


def test_synth_writes_random_halls(tmp_path, capsys):
    main(["data", "synth", "--out", str(tmp_path), "--halls", "random", "--train", "2", "--val", "0",
          "--test", "0", "--minutes", "0.2"])
    assert "random shape" in capsys.readouterr().out
    recs = crowd.load_split(tmp_path, "train")
    halls = [crowd.Hall.from_meta(r.meta["hall"]) for r in recs]
    assert halls[0] != halls[1] and crowd.HALL not in halls
    main(["data", "synth", "--out", str(tmp_path / "b"), "--train", "1", "--val", "0", "--test", "0",
          "--minutes", "0.2"])
    assert crowd.Hall.from_meta(crowd.load_split(tmp_path / "b", "train")[0].meta["hall"]) == crowd.HALL
    main(["data", "synth", "--out", str(tmp_path / "c"), "--halls", "cluttered", "--train", "1", "--val", "0",
          "--test", "0", "--minutes", "0.2"])
    assert "pillars and furniture" in capsys.readouterr().out
    assert crowd.Hall.from_meta(crowd.load_split(tmp_path / "c", "train")[0].meta["hall"]).obstacles


# --- studies ------------------------------------------------------------------------------------------------
def test_observed_steps_leaves_exactly_k(rec):
    ds = WindowDataset([rec], jp.PROTOCOL)
    for k in (1, 3, 7):
        s = ObservedSteps(k)(ds[40])
        H = s.num_hist
        assert not np.isfinite(s.positions[:, :H - k]).any()
        assert not np.isfinite(s.keypoints[:, :H - k]).any() and not np.isfinite(s.head_yaw[:, :H - k]).any()
        scored = s.score_mask
        assert np.isfinite(s.positions[scored, H - k:H]).all()
    with pytest.raises(ValueError):
        ObservedSteps(0)


def test_history_study_and_its_outputs(rec, tmp_path):
    models = {"cv": create_model("constant-velocity"), "cv-sampled": create_model("constant-velocity-sampled")}
    res = history_study(models, [rec], jp.PROTOCOL, jp.eval_transform(), steps=[1, 2, 7], progress=False)
    assert set(res) == {"cv", "cv-sampled"} and set(res["cv"]) == {"all", "1", "2", "7"}
    # one observed step gives constant velocity nothing to extrapolate: it can only stand still
    assert res["cv"]["1"]["min_ade"] > res["cv"]["2"]["min_ade"]
    assert res["cv"]["1"]["num_agents_scored"] >= res["cv"]["7"]["num_agents_scored"]
    png = plot_history_study(res, tmp_path / "h.png", dt=1 / 3)
    assert png.stat().st_size > 10_000
    table = study_table(res)
    assert "| cv |" in table and "min_ade (1 step)" in table


def test_synth_train_study_cli(tmp_path, capsys):
    data = tmp_path / "crowd"
    assert main(["data", "synth", "--out", str(data), "--seed", "2", "--minutes", "0.5", "--train", "1",
                 "--val", "1", "--test", "1"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--config", "jrdb", "--dataset", "crowd", "--data-root", str(data), "--out", str(run),
                 "--max-steps", "2", "--batch-size", "4", "--set", "hidden=32", "--set", "ff=32",
                 "--set", "val_max_windows=20", "--set", "anchor=velocity"]) == 0  # the crowd recipe's anchor
    out = tmp_path / "study"
    assert main(["study", "history", "--data-root", str(data), "--model", f"hst={run}",
                 "--model", "cv=constant-velocity", "--out", str(out)]) == 0
    saved = json.loads((out / "history.json").read_text())
    assert set(saved["results"]) == {"hst", "cv"} and (out / "history.png").is_file()
    assert main(["study", "modes", "--data-root", str(data), "--model", f"hst={run}", "--observed", "1",
                 "--out", str(tmp_path / "modes.png")]) == 0
    assert (tmp_path / "modes.png").stat().st_size > 10_000
    assert main(["eval", "--data-root", str(data), "--checkpoint", str(run)]) == 0  # the run's dataset: crowd
    assert "crowd" in capsys.readouterr().out
    # calibrate on the run's own validation split (dataset and data root from the run), as eval scores it
    assert main(["eval", "--dataset", "crowd", "--data-root", str(data), "--checkpoint", str(run), "--split", "val",
                 "--output-json", str(tmp_path / "val.json")]) == 0
    assert main(["calibrate", "--checkpoint", str(run), "--grid", "0.8", "--tolerance", "100", "--cov-grid", "1.5",
                 "--output-json", str(tmp_path / "cal.json")]) == 0
    assert "on crowd/val" in capsys.readouterr().out
    cal, val = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("cal", "val"))
    own = cal["scan"][str(cal["own"])]
    assert set(cal["scan"]) == {"0.8", str(cal["own"])}
    assert own["num_agents_scored"] == val["num_agents_scored"]
    assert own["min_ade"] == pytest.approx(val["min_ade"], rel=1e-5)
    assert cal["chosen"] == cal["own"]  # kept within the tolerance: the covariances scanned at its own spread
    assert cal["cov_scan"][str(cal["cov_own"])]["nll"] == pytest.approx(val["nll"], rel=1e-4)
    # a scale per future step under the JRDB protocol: the NLL before it is eval's, the steps are its 12
    assert main(["calibrate", "--checkpoint", str(run), "--grid", "1.0", "--cov-per-step", "--cov-keep-level",
                 "--output-json", str(tmp_path / "steps.json")]) == 0
    steps = json.loads((tmp_path / "steps.json").read_text())["cov_steps"]
    assert len(steps["scales"]) == 12 and steps["nll_all_own"] == pytest.approx(val["nll"], rel=1e-4)
    assert "held out:" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="pass --data-root, the folder `hst data convert --format jrdb`"):
        main(["calibrate", "--checkpoint", str(run), "--dataset", "jrdb"])
