import math
import warnings

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch import Predictor
from hstorch.data.dataset import SceneBatch, WindowDataset, collate_scenes
from hstorch.data.eth_ucy import PROTOCOL
from hstorch.data.schema import Recording
from hstorch.data.windows import WindowSpec
from hstorch.eval.online import SCALES, OnlineCovScale, online_nll, scale_log_likelihood, served_scales
from hstorch.eval.runner import evaluate
from hstorch.prediction import Prediction

ONE = int(np.argmin(np.abs(np.log(SCALES))))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 4), st.integers(0, 10_000))
def test_scale_log_likelihood_is_the_mixture_log_density_with_scaled_factors(n, m, seed):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, m, 2, generator=g, dtype=torch.float64)
    tril = torch.zeros(n, m, 2, 2, dtype=torch.float64)
    tril[..., 0, 0] = 0.05 + torch.rand(n, m, generator=g, dtype=torch.float64)
    tril[..., 1, 1] = 0.05 + torch.rand(n, m, generator=g, dtype=torch.float64)
    tril[..., 1, 0] = torch.randn(n, m, generator=g, dtype=torch.float64) * 0.3
    log_w = torch.log_softmax(torch.randn(n, m, generator=g, dtype=torch.float64), -1)
    x = torch.randn(n, 2, generator=g, dtype=torch.float64)
    scales = (0.3, 1.0, 2.5)
    got = scale_log_likelihood(x, means, tril, log_w, scales)  # [n, 3]
    for j, s in enumerate(scales):
        mix = torch.distributions.MixtureSameFamily(torch.distributions.Categorical(logits=log_w),
                                                    torch.distributions.MultivariateNormal(means, scale_tril=s * tril))
        torch.testing.assert_close(got[:, j], mix.log_prob(x))


def test_each_step_keeps_1_until_enough_positions_then_follows_its_likelihood_and_ages():
    c = OnlineCovScale(steps=2, min_points=100, half_life=10.0)
    logs = np.log(c.scales)
    curve = np.stack([-((logs - math.log(2.0)) ** 2), -((logs - math.log(0.5)) ** 2)])  # [2, S]: best 2, 0.5
    c.add(0.0, curve, [60, 60])
    assert c.scale.tolist() == [1.0, 1.0]  # 60 < 100 positions at each step
    c.add(1.0, curve, [60, 30])
    assert c.scale == pytest.approx([2.0, 1.0], rel=0.04)  # the second step has 90 only
    assert c.points == pytest.approx([60 * 0.5 ** 0.1 + 60, 60 * 0.5 ** 0.1 + 30])
    c.add(1.0, curve, [0, 40])
    assert c.scale == pytest.approx([2.0, 0.5], rel=0.04)
    c.decay_to(11.0)  # ten seconds on: half of them
    assert c.points == pytest.approx([(60 * 0.5 ** 0.1 + 60) / 2, (60 * 0.5 ** 0.1 + 70) / 2])
    assert c.scale.tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="half_life"):
        OnlineCovScale(half_life=0)
    import json

    again = OnlineCovScale(steps=2)  # a robot restarting in the same place
    again.load_state_dict(json.loads(json.dumps(c.state_dict())))
    assert again.points.tolist() == c.points.tolist() and again.half_life == 10.0 and again.time == 11.0
    again.add(12.0, curve, [200, 200])
    c.add(12.0, curve, [200, 200])
    assert again.scale.tolist() == c.scale.tolist() and c.scale == pytest.approx([2.0, 0.5], rel=0.04)
    with pytest.raises(ValueError, match="other scales"):
        OnlineCovScale(steps=2, scales=(0.5, 1.0, 2.0)).load_state_dict(c.state_dict())
    with pytest.raises(ValueError, match="for 2 future steps, this one for 12"):
        OnlineCovScale(steps=12).load_state_dict(c.state_dict())


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 48), st.integers(0, 30)), min_size=1, max_size=40),
       st.integers(0, 10_000))
def test_a_window_is_served_only_what_was_over_before_it(windows, seed):
    """Changing what windows over after window w told changes nothing that w is served."""
    now = np.array([w[0] for w in windows], float)
    known = now + 12
    best = np.array([w[1] for w in windows])
    points = np.array([w[2] for w in windows], float)
    ll = (-(np.arange(len(SCALES))[None, :] - best[:, None]) ** 2 * points[:, None])[:, None]  # [W, 1, S]
    points = points[:, None]  # [W, 1]
    served = served_scales(OnlineCovScale(min_points=20), ll, points, now, known)[:, 0]
    rng = np.random.default_rng(seed)
    for w in range(len(windows)):
        later = known > now[w]
        changed = np.where(later[:, None, None], rng.normal(size=ll.shape) * 100, ll)
        again = served_scales(OnlineCovScale(min_points=20), changed, points, now, known)[:, 0]
        assert again[w] == served[w]
        if points[~later].sum() < 20:
            assert served[w] == ONE  # too little known: the model's own scale


class NoisyOracle:
    """A test forecaster that knows the future (it reads the batch's future steps, as no model may) and
    misplaces it by a fixed draw of N(0, true_std^2), predicting a spread of ``model_std``: the scale that
    fits is true_std / model_std."""

    num_modes = 2

    def __init__(self, true_std: float, model_std: float) -> None:
        self.true_std, self.model_std = true_std, model_std

    def forecast(self, batch: SceneBatch) -> Prediction:
        fut = torch.nan_to_num(batch.future())  # [B, A, F, 2]
        g = torch.Generator().manual_seed(int(1000 * float(fut.abs().sum())) % (2 ** 31))
        off = torch.randn(*fut.shape, generator=g) * self.true_std
        means = (fut + off)[:, :, :, None].expand(-1, -1, -1, 2, -1).clone()
        means[..., 1, :] += 50.0  # a second mode far away, of small weight
        tril = torch.eye(2).expand(*means.shape[:-1], 2, 2) * self.model_std
        logits = torch.tensor([[0.0, -3.0]]).expand(fut.shape[0], 2)
        return Prediction(means, tril.clone(), logits.clone())


def walkers(n: int = 12, steps: int = 120, dt: float = 0.4) -> Recording:
    rows = [(k * dt, k, i, 0.9 * k * dt + i, 0.3 * i * math.sin(0.1 * k)) for k in range(steps) for i in range(n)]
    return Recording(pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"]), dt=dt)


def test_online_nll_finds_the_scale_a_misplaced_spread_calls_for_and_scores_the_protocol_nll_too():
    ds = WindowDataset([walkers(n=6, steps=400)], WindowSpec(8, 12, stride=1, score="full"))
    model = NoisyOracle(true_std=0.3, model_std=0.1)
    res = online_nll(model, ds, progress=False, min_points=50, coverage=(0.5, 0.9))
    plain = evaluate(model, ds, progress=False, coverage=(0.5, 0.9))
    assert res["nll"] == pytest.approx(plain["nll"], abs=1e-6)
    # a spread 3x too narrow holds the truth in its 50% region 7% of the time; at the scales served it is
    # close to right (the first 28 of 381 windows, before 50 positions a step are in, are served scale 1)
    assert plain["coverage_50"] < 0.1 and plain["coverage_90"] < 0.3
    assert res["coverage_50_online"] == pytest.approx(0.5, abs=0.06)
    assert res["coverage_90_online"] == pytest.approx(0.9, abs=0.06)
    assert res["cov_scale_online_steps"] == pytest.approx([3.0] * 12, rel=0.07)  # every step alike here
    assert res["cov_scale_online"] == pytest.approx(3.0, rel=0.07)
    assert res["nll_online"] < res["nll"] - 1.0  # at a 3x spread the NLL at scale 1 is far off
    assert res["num_positions"] == ds.num_scored * 12


def test_the_chance_of_a_collision_at_the_scales_served_is_the_plain_one_until_a_scale_is_learnt():
    """collision_radius: the *_online figures are the plain ones while every scale served is 1 (too few
    positions to learn one), and move once the 3x too narrow spread is widened."""
    ds = WindowDataset([walkers(n=6, steps=200)], WindowSpec(8, 12, stride=1, score="full"))
    model = NoisyOracle(true_std=0.3, model_std=0.1)
    plain = evaluate(model, ds, progress=False, collision_radius=1.2)
    never = online_nll(model, ds, progress=False, min_points=math.inf, collision_radius=1.2)
    for key in ("collision_predicted", "collision_observed", "collision_skill", "collision_anyone_predicted",
                "collision_anyone_brier"):  # (here someone is always within reach: no anyone skill)
        assert never[f"{key}_online"] == pytest.approx(plain[key], abs=1e-9), key
    learnt = online_nll(model, ds, progress=False, min_points=50, collision_radius=1.2)
    assert learnt["collision_observed_online"] == pytest.approx(plain["collision_observed"], abs=1e-12)
    assert learnt["collision_predicted_online"] != pytest.approx(plain["collision_predicted"], abs=1e-4)


class StandStill:
    """Predicts each person stays where last seen, with a spread of 0.1 m (one mode)."""

    num_modes = 1

    def forecast(self, batch: SceneBatch) -> Prediction:
        last = batch.history()[:, :, -1]  # [B, A, 2]
        means = last[:, :, None, None].expand(-1, -1, batch.num_future, 1, -1).clone()
        tril = torch.eye(2).expand(*means.shape[:-1], 2, 2) * 0.1
        return Prediction(means, tril.clone(), torch.zeros(last.shape[0], 1))


def test_the_predictor_learns_the_scale_from_its_own_past_forecasts():
    """People standing still, seen with 0.2 m of noise on each coordinate: a forecast from the last
    (noisy) sighting is off by sqrt(2) 0.2 per coordinate, and its 0.1 m spread wants 2.83x. The scale is
    1 until 240 scored positions are in, and the covariances come out times its square."""
    rng = np.random.default_rng(0)
    home = rng.uniform(-5, 5, (10, 2))
    p = Predictor(StandStill(), dt=0.4, num_hist=8, num_future=12,
                  online_cov_scale=OnlineCovScale(12, half_life=None), restart_on_jump=False)
    early = None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(300):
            p.update(0.4 * k, {i: tuple(home[i] + rng.normal(0, 0.2, 2)) for i in range(10)})
            f = p.predict()
            if k == 3:  # at 1.2 s: the first forecast's first step (0.4 s, 0.8 s ago), 10 positions, is in
                early = (p.calibration.scale.tolist(), p.calibration.points.tolist(), f.covariances[0, :, 0, 0, 0])
    assert early[0] == [1.0] * 12 and early[1] == [10] + [0] * 11 and early[2] == pytest.approx([0.01] * 12)
    assert p.calibration.scale == pytest.approx([2 ** 0.5 * 2] * 12, rel=0.08)
    assert f.covariances[0, :, 0, 0, 0] == pytest.approx(0.01 * p.calibration.scale ** 2)
    # 10 people, one forecast kept per 0.4 s, each step scored once it is max_gap (0.8 s) past: at 119.6 s the
    # forecasts of 0 .. 114 s (286) all 12 steps, those of 114.4 .. 118.4 s 11 .. 1 of theirs
    assert p.calibration.points.tolist() == [10 * (286 + 11 - f) for f in range(12)]  # step f+1: 11 - f more
    assert p.calibration.points.sum() == 10 * (286 * 12 + 66)
    default = Predictor(StandStill(), dt=0.4, online_cov_scale=True).calibration
    assert default.half_life == 600.0 and default.steps == 12
    with pytest.raises(ValueError, match="learns 6 steps; this predictor predicts 12"):
        Predictor(StandStill(), dt=0.4, online_cov_scale=OnlineCovScale(6))
    off = Predictor(StandStill(), dt=0.4, num_hist=8, num_future=12)
    off.update(0.0, {0: (0.0, 0.0)})
    assert off.calibration is None and off.predict().covariances[0, 0, 0, 0, 0] == pytest.approx(0.01)


def test_hst_eval_and_replay_report_the_online_scale(tmp_path, capsys):
    import json

    from hstorch.cli import main
    from hstorch.data.synthetic import make_demo_recording

    files = []
    for seed in (1, 2):
        rec = make_demo_recording(num_agents=6, num_steps=60, seed=seed)
        files.append(tmp_path / f"rec{seed}.parquet")
        rec.to_parquet(files[-1])
    assert main(["eval", "--model", "constant-velocity-sampled", "--files", *map(str, files), "--online-cov-scale",
                 "--coverage", "--output-json", str(tmp_path / "e.json")]) == 0
    out = capsys.readouterr().out
    assert "nll_online" in out and "cov_scale_online" in out and "not the benchmark's" in out
    res = json.loads((tmp_path / "e.json").read_text())
    per = [res["files"][f"rec{s}"] for s in (1, 2)]
    n = [p["num_positions"] for p in per]
    assert res["num_positions"] == sum(n)
    for key in ("nll_online", "coverage_50_online", "coverage_90_online"):  # pooled over scored positions
        assert res[key] == pytest.approx((per[0][key] * n[0] + per[1][key] * n[1]) / sum(n))
    assert 0 <= res["coverage_50_online"] <= res["coverage_90_online"] <= 1
    for p in per:  # the per-agent-step NLL, scored per file as the plain NLL is
        assert math.isfinite(p["nll_online"]) and len(p["cov_scale_online_steps"]) == 12
        assert all(min(abs(np.log(x / np.array(SCALES)))) < 1e-9 for x in p["cov_scale_online_steps"])
    assert main(["replay", "--recording", str(files[0]), "--pretrained", "eth_ucy-zara1", "--out",
                 str(tmp_path / "r"), "--gif-frames", "0", "--online-cov-scale"]) == 0
    assert "online covariance scale at the end" in capsys.readouterr().out
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    scales = summary["cov_scale_online"]
    assert len(scales) == 12 and all(min(abs(np.log(x / np.array(SCALES)))) < 1e-9 for x in scales)
    assert summary["model"] == "eth_ucy-zara1"
    resumed = OnlineCovScale(12)  # all it learnt: a robot restarting in the place picks it up
    resumed.load_state_dict(summary["cov_scale_online_state"])
    assert resumed.scale.tolist() == scales
    # each prediction's scales: a table and its plot; the last prediction's are the summary's
    table = pd.read_csv(tmp_path / "r" / "cov_scales.csv")
    predictions = pd.read_parquet(tmp_path / "r" / "predictions.parquet")["timestamp"].nunique()
    assert len(table) == 12 * predictions and list(table.columns) == ["timestamp", "step", "horizon_s", "scale",
                                                                      "positions"]
    last = table[table.timestamp == table.timestamp.max()].sort_values("step")
    assert last.scale.tolist() == pytest.approx(scales) and (table.scale.iloc[:12] == 1).all()  # 1 until scored
    assert (tmp_path / "r" / "cov_scales.png").stat().st_size > 0
    # baked into the model file: its scales are the shipped ones times the factors learnt, so an export carries them
    from hstorch.models.hst.config import cov_scales
    from hstorch.models.hst.pretrained import load_pretrained
    from hstorch.train.checkpoint import load_model

    baked = tmp_path / "baked.safetensors"
    assert main(["calibrate", "--pretrained", "eth_ucy-zara1", "--from-online", str(tmp_path / "r" / "summary.json"),
                 "--write", str(baked)]) == 0
    said = capsys.readouterr().out
    assert f"wrote {baked}" in said and "scored positions)" in said and "note: the replay ran" not in said
    shipped, mine = load_pretrained("eth_ucy-zara1"), load_model(baked)
    assert cov_scales(mine.cfg) == pytest.approx([s * x for s, x in zip(cov_scales(shipped.cfg), scales, strict=True)],
                                                  rel=1e-5)
    batch = collate_scenes([WindowDataset([Recording.from_parquet(files[0])], PROTOCOL)[0]])
    a, b = shipped.forecast(batch), mine.forecast(batch)
    torch.testing.assert_close(b.scale_tril, a.scale_tril * torch.tensor(scales, dtype=torch.float32).view(-1, 1, 1, 1))
    torch.testing.assert_close(b.means, a.means, equal_nan=True)
    with pytest.raises(SystemExit, match="scores no data: drop --files"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--from-online", str(tmp_path / "r" / "summary.json"),
              "--files", str(files[0]), "--write", str(baked)])
    (tmp_path / "other.json").write_text(json.dumps({"scales": [1.0]}))
    with pytest.raises(SystemExit, match="holds neither a replay's summary.json"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--from-online", str(tmp_path / "other.json"),
              "--write", str(baked)])
    state = OnlineCovScale(6).state_dict()
    (tmp_path / "six.json").write_text(json.dumps(state))
    with pytest.raises(SystemExit, match="gives 6 factors .* predicts 12 steps"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--from-online", str(tmp_path / "six.json"),
              "--write", str(baked)])
    assert main(["replay", "--recording", str(files[0]), "--pretrained", "eth_ucy-zara1", "--out",
                 str(tmp_path / "r"), "--gif-frames", "0"]) == 0  # without: no stale scales left from before
    assert not (tmp_path / "r" / "cov_scales.csv").exists() and not (tmp_path / "r" / "cov_scales.png").exists()
    with pytest.raises(SystemExit, match="without online scales: replay with --online-cov-scale"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--from-online", str(tmp_path / "r" / "summary.json"),
              "--write", str(baked)])


def test_forecasts_of_a_track_that_jumped_or_was_forgotten_are_not_scored():
    """An id switch hands the id to someone 30 m away: the forecasts made for the one before are not
    scored against the other (they would drive every scale to the top of the grid); nor are those of a
    track forgotten whose id comes back later."""
    rng = np.random.default_rng(1)
    home = rng.uniform(-5, 5, (10, 2))
    p = Predictor(StandStill(), dt=0.4, num_hist=8, num_future=12, online_cov_scale=True)
    with pytest.warns(UserWarning, match="faster than anyone walks"):
        for k in range(200):
            frame = {i: tuple(home[i] + rng.normal(0, 0.2, 2) + (30.0 if i == 0 and k >= 100 else 0.0))
                     for i in range(10) if not (i == 1 and 120 <= k < 140)}  # track 1 gone 8 s, then back
            p.update(0.4 * k, frame)
            p.predict()
    assert p.jumps == 1
    assert p.calibration.scale == pytest.approx([2 ** 0.5 * 2] * 12, rel=0.08)


def test_the_reliability_plot_gets_a_panel_for_the_online_scales(tmp_path):
    """Rows with coverage_<P>_online keys (hst eval --online-cov-scale --reliability-plot) drew nothing but a
    crash (int("50_online")); now a second panel, twice as wide a figure."""
    from PIL import Image

    def image_size(path):  # noqa: ANN001, ANN202
        with Image.open(path) as im:
            return im.size

    from hstorch.cli import main
    from hstorch.data.synthetic import make_demo_recording
    from hstorch.viz import plot_reliability

    rows = {"a": {f"coverage_{p}": p / 100 for p in range(5, 100, 5)}}
    one = plot_reliability(rows, tmp_path / "one.png")
    online = {f"coverage_{p}_online": (p / 100) ** 0.5 for p in range(5, 100, 5)}
    both = plot_reliability({"a": {**rows["a"], **online}}, tmp_path / "both.png")
    (w1, h1), (w2, h2) = image_size(one), image_size(both)
    assert h1 == h2 and w2 > 1.8 * w1
    rec = make_demo_recording(num_agents=6, num_steps=60, seed=1)
    rec.to_parquet(tmp_path / "rec.parquet")
    assert main(["eval", "--model", "constant-velocity-sampled", "--files", str(tmp_path / "rec.parquet"),
                 "--online-cov-scale", "--reliability-plot", str(tmp_path / "rel.png")]) == 0
    assert image_size(tmp_path / "rel.png") == (w2, h2)


def test_plot_of_the_online_scales_refuses_mismatched_shapes(tmp_path):
    from hstorch.viz import plot_cov_scales

    times, scales = np.arange(5) * 0.4, np.exp(np.random.default_rng(0).normal(0, 0.3, (5, 12)))
    assert plot_cov_scales(times, scales, tmp_path / "s.png").stat().st_size > 0
    for t, s in ((times[:4], scales), (times, scales[:, 0]), (times[:0], scales[:0])):
        with pytest.raises(ValueError, match=r"need scales \[P, F\]"):
            plot_cov_scales(t, s, tmp_path / "bad.png")


@pytest.mark.parametrize("files", [1, 2])
def test_hst_eval_online_runs_the_model_once_to_the_figures_of_two_passes(tmp_path, monkeypatch, files):
    """hst eval --online-cov-scale: each window goes through the model once, and the figures (per recording
    and pooled), the per-agent rows and the online figures are those of evaluate() and online_nll() run
    apart, as they were."""
    import json

    import pandas as pd

    from hstorch.cli import main
    from hstorch.data.dataset import WindowDataset
    from hstorch.data.synthetic import make_demo_recording
    from hstorch.data.windows import WindowSpec
    from hstorch.eval.runner import evaluate
    from hstorch.models.baselines import SampledConstantVelocity

    recs, paths = [], []
    for seed in range(1, files + 1):
        recs.append(make_demo_recording(num_agents=6, num_steps=40, seed=seed))
        paths.append(tmp_path / f"rec{seed}.parquet")
        recs[-1].to_parquet(paths[-1])
    seen = []
    forecast = SampledConstantVelocity.forecast
    monkeypatch.setattr(SampledConstantVelocity, "forecast",
                        lambda self, batch: seen.append(batch.positions.shape[0]) or forecast(self, batch))
    out = tmp_path / "e.json"
    assert main(["eval", "--model", "constant-velocity-sampled", "--files", *map(str, paths), "--online-cov-scale",
                 "--coverage", "--per-agent", str(tmp_path / "rows.csv"), "--output-json", str(out)]) == 0
    spec = WindowSpec(8, 12, stride=1, score="future")
    parts = [WindowDataset([r], spec) for r in recs]
    assert sum(seen) == sum(len(p) for p in parts)  # once per window
    got = json.loads(out.read_text())
    model = SampledConstantVelocity()
    for name, part in zip([f"rec{s}" for s in range(1, files + 1)], parts, strict=True):
        mine = got["files"][name] if files > 1 else got
        plain = evaluate(model, part, [1.2, 2.4, 3.6, 4.8], progress=False, coverage=(0.05, 0.5, 0.9))
        online = online_nll(model, part, progress=False, coverage=(0.5, 0.9))
        for key in ("min_ade", "min_fde", "ml_ade", "nll", "coverage_50", "min_ade@2.4s", "num_agents_scored"):
            assert mine[key] == pytest.approx(plain[key], rel=1e-9), key
        for key in ("nll_online", "coverage_50_online", "coverage_90_online", "cov_scale_online"):
            assert mine[key] == pytest.approx(online[key], rel=1e-9), key
    rows = pd.read_csv(tmp_path / "rows.csv")
    assert len(rows) == sum(got["files"][f]["num_agents_scored"] for f in got["files"]) if files > 1 else \
        len(rows) == got["num_agents_scored"]
    assert not rows.duplicated(["recording", "timestamp", "agent_id"]).any()
    if files > 1:  # pooled: every scored agent once
        both = evaluate(model, WindowDataset(recs, spec), [1.2, 2.4, 3.6, 4.8], progress=False)
        assert got["min_ade"] == pytest.approx(both["min_ade"], rel=1e-9)
        assert got["num_agents_scored"] == both["num_agents_scored"]
