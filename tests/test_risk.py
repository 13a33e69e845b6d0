import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import dblquad
from scipy.stats import ncx2

from hstorch import Predictor
from hstorch.deploy import CollisionRisk, Forecast, disc_probability
from hstorch.eval.collision import collision_metrics, companions


def disc_mass_by_quadrature(mu, cov, centre, r):
    """The reference: the Gaussian's density integrated over the disc in polar coordinates about its centre."""
    inv, det = np.linalg.inv(cov), np.linalg.det(cov)

    def density(rho, theta):
        x = centre + rho * np.array([math.cos(theta), math.sin(theta)]) - mu
        return rho * math.exp(-0.5 * x @ inv @ x) / (2 * math.pi * math.sqrt(det))

    return dblquad(density, 0, 2 * math.pi, 0, r, epsabs=1e-11, epsrel=1e-10)[0]


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-4, 100), st.floats(0, 5), st.floats(0, 2 * math.pi), st.floats(0.01, 3))
def test_a_round_gaussian_has_the_non_central_chi_square_mass(sigma, dist, angle, r):
    mu = dist * np.array([math.cos(angle), math.sin(angle)]) + np.array([3.0, -2.0])
    p = disc_probability(mu, np.eye(2) * sigma**2, np.array([3.0, -2.0]), r)
    assert p == pytest.approx(ncx2.cdf(r**2 / sigma**2, 2, dist**2 / sigma**2), abs=1e-6)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.03, 1.0), st.floats(0.1, 1.5))
def test_any_gaussian_has_the_mass_its_density_integrates_to(seed, scale, r):
    """Against the density integrated by scipy's dblquad, which misses the mass of a Gaussian far narrower
    than the disc: every Gaussian here is at least r / 20 wide (the round ones test spreads down to 0.1 mm)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(2, 2)) * scale
    cov = a @ a.T + np.eye(2) * (0.05 * r) ** 2
    mu, centre = rng.normal(size=2), rng.normal(size=2)
    assert disc_probability(mu, cov, centre, r) == pytest.approx(disc_mass_by_quadrature(mu, cov, centre, r),
                                                                 abs=1e-7)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0, 2 * math.pi), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))
def test_the_mass_is_the_same_in_any_frame_and_grows_with_the_radius(seed, turn, tx, ty):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(4, 2, 2)) * rng.uniform(0.001, 1, (4, 1, 1))
    cov, mu, centre = a @ a.transpose(0, 2, 1), rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    p = disc_probability(mu, cov, centre, 0.7)
    moved = disc_probability(mu @ rot.T + (tx, ty), rot @ cov @ rot.T, centre @ rot.T + (tx, ty), 0.7)
    np.testing.assert_allclose(moved, p, atol=1e-7)
    wider = disc_probability(mu, cov, centre, 0.9)
    assert ((0 <= p) & (p <= wider + 1e-12) & (wider <= 1)).all()


def test_a_point_mass_is_inside_or_outside_and_missing_values_stay_missing():
    mu = np.array([[0.5, 0.0], [0.0, 1.5], [np.nan, 0.0]])
    np.testing.assert_array_equal(disc_probability(mu, np.zeros((2, 2)), np.zeros(2), 1.0)[:2], [1.0, 0.0])
    assert np.isnan(disc_probability(mu, np.zeros((2, 2)), np.zeros(2), 1.0)[2])
    line = np.array([[1.0, 0.0], [0.0, 0.0]])  # a degenerate Gaussian along x, through the disc's centre
    assert disc_probability([0.0, 0.0], line, [0.0, 0.0], 0.5) == pytest.approx(math.erf(0.5 / math.sqrt(2)))
    assert np.isnan(disc_probability([0.0, 0.0], np.full((2, 2), np.nan), [0.0, 0.0], 1.0))
    with pytest.raises(ValueError, match="radius"):
        disc_probability([0.0, 0.0], np.eye(2), [0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="not positive semi-definite"):
        disc_probability([0.0, 0.0], np.array([[1.0, 2.0], [2.0, 1.0]]), [0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        disc_probability([0.0, 0.0, 0.0], np.eye(2), [0.0, 0.0], 1.0)


def forecast(seed: int = 0, tracks: int = 3, steps: int = 4, modes: int = 3) -> Forecast:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(tracks, steps, modes, 2, 2)) * 0.3
    w = rng.uniform(0.2, 1, modes)
    return Forecast(timestamp=10.0, times=10.0 + 0.4 * np.arange(1, steps + 1), track_ids=[f"p{i}" for i in
                    range(tracks)], means=rng.normal(size=(tracks, steps, modes, 2)),
                    covariances=a @ np.swapaxes(a, -1, -2) + np.eye(2) * 0.01, weights=w / w.sum(),
                    most_likely=np.zeros((tracks, steps, 2)), last_seen=np.full(tracks, 10.0))


def test_each_persons_chance_is_its_mixtures_and_anyones_that_of_the_joint_distribution():
    f = forecast()
    robot = np.array([[0.0, 0.0], [0.3, 0.1], [0.6, 0.2], [0.9, 0.3]])
    risk = f.collision_probability(robot, 0.5)
    p = np.array([[[disc_probability(f.means[a, t, m], f.covariances[a, t, m], robot[t], 0.5)
                    for m in range(3)] for t in range(4)] for a in range(3)])  # [A, F, M]
    np.testing.assert_allclose(risk.per_track, p @ f.weights, atol=1e-12)
    # anyone, against samples of the joint: a mode for the scene, then every person from its Gaussian
    rng = np.random.default_rng(1)
    n = 400_000
    mode = rng.choice(3, size=n, p=f.weights)
    for t in range(4):
        hit = np.zeros(n, bool)
        for a in range(3):
            chol = np.linalg.cholesky(f.covariances[a, t])  # [M, 2, 2]
            x = f.means[a, t, mode] + np.einsum("nij,nj->ni", chol[mode], rng.normal(size=(n, 2)))
            hit |= np.hypot(*(x - robot[t]).T) <= 0.5
        sd = math.sqrt(hit.mean() * (1 - hit.mean()) / n)
        assert abs(risk.anyone[t] - hit.mean()) < 4 * sd + 1e-4, (t, risk.anyone[t], hit.mean())
    assert risk.worst == pytest.approx(risk.anyone.max())
    assert (risk.anyone >= risk.per_track.max(0) - 1e-12).all()


def test_paths_may_stand_still_come_as_candidates_or_at_the_planners_own_times():
    f = forecast(seed=2)
    still = f.collision_probability([0.2, -0.1], 0.4)
    np.testing.assert_array_equal(still.anyone, f.collision_probability(np.tile([0.2, -0.1], (4, 1)), 0.4).anyone)
    paths = np.random.default_rng(0).normal(size=(5, 4, 2))
    many = f.collision_probability(paths, 0.4)
    assert many.per_track.shape == (5, 3, 4) and many.anyone.shape == (5, 4) and many.worst.shape == (5,)
    for i in range(5):
        np.testing.assert_allclose(many.anyone[i], f.collision_probability(paths[i], 0.4).anyone, atol=1e-12)
    # a plan at its own steps, 0.2 s apart, ending before the forecast does: interpolated, NaN after its end
    times = 10.2 + 0.2 * np.arange(7)  # 10.2 .. 11.4
    plan = np.stack([np.linspace(0, 1.2, 7), np.zeros(7)], -1)
    risk = f.collision_probability(plan, 0.4, times=times)
    at_steps = np.array([[0.2, 0.0], [0.6, 0.0], [1.0, 0.0]])  # at 10.4, 10.8, 11.2
    np.testing.assert_allclose(risk.anyone[:3], f.collision_probability(
        np.vstack([at_steps, [[0.0, 0.0]]]), 0.4).anyone[:3], atol=1e-12)
    assert np.isnan(risk.anyone[3]) and np.isnan(risk.per_track[:, 3]).all()
    assert risk.worst == pytest.approx(np.nanmax(risk.anyone))
    assert "4 steps" in repr(risk) and "3 tracks" in repr(risk)


def test_bad_paths_are_refused_with_the_shapes_expected():
    f = forecast()
    with pytest.raises(ValueError, match=r"\[4, 2\]"):
        f.collision_probability(np.zeros((3, 2)), 0.5)
    with pytest.raises(ValueError, match="increasing"):
        f.collision_probability(np.zeros((2, 2)), 0.5, times=[11.0, 10.0])
    with pytest.raises(ValueError, match=r"\[2, 2\]"):
        f.collision_probability(np.zeros((3, 2)), 0.5, times=[10.0, 11.0])
    with pytest.raises(ValueError, match="finite"):
        f.collision_probability([np.inf, 0.0], 0.5)
    with pytest.raises(ValueError, match="radius"):
        f.collision_probability([0.0, 0.0], -1.0)


def test_a_robot_in_a_walkers_way_is_at_risk_and_one_beside_it_is_not():
    predictor = Predictor.from_pretrained("eth_ucy-zara1")
    for k in range(8):  # walking along x at 1 m/s; another person far off
        predictor.update(0.4 * k, {"walker": (0.4 * k, 0.0), "far": (20.0, 20.0)})
    f = predictor.predict()
    ahead = f.collision_probability([4.4, 0.0], 0.5)  # where the walker is 1.6 s from now
    beside = f.collision_probability([4.4, 3.0], 0.5)
    assert isinstance(ahead, CollisionRisk)
    walker = f.track_ids.index("walker")
    assert ahead.per_track[walker].max() > 0.5 and beside.worst < 0.01
    assert np.argmax(ahead.per_track[walker]) in (3, 4)  # 1.6 s ahead: the 4th step, give or take one
    np.testing.assert_array_less(ahead.per_track[f.track_ids.index("far")], 1e-9)


def scene_of_windows(seed: int, B: int = 2, A: int = 4, F: int = 3, M: int = 2):  # noqa: ANN201
    """Random forecasts ``[B, A, F, M]`` of people near each other, and a truth ``[B, A, F, 2]``."""
    g = torch.Generator().manual_seed(seed)
    truth = torch.randn(B, A, F, 2, generator=g, dtype=torch.float64)
    means = truth[:, :, :, None] + 0.3 * torch.randn(B, A, F, M, 2, generator=g, dtype=torch.float64)
    tril = torch.tril(0.3 * torch.randn(B, A, F, M, 2, 2, generator=g, dtype=torch.float64))
    tril.diagonal(dim1=-2, dim2=-1).copy_(0.1 + tril.diagonal(dim1=-2, dim2=-1).abs())
    probs = torch.softmax(torch.randn(B, M, generator=g, dtype=torch.float64), -1)
    return means, tril, probs, truth


def test_the_calibration_of_collisions_takes_each_scored_agent_for_a_robot_on_its_true_path():
    means, tril, probs, truth = scene_of_windows(0)
    mask = torch.ones(truth.shape[:3], dtype=torch.bool)
    mask[:, 3] = False  # agent 3: context, never a robot, always someone else
    got = collision_metrics(means, tril, probs, truth, mask, 0.8)
    pairs, anyone, hits, any_hits = [], [], [], []
    for b in range(2):
        for r in range(3):
            others = [a for a in range(4) if a != r]
            f = Forecast(timestamp=0.0, times=np.arange(1.0, 4.0), track_ids=others,
                         means=means[b, others].numpy(), covariances=(tril @ tril.transpose(-1, -2))[b, others].numpy(),
                         weights=probs[b].numpy(), most_likely=np.zeros((3, 3, 2)), last_seen=np.zeros(3))
            risk = f.collision_probability(truth[b, r].numpy(), 0.8)
            pairs += risk.per_track.ravel().tolist()
            anyone += risk.anyone.tolist()
            near = np.linalg.norm((truth[b, others] - truth[b, r]).numpy(), axis=-1) <= 0.8  # [3, F]
            hits += near.ravel().tolist()
            any_hits += near.any(0).tolist()
    np.testing.assert_allclose(np.sort(got["collision_predicted"].numpy()), np.sort(pairs), atol=1e-12)
    np.testing.assert_allclose(np.sort(got["collision_anyone_predicted"].numpy()), np.sort(anyone), atol=1e-12)
    assert got["collision_observed"].sum() == sum(hits) and got["collision_anyone_observed"].sum() == sum(any_hits)
    np.testing.assert_allclose(got["collision_brier"], (got["collision_predicted"] - got["collision_observed"]) ** 2)
    binned = sum(torch.isfinite(got[f"collision_bin{i}_predicted"]).sum() for i in range(6))
    assert binned == len(pairs) == 2 * 3 * 3 * 3


def test_only_what_is_known_counts_and_a_perfect_forecast_is_perfect():
    means, tril, probs, truth = scene_of_windows(1)
    mask = torch.ones(truth.shape[:3], dtype=torch.bool)
    truth[0, 1, 2] = torch.nan  # agent 1 of window 0 unseen at the last step: not a robot, and not counted there
    mask[0, 1, 2] = False
    got = collision_metrics(means, tril, probs, truth, mask, 0.8)
    # window 0: robots 0, 2, 3 with 3 others at 3 steps, less agent 1's last step for each; window 1: 4 x 3 x 3
    assert len(got["collision_predicted"]) == (3 * 9 - 3) + 4 * 9
    assert len(got["collision_anyone_predicted"]) == 3 * 3 + 4 * 3  # someone else is known at every step
    exact = truth[:, :, :, None].expand_as(means).clone()
    exact[0, 1, 2] = 0.0  # (the prediction of an unseen step: anything)
    tiny = torch.eye(2, dtype=torch.float64).expand_as(tril) * 1e-6
    perfect = collision_metrics(exact, tiny, probs, truth, mask, 0.8)
    np.testing.assert_allclose(perfect["collision_predicted"], perfect["collision_observed"], atol=1e-9)
    np.testing.assert_allclose(perfect["collision_anyone_predicted"], perfect["collision_anyone_observed"], atol=1e-9)


def test_companions_walked_within_reach_at_every_step_both_were_seen():
    """Two people side by side (0.7 m) are companions, however the walk turns and wherever one of them was
    unseen; 1.6 m apart at one step, seen together at the current step only, or one unseen there: strangers."""
    t = np.linspace(0, 1, 8)[:, None]
    robot = np.concatenate([2 * t, np.sin(3 * t)], -1)  # [H, 2]
    side = robot + [0.0, 0.7]
    apart = side.copy()
    apart[3] += [0.0, 0.9]  # 1.6 m once
    gone_before = side.copy()
    gone_before[:5] = np.nan  # seen at the last 3 steps only: still companions
    only_now = side.copy()
    only_now[:-1] = np.nan
    gone_now = side.copy()
    gone_now[-1] = np.nan
    far = robot + 5.0
    people = np.stack([side, apart, gone_before, only_now, gone_now, far])  # [A, H, 2]
    assert companions(people, robot).tolist() == [True, False, True, False, False, False]
    assert companions(people[None].repeat(3, 0), robot[None].repeat(3, 0)).shape == (3, 6)


def test_strangers_and_companions_split_the_pairs_and_anyone_counts_strangers_only():
    """With the history: the pairs' chances split between strangers and companions (every pair in one of
    them, none in both); the chance of any stranger is that of Forecast.collision_probability over the
    strangers alone; without the history, no split."""
    means, tril, probs, truth = scene_of_windows(3)
    B, A, F = truth.shape[:3]
    mask = torch.ones(B, A, F, dtype=torch.bool)
    history = torch.zeros(B, A, 4, 2, dtype=torch.float64)
    history[:, :, :, 0] = 3.0 * torch.arange(A, dtype=torch.float64)[None, :, None]  # 3 m apart: strangers
    history[0, 1] = history[0, 0] + 0.5  # window 0: agents 0 and 1 walked together
    got = collision_metrics(means, tril, probs, truth, mask, 0.8, history)
    s, c = got["collision_strangers_predicted"], got["collision_companions_predicted"]
    assert (torch.isfinite(s) ^ torch.isfinite(c)).all()
    assert int(torch.isfinite(c).sum()) == 2 * F  # robot 0 with agent 1, robot 1 with agent 0
    binned = sum(torch.isfinite(got[f"collision_strangers_bin{i}_predicted"]) for i in range(6))
    assert torch.equal(binned.bool(), torch.isfinite(s)) and int(binned.max()) == 1  # each stranger in one bin
    np.testing.assert_allclose(torch.where(torch.isfinite(s), s, c), got["collision_predicted"], atol=0)
    np.testing.assert_allclose(torch.where(torch.isfinite(s), got["collision_strangers_observed"],
                                           got["collision_companions_observed"]), got["collision_observed"], atol=0)
    cov = (tril @ tril.transpose(-1, -2)).numpy()
    want = []
    for b in range(B):
        for r in range(A):
            others = [a for a in range(A) if a != r and not (b == 0 and {a, r} == {0, 1})]
            f = Forecast(timestamp=0.0, times=np.arange(1.0, F + 1.0), track_ids=others, means=means[b, others].numpy(),
                         covariances=cov[b, others], weights=probs[b].numpy(),
                         most_likely=np.zeros((len(others), F, 2)), last_seen=np.zeros(len(others)))
            want += f.collision_probability(truth[b, r].numpy(), 0.8).anyone.tolist()
    np.testing.assert_allclose(np.sort(got["collision_strangers_anyone_predicted"].numpy()), np.sort(want), atol=1e-12)
    plain = collision_metrics(means, tril, probs, truth, mask, 0.8)
    assert not any("strangers" in k or "companions" in k for k in plain)
    np.testing.assert_allclose(plain["collision_anyone_predicted"], got["collision_anyone_predicted"], atol=0)
