import math
import warnings

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch import Predictor
from hstorch.data.dataset import SceneBatch, WindowDataset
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


def test_the_scale_stays_1_until_enough_positions_then_follows_the_likelihood_and_ages():
    c = OnlineCovScale(min_points=100, half_life=10.0)
    curve = -((np.log(c.scales) - math.log(2.0)) ** 2)  # highest at 2
    c.add(0.0, curve, 60)
    assert c.scale == 1.0  # 60 < 100 positions
    c.add(1.0, curve, 60)
    assert c.scale == pytest.approx(2.0, rel=0.04) and c.points == pytest.approx(60 * 0.5 ** 0.1 + 60)
    c.decay_to(11.0)  # ten seconds on: half of them
    assert c.points == pytest.approx((60 * 0.5 ** 0.1 + 60) / 2) and c.scale == 1.0
    with pytest.raises(ValueError, match="half_life"):
        OnlineCovScale(half_life=0)
    import json

    again = OnlineCovScale()  # a robot restarting in the same place
    again.load_state_dict(json.loads(json.dumps(c.state_dict())))
    assert again.points == c.points and again.half_life == 10.0 and again.time == 11.0
    again.add(12.0, curve, 200)
    c.add(12.0, curve, 200)
    assert again.scale == c.scale == pytest.approx(2.0, rel=0.04)
    with pytest.raises(ValueError, match="other scales"):
        OnlineCovScale(scales=(0.5, 1.0, 2.0)).load_state_dict(c.state_dict())


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 48), st.integers(0, 30)), min_size=1, max_size=40),
       st.integers(0, 10_000))
def test_a_window_is_served_only_what_was_over_before_it(windows, seed):
    """Changing what windows over after window w told changes nothing that w is served."""
    now = np.array([w[0] for w in windows], float)
    known = now + 12
    best = np.array([w[1] for w in windows])
    points = np.array([w[2] for w in windows], float)
    ll = -(np.arange(len(SCALES))[None, :] - best[:, None]) ** 2 * points[:, None]  # [W, S]
    served = served_scales(OnlineCovScale(min_points=20), ll, points, now, known)
    rng = np.random.default_rng(seed)
    for w in range(len(windows)):
        later = known > now[w]
        changed = np.where(later[:, None], rng.normal(size=ll.shape) * 100, ll)
        again = served_scales(OnlineCovScale(min_points=20), changed, points, now, known)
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
    ds = WindowDataset([walkers()], WindowSpec(8, 12, stride=1, score="full"))
    model = NoisyOracle(true_std=0.3, model_std=0.1)
    res = online_nll(model, ds, progress=False, min_points=200)
    assert res["nll"] == pytest.approx(evaluate(model, ds, progress=False)["nll"], abs=1e-6)
    assert res["cov_scale_online_final"] == pytest.approx(3.0, rel=0.07)
    assert res["nll_online"] < res["nll"] - 1.0  # at a 3x spread the NLL at scale 1 is far off
    assert res["num_positions"] == ds.num_scored * 12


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
    p = Predictor(StandStill(), dt=0.4, num_hist=8, num_future=12, online_cov_scale=OnlineCovScale(half_life=None),
                  restart_on_jump=False)
    early = None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(300):
            p.update(0.4 * k, {i: tuple(home[i] + rng.normal(0, 0.2, 2)) for i in range(10)})
            f = p.predict()
            if k == 4:  # at 1.6 s: the steps up to 0.8 s ago of the first two forecasts, 30 positions, are in
                early = (p.calibration.scale, p.calibration.points, f.covariances[0, 0, 0, 0, 0])
    assert early == (1.0, pytest.approx(30, rel=1e-3), pytest.approx(0.01))
    assert p.calibration.scale == pytest.approx(2 ** 0.5 * 2, rel=0.07)
    assert f.covariances[0, 0, 0, 0, 0] == pytest.approx(0.01 * p.calibration.scale ** 2)
    # 10 people, one forecast kept per 0.4 s, each step scored once it is max_gap (0.8 s) past: at 119.6 s the
    # forecasts of 0 .. 114 s (286) all 12 steps, those of 114.4 .. 118.4 s 11 .. 1 of theirs
    assert p.calibration.points == 10 * (286 * 12 + 66)
    assert Predictor(StandStill(), dt=0.4, online_cov_scale=True).calibration.half_life == 600.0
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
                 "--output-json", str(tmp_path / "e.json")]) == 0
    out = capsys.readouterr().out
    assert "nll_online" in out and "cov_scale_online" in out and "not the benchmark's protocol" in out
    res = json.loads((tmp_path / "e.json").read_text())
    per = [res["files"][f"rec{s}"] for s in (1, 2)]
    n = [p["num_positions"] for p in per]
    assert res["num_positions"] == sum(n)
    assert res["nll_online"] == pytest.approx((per[0]["nll_online"] * n[0] + per[1]["nll_online"] * n[1]) / sum(n))
    for p in per:  # the per-agent-step NLL, scored per file as the plain NLL is
        assert math.isfinite(p["nll_online"]) and min(abs(np.log(p["cov_scale_online"] / np.array(SCALES)))) < 1e-9
    assert main(["replay", "--recording", str(files[0]), "--pretrained", "eth_ucy-zara1", "--out",
                 str(tmp_path / "r"), "--gif-frames", "0", "--online-cov-scale"]) == 0
    assert "online covariance scale at the end" in capsys.readouterr().out
    scale = json.loads((tmp_path / "r" / "summary.json").read_text())["cov_scale_online"]
    assert min(abs(np.log(scale / np.array(SCALES)))) < 1e-9
