"""The map of the chance of a collision (hst calibrate --collision-map): what it does to a chance, where it
holds, how it is fitted, and how a forecast, the benchmark's scoring and the Predictor apply it."""

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_risk import forecast, scene_of_windows

from hstorch import Predictor, create_model
from hstorch.deploy import CollisionMap, Forecast
from hstorch.eval.collision import anyone_within, collision_metrics, disc_probability, fit_collision_map


def logit(p):
    return np.log(p) - np.log1p(-p)


def test_a_map_moves_each_chance_on_the_logit_scale_and_keeps_certainty_and_what_is_unknown():
    same = CollisionMap((0.5,), (0.0,), (1.0,))
    p = np.array([0.0, 1e-9, 0.01, 0.3, 0.999, 1.0, np.nan])
    np.testing.assert_allclose(same(p, 0.5), p, rtol=1e-12, atol=0)
    lower = CollisionMap((0.5,), (-2.0,), (0.9,))
    got = lower(p, 0.5)
    assert got[0] == 0.0 and got[5] == 1.0 and np.isnan(got[6])
    np.testing.assert_allclose(logit(got[1:5]), -2.0 + 0.9 * logit(p[1:5]), rtol=1e-9)
    assert (np.diff(got[:6]) > 0).all()  # a larger chance stays larger


def test_a_map_holds_at_the_radii_it_was_fitted_at_and_refuses_any_other():
    m = CollisionMap((0.3, 0.5, 1.0), (-3.0, -2.0, -0.5), (1.2, 1.0, 0.8))
    assert m.coefficients(0.5) == (-2.0, 1.0) and m.coefficients(0.5 + 1e-9) == (-2.0, 1.0)
    assert m.coefficients(0.3) == (-3.0, 1.2) and m.coefficients(1.0) == (-0.5, 0.8)
    for r in (0.29, 0.75, 1.01, 3.0):
        with pytest.raises(ValueError, match=rf"fitted at 0\.3, 0\.5, 1 m, not at {r:g} m .*--collision-radii {r:g}"):
            m.coefficients(r)
    with pytest.raises(ValueError, match="fitted at 0.5 m, not at 0.6 m"):
        CollisionMap((0.5,), (0.0,), (1.0,))(0.2, 0.6)
    for bad, match in ((((0.5, 0.3), (0, 0), (1, 1)), "increasing"), (((0.5,), (0, 0), (1,)), "one a and one b"),
                       (((0.5,), (0,), (-1,)), "positive"), (((0.5,), (math.nan,), (1,)), "finite")):
        with pytest.raises(ValueError, match=match):
            CollisionMap(*bad)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.floats(-4, 1), st.floats(0.5, 1.5))
def test_mapping_each_mode_makes_the_mixtures_chance_the_mapped_one(seed, a, b):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, (5, 4, 3)) ** rng.uniform(1, 8)  # [A, F, M]
    p[0, 0] = 0.0  # nobody near under any mode: stays so
    w = rng.dirichlet(np.ones(3))
    m = CollisionMap((0.5,), (a,), (b,))
    mapped = m.per_mode(p, w, 0.5)
    assert ((mapped >= 0) & (mapped <= 1)).all() and (mapped[0, 0] == 0).all()
    want = m(p @ w, 0.5)
    capped = (p * (want / np.where(p @ w > 0, p @ w, 1))[..., None] > 1).any(-1)  # a mode's chance above 1: capped
    np.testing.assert_allclose((mapped @ w)[~capped], want[~capped], rtol=1e-9, atol=1e-15)
    assert ((mapped @ w)[capped] <= want[capped] + 1e-12).all()


def test_a_forecast_with_a_map_gives_the_mapped_chances_and_raw_the_mixtures_own():
    f = forecast(2)
    m = CollisionMap((0.3, 0.6), (-1.5, -0.5), (0.9, 1.0))
    mapped = Forecast(**{**f.__dict__, "collision_map": m})
    robot = np.array([[0.0, 0.0], [0.2, 0.1], [0.4, 0.2], [0.6, 0.3]])
    raw, got = f.collision_probability(robot, 0.6), mapped.collision_probability(robot, 0.6)
    assert got.mapped and not raw.mapped and "mapped" in repr(got)
    np.testing.assert_allclose(got.per_track, m(raw.per_track, 0.6), rtol=1e-9)
    p = np.array([[[disc_probability(f.means[i, t, k], f.covariances[i, t, k], robot[t], 0.6) for k in range(3)]
                   for t in range(4)] for i in range(3)])  # [A, F, M]
    np.testing.assert_allclose(got.anyone, anyone_within(m.per_mode(p, f.weights, 0.6), f.weights, axis=0),
                               rtol=1e-9)
    assert (got.anyone < raw.anyone).all()  # a map that lowers every chance lowers the chance of anyone
    again = mapped.collision_probability(robot, 0.6, raw=True)
    np.testing.assert_array_equal(again.per_track, raw.per_track)
    with pytest.raises(ValueError, match="not at 1.5 m"):
        mapped.collision_probability(robot, 1.5)


def test_the_benchmarks_scoring_scores_the_mapped_chances_pair_by_pair():
    means, tril, probs, truth = scene_of_windows(4)
    mask = torch.ones(truth.shape[:3], dtype=torch.bool)
    m = CollisionMap((0.5, 0.8), (-2.0, -1.0), (1.1, 0.95))
    raw = collision_metrics(means, tril, probs, truth, mask, 0.8)
    got = collision_metrics(means, tril, probs, truth, mask, 0.8, collision_map=m)
    np.testing.assert_allclose(got["collision_predicted"], m(raw["collision_predicted"].numpy(), 0.8), rtol=1e-9)
    np.testing.assert_array_equal(got["collision_observed"], raw["collision_observed"])
    assert (got["collision_anyone_predicted"] <= raw["collision_anyone_predicted"] + 1e-12).all()
    with pytest.raises(ValueError, match="not at 0.3 m"):
        collision_metrics(means, tril, probs, truth, mask, 0.3, collision_map=m)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**31), st.floats(-3, 0.5), st.floats(0.7, 1.3))
def test_a_fit_finds_the_map_that_made_the_outcomes(seed, a, b):
    rng = np.random.default_rng(seed)
    n = 200_000
    chance = 1 / (1 + np.exp(-rng.normal(-3, 2, n)))  # chances from 1e-4 to 0.9
    happened = rng.uniform(size=n) < 1 / (1 + np.exp(-(a + b * logit(chance))))
    m = fit_collision_map({0.5: (chance, happened), 1.0: (chance, happened)}, "synthetic")
    assert m.radii == (0.5, 1.0) and m.pair_steps == (n, n) and m.fitted_on == "synthetic"
    assert m.a[0] == pytest.approx(a, abs=0.08) and m.b[0] == pytest.approx(b, abs=0.04)
    assert m.happened[0] == pytest.approx(happened.mean())
    with pytest.raises(ValueError, match="none of the 5 pair-steps came within"):
        fit_collision_map({0.5: (chance[:5], np.zeros(5, bool))})


def test_a_map_is_saved_and_loaded_and_a_bad_file_is_named(tmp_path):
    m = CollisionMap((0.3, 0.5), (-1.0, -2.0), (0.9, 1.1), (100, 200), (0.01, 0.02), "eth_ucy-eth, validation")
    back = CollisionMap.load(m.save(tmp_path / "map.json"))
    assert back == m and "0.3 m: a -1.00 b 0.90" in repr(back)
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "hstorch.collision_map",\n "version": 1,\n "radii": [0.5] oops}')
    with pytest.raises(ValueError, match=r"bad\.json, line 3: not JSON"):
        CollisionMap.load(bad)
    for d, match in (({"format": "other"}, "not a collision map"), ({**m.to_dict(), "version": 9}, "version 9"),
                     ({k: v for k, v in m.to_dict().items() if k != "b"}, "field.s. b are missing"),
                     ({**m.to_dict(), "radii": [0.5, 0.3]}, "increasing"),
                     ({**m.to_dict(), "a": ["x", 1]}, "could not convert")):
        bad.write_text(json.dumps(d))
        with pytest.raises(ValueError, match=match) as err:
            CollisionMap.load(bad)
        assert "bad.json" in str(err.value)
    with pytest.raises(FileNotFoundError, match="no such collision map"):
        CollisionMap.load(tmp_path / "none.json")


def test_a_predictor_given_a_map_hands_it_to_its_forecasts(tmp_path):
    path = CollisionMap((1.0,), (-1.0,), (1.0,)).save(tmp_path / "map.json")
    plain = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    mapped = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12, collision_map=path)
    for t in range(8):
        for p in (plain, mapped):
            p.update(0.4 * t, {1: [0.5 * t, 0.0], 2: [4.0 - 0.5 * t, 0.3]})
    raw, got = (p.predict().collision_probability([5.0, 0.0], 1.0) for p in (plain, mapped))
    assert ((raw.per_track > 0.01) & (raw.per_track < 0.99)).any()
    assert got.mapped and mapped.predict().collision_map == CollisionMap.load(path)
    assert repr(mapped).endswith("collision map at 1 m)") and "collision map" not in repr(plain)
    np.testing.assert_allclose(got.per_track, CollisionMap.load(path)(raw.per_track, 1.0), rtol=1e-9)


@pytest.mark.filterwarnings("ignore:this model reads position")
def test_hst_serve_maps_a_plans_chances_and_refuses_a_radius_the_map_does_not_cover(tmp_path):
    from test_serve import answers, frames, predictor

    cmap = CollisionMap((0.3, 0.5), (-1.0, -2.0), (1.0, 0.9))
    lines = [json.dumps(f) for f in frames(3)]
    plan = {"path": [[2.0, 0.0]] * 12, "radius": 0.5}
    raw = answers(predictor(), lines[:2] + [json.dumps({**frames(3)[-1], "plan": plan})])[-1]["collision"]
    def mapped_predictor() -> Predictor:
        p = predictor()
        p.collision_map = cmap
        return p

    got = answers(mapped_predictor(), lines[:2] + [json.dumps({**frames(3)[-1], "plan": plan})])[-1]["collision"]
    assert got["mapped"] is True and "mapped" not in raw
    np.testing.assert_allclose(got["tracks"]["7"], cmap(np.asarray(raw["tracks"]["7"]), 0.5), atol=2e-6)
    assert got["worst"] < raw["worst"]
    far = {**frames(3)[-1], "plan": {**plan, "radius": 1.0}}
    said = answers(mapped_predictor(), lines[:2] + [json.dumps(far)] + lines[2:])
    assert "plan: this collision map was fitted at 0.3, 0.5 m, not at 1 m" in said[2]["error"]
    assert "error" not in said[3]  # the refused line added no frame: the same frame is taken after it


def test_hst_replay_and_the_ros_nodes_take_a_map_and_refuse_one_that_misses_their_radius(tmp_path, capsys):
    import pandas as pd

    from hstorch.cli import main
    from hstorch.data.schema import Recording
    from hstorch.deploy.ros import NODE_PARAMETERS, node_bridge

    steps = 20
    t = 0.4 * np.arange(steps)
    tracks = pd.DataFrame({"timestamp": t, "frame": np.arange(steps), "agent_id": 1, "x": -4.0 + 0.4 * np.arange(steps),
                           "y": 0.1})
    rec = Recording(tracks, dt=0.4, name="cross", meta={"robot": {"timestamp": [0.0, 8.0], "x": [0.0, 0.0],
                                                                  "y": [0.0, 0.0]}})
    rec.to_parquet(tmp_path / "cross.parquet")
    path = CollisionMap((0.5, 0.6), (-3.0, -3.0), (1.0, 1.0)).save(tmp_path / "map.json")
    base = ["replay", "--recording", str(tmp_path / "cross.parquet"), "--pretrained", "eth_ucy-zara1",
            "--gif-frames", "0"]
    summaries = []
    for name, extra in (("raw", []), ("mapped", ["--collision-map", str(path)])):
        assert main([*base, "--out", str(tmp_path / name), "--collision-radius", "0.5", *extra]) == 0
        summaries.append(json.loads((tmp_path / name / "summary.json").read_text())["collision"])
    raw, mapped = summaries
    assert f"of the robot on its own path (mapped through {path})" in capsys.readouterr().out
    assert mapped["mapped"] and not raw["mapped"] and mapped["observed"] == raw["observed"] > 0
    assert mapped["predicted"] < raw["predicted"]
    with pytest.raises(SystemExit, match="fitted at 0.5, 0.6 m, not at 1 m"):
        main([*base, "--out", str(tmp_path / "far"), "--collision-radius", "1", "--collision-map", str(path)])
    with pytest.raises(SystemExit, match="pass that too"):
        main([*base, "--out", str(tmp_path / "none"), "--collision-map", str(path)])
    assert not (tmp_path / "far").exists() and not (tmp_path / "none").exists()
    params = {**NODE_PARAMETERS, "collision_map": str(path)}
    assert node_bridge({**params, "collision_radius": 0.5}).predictor.collision_map == CollisionMap.load(path)
    with pytest.raises(ValueError, match="fitted at 0.5, 0.6 m, not at 0.8 m"):
        node_bridge({**params, "collision_radius": 0.8})


def robot_recording(seed: int, with_path: bool = True):
    """Walkers that curve, and a robot creeping up from (3, 3), every step of its path known."""
    from test_calibrate import recording

    rec = recording(seed, agents=8, frames=40)
    if with_path:
        t = np.unique(rec.tracks["timestamp"].to_numpy())
        rec.meta["robot"] = {"timestamp": t.tolist(), "x": [3.0] * len(t),
                             "y": (3.0 + 0.02 * np.arange(len(t))).tolist()}
    return rec


def test_the_robots_pairs_are_each_persons_chance_of_coming_near_the_robot_on_its_recorded_path():
    """robot_pairs against Forecast.collision_probability of each window's prediction at the robot's
    future positions; a recording without a robot path is named."""
    from hstorch.data.dataset import WindowDataset, collate_scenes
    from hstorch.data.windows import WindowSpec
    from hstorch.eval.calibrate import robot_pairs

    model = create_model("constant-velocity")
    ds = WindowDataset([robot_recording(1), robot_recording(2)], WindowSpec(8, 12, stride=4, score="future"))
    got = robot_pairs(model, ds, [1.0], progress=False)[1.0]
    chances, hits = [], []
    for i in range(len(ds)):
        sc = ds[i]
        batch = collate_scenes([sc])
        pred = model.forecast(batch)
        truth = batch.future()[0].double().numpy()  # [A, F, 2]
        tril = pred.scale_tril[0].double()
        f = Forecast(0.0, np.arange(1.0, 13.0), list(range(sc.num_agents)), pred.means[0].double().numpy(),
                     (tril @ tril.transpose(-1, -2)).numpy(), pred.probs[0].double().numpy(),
                     np.zeros((sc.num_agents, 12, 2)), np.zeros(sc.num_agents))
        robot = sc.robot[8:].astype(np.float64)  # [F, 2]
        risk = f.collision_probability(robot, 1.0).per_track  # [A, F]
        known = np.isfinite(truth).all(-1)
        chances += risk[known].tolist()
        hits += (np.linalg.norm(truth - robot, axis=-1) <= 1.0)[known].tolist()
    assert len(got[0]) == len(chances) > 1000 and 0 < np.mean(hits) < 0.5
    assert got[1].sum() == sum(hits)
    np.testing.assert_allclose(np.sort(got[0]), np.sort(chances), atol=1e-9)
    bare = WindowDataset([robot_recording(1), robot_recording(3, with_path=False)], ds.spec)
    with pytest.raises(ValueError, match="1 recording.s. carry no robot path .*: curves3"):
        robot_pairs(model, bare, [1.0], progress=False)


def test_hst_calibrate_fits_on_the_robots_own_pairs_where_the_recordings_carry_its_path(tmp_path, capsys):
    from hstorch.cli import main

    files = []
    for i in range(4):
        files.append(str(tmp_path / f"r{i}.parquet"))
        robot_recording(20 + i).to_parquet(files[-1])
    bare = str(tmp_path / "bare.parquet")
    robot_recording(30, with_path=False).to_parquet(bare)
    out = tmp_path / "robot.json"
    capsys.readouterr()
    assert main(["calibrate", "--pretrained", "eth_ucy-zara1", "--files", *files, "--collision-map", str(out),
                 "--collision-radii", "1.5"]) == 0
    assert "the robot on its recorded path and each person" in capsys.readouterr().out
    robot = CollisionMap.load(out)
    assert robot.pairs == "robot" and "the robot's pairs" in repr(robot)
    assert main(["calibrate", "--pretrained", "eth_ucy-zara1", "--files", *files, "--collision-map", str(out),
                 "--collision-radii", "1.5", "--collision-pairs", "strangers"]) == 0
    strangers = CollisionMap.load(out)
    assert strangers.pairs == "strangers" and strangers.pair_steps != robot.pair_steps
    assert strangers.model == robot.model == "eth_ucy-zara1"
    capsys.readouterr()
    assert main(["eval", "--pretrained", "eth_ucy-hotel", "--files", files[0], "--collision-radius", "1.5",
                 "--collision-map", str(out)]) == 0
    assert f"note: {out} was fitted for eth_ucy-zara1; here it maps the chances of eth_ucy-hotel" in \
        capsys.readouterr().err
    with pytest.raises(SystemExit, match="--collision-pairs robot: bare carries no robot path"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--files", files[0], bare, "--collision-map", str(out),
              "--collision-pairs", "robot"])


def test_the_reliability_table_of_pairs_is_the_benchmarks_own(tmp_path):
    """binned() of the pairs' chances and outcomes holds, per bin, the means hst eval's collision_bin*
    figures average to; plot_collision_map draws them, a panel per radius."""
    from hstorch import viz
    from hstorch.eval.collision import BINS, binned

    means, tril, probs, truth = scene_of_windows(5, B=6, A=6)
    got = collision_metrics(means, tril, probs, truth, torch.ones(truth.shape[:3], dtype=torch.bool), 1.0)
    table = binned(got["collision_predicted"].numpy(), got["collision_observed"].numpy())
    assert sum(table[f"collision_bin{i}_n"] for i in range(len(BINS) - 1)) == len(got["collision_predicted"])
    for i in range(len(BINS) - 1):
        p, o = got[f"collision_bin{i}_predicted"], got[f"collision_bin{i}_observed"]
        keep = torch.isfinite(p)
        assert table[f"collision_bin{i}_n"] == int(keep.sum())
        if keep.any():
            assert table[f"collision_bin{i}_predicted"] == pytest.approx(float(p[keep].mean()))
            assert table[f"collision_bin{i}_observed"] == pytest.approx(float(o[keep].mean()))
        else:
            assert f"collision_bin{i}_predicted" not in table
    rng = np.random.default_rng(0)
    chance = rng.uniform(0, 0.3, 5000)
    hit = rng.uniform(size=5000) < chance / 2
    m = CollisionMap((0.5,), (-0.7,), (1.0,))
    panel = {"as forecast": binned(chance, hit), "mapped": binned(m(chance, 0.5), hit)}
    lines = viz._reliability_lines(panel, "collision_bin")
    assert set(lines) == {"as forecast", "mapped"} and len(lines["mapped"]) >= 3
    one = viz.plot_collision_map({"within 0.5 m": panel}, tmp_path / "one.png")
    two = viz.plot_collision_map({"within 0.5 m": panel, "within 1 m": panel}, tmp_path / "two.png")
    from PIL import Image

    assert Image.open(two).size[0] == pytest.approx(2 * Image.open(one).size[0], rel=0.05)
    with pytest.raises(ValueError, match="no bin of 30 pairs"):
        viz.plot_collision_map({"within 0.5 m": {"few": binned(chance[:20], hit[:20])}}, tmp_path / "none.png")
