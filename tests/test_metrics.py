import math

import pandas as pd
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.eval.metrics import MetricAccumulator, compute_metrics, gmm_nll, hdr_level, horizon_steps, top_k_modes
from hstorch.prediction import Prediction


def pred_from(means, logits=None, std=1.0):
    means = torch.as_tensor(means, dtype=torch.float64)  # [B, A, F, M, 2]
    B, A, F, M, _ = means.shape
    tril = (std * torch.eye(2, dtype=torch.float64)).expand(B, A, F, M, 2, 2).clone()
    logits = torch.zeros(B, M, dtype=torch.float64) if logits is None else torch.as_tensor(logits).double()
    return Prediction(means, tril, logits)


def one_agent_case():
    gt = torch.tensor([[[[1.0, 0.0], [2.0, 0.0]]]], dtype=torch.float64)  # [1, 1, 2, 2]
    m0 = [[1.0, 1.0], [2.0, 1.0]]  # errors 1, 1
    m1 = [[1.0, 0.0], [2.0, 3.0]]  # errors 0, 3
    means = torch.tensor([m0, m1], dtype=torch.float64).permute(1, 0, 2)[None, None]  # [1,1,2,2,2]
    return pred_from(means, logits=[[0.0, 1.0]]), gt, torch.ones(1, 1, 2, dtype=torch.bool)


def test_hand_case_min_and_most_likely():
    pred, gt, mask = one_agent_case()
    m = compute_metrics(pred, gt, mask, dt=0.5, horizons_s=(0.5, 1.0))
    assert m["min_ade"].item() == pytest.approx(1.0)  # mode 0
    assert m["min_fde"].item() == pytest.approx(1.0)  # mode 0 at the last step
    assert m["ml_ade"].item() == pytest.approx(1.5)  # mode 1 has the larger weight
    assert m["ml_fde"].item() == pytest.approx(3.0)
    assert m["min_ade@0.5s"].item() == pytest.approx(0.0)  # step 1 only: mode 1 is exact
    assert m["min_fde@0.5s"].item() == pytest.approx(0.0)
    assert m["min_ade@1s"].item() == pytest.approx(1.0)
    assert m["nll"].shape == (1, 1, 2)


def test_joint_picks_one_mode_per_scene():
    gt = torch.zeros(1, 2, 1, 2, dtype=torch.float64)
    # agent 0: mode errors (0, 2); agent 1: mode errors (3, 0) -> marginal 0 and 0; joint: mode 1 (2+0 < 0+3)
    means = torch.tensor([[[[[0.0, 0.0], [2.0, 0.0]]], [[[3.0, 0.0], [0.0, 0.0]]]]], dtype=torch.float64)
    m = compute_metrics(pred_from(means), gt, torch.ones(1, 2, 1, dtype=torch.bool), dt=0.4)
    assert m["min_ade"].tolist() == [[0.0, 0.0]]
    assert m["joint_min_ade"].tolist() == [[2.0, 0.0]]
    assert m["joint_min_fde"].tolist() == [[2.0, 0.0]]


def test_masked_steps_are_ignored_even_when_nan():
    pred, gt, mask = one_agent_case()
    gt[0, 0, 1] = math.nan  # the second step is missing
    mask[0, 0, 1] = False
    m = compute_metrics(pred, gt, mask, dt=0.5, horizons_s=(0.5,))
    assert m["min_ade"].item() == pytest.approx(0.0)  # only step 1: mode 1 exact
    assert math.isnan(m["min_fde"].item())  # no ground truth at the final step -> no FDE
    assert m["min_fde@0.5s"].item() == pytest.approx(0.0)
    assert math.isnan(m["nll"][0, 0, 1].item()) and math.isfinite(m["nll"][0, 0, 0].item())


def test_agent_without_valid_steps_has_no_values_and_accumulator_skips_it():
    pred, gt, mask = one_agent_case()
    pred2 = Prediction(pred.means.expand(1, 2, 2, 2, 2), pred.scale_tril.expand(1, 2, 2, 2, 2, 2), pred.logits)
    gt2 = torch.cat([gt, torch.full_like(gt, math.nan)], 1)
    mask2 = torch.tensor([[[True, True], [False, False]]])
    m = compute_metrics(pred2, gt2, mask2, dt=0.5)
    assert math.isnan(m["min_ade"][0, 1].item())
    acc = MetricAccumulator()
    acc.update(m)
    acc.update(m)
    r = acc.result()
    assert r["min_ade"] == pytest.approx(1.0) and acc.counts["min_ade"] == 2 and acc.counts["nll"] == 4


def test_single_mode_min_equals_most_likely():
    means = torch.randn(3, 4, 5, 1, 2, dtype=torch.float64)
    gt = torch.randn(3, 4, 5, 2, dtype=torch.float64)
    m = compute_metrics(pred_from(means), gt, torch.ones(3, 4, 5, dtype=torch.bool), dt=0.4)
    torch.testing.assert_close(m["min_ade"], m["ml_ade"])
    torch.testing.assert_close(m["min_fde"], m["joint_min_fde"])


def test_ties_take_the_first_mode():
    pred, gt, mask = one_agent_case()
    tied = Prediction(pred.means, pred.scale_tril, torch.zeros(1, 2, dtype=torch.float64))
    assert tied.most_likely_mode().item() == 0
    m = compute_metrics(tied, gt, mask, dt=0.5)
    assert m["ml_ade"].item() == pytest.approx(1.0)
    same = pred_from(pred.means[:, :, :, :1].expand(1, 1, 2, 2, 2))
    assert compute_metrics(same, gt, mask, dt=0.5)["min_ade"].item() == pytest.approx(1.0)


def test_horizons_are_exact():
    assert horizon_steps(4.0, 1 / 3) == 12
    assert horizon_steps(1.0, 1 / 3) == 3
    assert horizon_steps(4.8, 0.4) == 12
    assert horizon_steps(1.2, 0.4) == 3 and horizon_steps(4.8, 0.4) == 12
    assert (int(1.2 / 0.4), int(4.8 / 0.4)) == (2, 11)  # the floating-point trap that rounding avoids
    with pytest.raises(ValueError, match="whole number"):
        horizon_steps(0.5, 0.4)
    with pytest.raises(ValueError, match="exceeds"):
        horizon_steps(5.2, 0.4, num_future=12)


def test_horizon_metric_at_dt_third_uses_step_12():
    F = 12
    gt = torch.zeros(1, 1, F, 2, dtype=torch.float64)
    means = torch.zeros(1, 1, F, 1, 2, dtype=torch.float64)
    means[0, 0, 11, 0, 0] = 5.0  # only step 12 (index 11) is wrong
    m = compute_metrics(pred_from(means), gt, torch.ones(1, 1, F, dtype=torch.bool), dt=1 / 3,
                        horizons_s=(4.0,))
    assert m["min_fde@4s"].item() == pytest.approx(5.0)


def bivariate_normal_logpdf(x, mu, cov):
    dx, dy = x[0] - mu[0], x[1] - mu[1]
    a, b, d = cov[0][0], cov[0][1], cov[1][1]
    det = a * d - b * b
    q = (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    return -0.5 * q - math.log(2 * math.pi) - 0.5 * math.log(det)


def test_nll_matches_hand_written_bivariate_normal_mixture():
    L = torch.tensor([[[1.0, 0.0], [0.5, 2.0]], [[0.3, 0.0], [-0.2, 0.7]]], dtype=torch.float64)  # [M, 2, 2]
    mus = torch.tensor([[0.5, -1.0], [2.0, 1.0]], dtype=torch.float64)
    logits = torch.tensor([[0.3, -0.4]], dtype=torch.float64)
    pred = Prediction(mus[None, None, None], L[None, None, None], logits)
    x = torch.tensor([[[[1.0, 0.5]]]], dtype=torch.float64)
    got = gmm_nll(pred, x, torch.ones(1, 1, 1, dtype=torch.bool)).item()
    w = torch.softmax(logits[0], 0).tolist()
    covs = (L @ L.transpose(-1, -2)).tolist()
    p = sum(wm * math.exp(bivariate_normal_logpdf([1.0, 0.5], mus[m].tolist(), covs[m]))
            for m, wm in enumerate(w))
    assert got == pytest.approx(-math.log(p), rel=1e-9)


def test_top_k_keeps_most_likely_modes():
    pred, gt, mask = one_agent_case()
    top = top_k_modes(pred, 1)
    assert top.num_modes == 1
    torch.testing.assert_close(top.means[..., 0, :], pred.means[..., 1, :])
    m = compute_metrics(pred, gt, mask, dt=0.5, k=1)
    assert m["min_ade"].item() == pytest.approx(1.5)


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 3), st.integers(1, 4), st.integers(1, 6), st.integers(1, 5), st.integers(0, 2**31))
def test_metric_properties(B, A, F, M, seed):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(B, A, F, M, 2, generator=g, dtype=torch.float64)
    gt = torch.randn(B, A, F, 2, generator=g, dtype=torch.float64)
    mask = torch.rand(B, A, F, generator=g) < 0.7
    pred = pred_from(means, logits=torch.randn(B, M, generator=g))
    m = compute_metrics(pred, gt, mask, dt=0.4)
    # min over modes <= joint <= ... and the most likely mode is never better than the best
    ok = ~m["min_ade"].isnan()
    assert (m["min_ade"][ok] <= m["joint_min_ade"][ok] + 1e-12).all()
    assert (m["min_ade"][ok] <= m["ml_ade"][ok] + 1e-12).all()
    # permuting the modes changes nothing
    perm = torch.randperm(M, generator=g)
    m2 = compute_metrics(Prediction(means[:, :, :, perm], pred.scale_tril, pred.logits[:, perm]), gt, mask, 0.4)
    for k in ("min_ade", "min_fde", "ml_ade", "joint_min_ade", "nll"):
        torch.testing.assert_close(m[k], m2[k], equal_nan=True)
    # values under the mask do not matter
    gt_noise = torch.where(mask[..., None], gt, torch.full_like(gt, 1e6))
    m3 = compute_metrics(pred, gt_noise, mask, 0.4)
    for k in ("min_ade", "min_fde", "nll"):
        torch.testing.assert_close(m[k], m3[k], equal_nan=True)
    # adding a mode can only lower minADE
    extra = torch.randn(B, A, F, 1, 2, generator=g, dtype=torch.float64)
    m4 = compute_metrics(pred_from(torch.cat([means, extra], 3)), gt, mask, 0.4)
    assert (m4["min_ade"][ok] <= m["min_ade"][ok] + 1e-12).all()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 80), min_size=1, max_size=200), st.integers(1, 64),
       st.one_of(st.none(), st.integers(1, 600)))
def test_eval_batches_cover_every_window_once_within_the_budget(counts, batch_size, budget):
    import numpy as np

    from hstorch.eval.runner import BucketBatchSampler

    c = np.array(counts)
    batches = BucketBatchSampler(c, batch_size, budget).batches
    flat = [i for b in batches for i in b]
    assert sorted(flat) == list(range(len(c)))  # every window exactly once
    assert list(c[flat]) == sorted(c)  # ascending agent counts
    for b in batches:
        assert 1 <= len(b) <= batch_size
        if budget is not None and len(b) > 1:  # a window bigger than the budget goes alone
            assert len(b) * max(c[b].max(), 1) <= budget


def random_mixture(B, A, F, M, seed):
    g = torch.Generator().manual_seed(seed)
    means = 3 * torch.randn(B, A, F, M, 2, generator=g)
    L = torch.randn(B, A, F, M, 2, 2, generator=g) * 0.5
    tril = torch.linalg.cholesky(L @ L.transpose(-1, -2) + 0.05 * torch.eye(2))
    return Prediction(means, tril, torch.randn(B, M, generator=g))


@settings(deadline=None, max_examples=10)
@given(st.integers(1, 4), st.integers(0, 10_000))
def test_truth_drawn_from_the_mixture_lands_in_each_region_as_often_as_its_mass(M, seed):
    """Truths drawn from the predicted mixture itself: the P% highest-density region holds about P% of them
    (3,000 draws: within 5 binomial standard errors and the level's own sampling error)."""
    pred = random_mixture(1, 3000, 1, M, seed)
    # one mode per agent (Prediction.sample draws one per scene): independent truths
    modes = torch.multinomial(pred.probs[0], 3000, replacement=True, generator=torch.Generator().manual_seed(seed + 2))
    eps = torch.randn(3000, 2, 1, generator=torch.Generator().manual_seed(seed + 3))
    a = torch.arange(3000)
    gt = (pred.means[0, a, 0, modes] + (pred.scale_tril[0, a, 0, modes] @ eps).squeeze(-1))[None, :, None]
    m = compute_metrics(pred, gt, torch.ones(1, 3000, 1, dtype=torch.bool), dt=0.4, coverage=(0.2, 0.5, 0.9))
    for p in (0.2, 0.5, 0.9):
        got = m[f"coverage_{round(100 * p)}"].mean().item()
        assert abs(got - p) < 5 * math.sqrt(p * (1 - p) / 3000) + 0.02, (p, got)


def test_hdr_level_of_one_gaussian_is_its_chi_square_cdf():
    """One mode: the region through a point at Mahalanobis distance d holds 1 - exp(-d^2 / 2)."""
    d = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0, 3.0])
    std = torch.tensor([[1.0, 0.0], [0.6, 0.5]])  # a correlated Gaussian: x = mean + L z
    z = torch.stack([torch.zeros_like(d), d], -1)  # points at distance d along one whitened axis
    means = torch.zeros(1, len(d), 1, 1, 2)
    pred = Prediction(means, std.expand(1, len(d), 1, 1, 2, 2).clone(), torch.zeros(1, 1))
    gt = (std @ z[..., None]).squeeze(-1)[None, :, None]  # [1, A, 1, 2]
    level = hdr_level(pred, gt, torch.ones(1, len(d), 1, dtype=torch.bool), num_samples=20_000)[0, :, 0]
    assert torch.allclose(level, 1 - torch.exp(-d ** 2 / 2), atol=0.015)


def test_hdr_level_ignores_masked_steps_and_their_values():
    pred = random_mixture(2, 3, 4, 3, seed=0)
    gt = torch.randn(2, 3, 4, 2)
    mask = torch.rand(2, 3, 4, generator=torch.Generator().manual_seed(1)) < 0.6
    level = hdr_level(pred, gt, mask)
    assert level[~mask].isnan().all() and level[mask].isfinite().all()
    assert ((level[mask] >= 0) & (level[mask] <= 1)).all()
    gt2 = torch.where(mask[..., None], gt, torch.full_like(gt, math.nan))
    means2 = torch.where(mask[..., None, None], pred.means, torch.full_like(pred.means, 1e6))
    again = hdr_level(Prediction(means2, pred.scale_tril, pred.logits), gt2, mask)
    assert torch.equal(level[mask], again[mask])  # seeded, and blind to what lies under the mask
    with pytest.raises(ValueError, match="coverage levels"):
        compute_metrics(pred, gt, mask, dt=0.4, coverage=(1.5,))


def test_hdr_level_ranks_by_density_not_by_distance_to_a_mode():
    """Two modes of equal weight, a narrow one (sd 0.1) and a wide one (sd 1) far apart: the wide mode's
    centre is less dense than nearly all of the narrow mode's mass, so the region through it holds about
    half the mixture (the narrow mode's part within 3 sd: 0.5 x 0.989); the narrow centre's holds none."""
    means = torch.tensor([[0.0, 0.0], [10.0, 0.0]]).expand(1, 2, 1, 2, 2).clone()
    tril = torch.stack([0.1 * torch.eye(2), torch.eye(2)]).expand(1, 2, 1, 2, 2, 2).clone()
    pred = Prediction(means, tril, torch.zeros(1, 2))
    gt = torch.tensor([[10.0, 0.0], [0.0, 0.0]])[None, :, None]  # agent 0 at the wide centre, 1 at the narrow
    level = hdr_level(pred, gt, torch.ones(1, 2, 1, dtype=torch.bool), num_samples=20_000)[0, :, 0]
    assert level[0].item() == pytest.approx(0.5 * (1 - math.exp(-math.log(100))), abs=0.015)
    assert level[1].item() < 0.01


class _LastSeen:
    """A forecaster of one's own: everyone stays where last seen, so padding agents (all NaN) get NaN."""

    num_modes = 1

    def __init__(self, modes: int = 1, nan_scored: bool = False) -> None:
        self.modes, self.nan_scored = modes, nan_scored

    def forecast(self, batch):
        last = batch.history()[:, :, -1]  # [B, A, 2] NaN for padding
        B, A = last.shape[:2]
        means = last[:, :, None, None].expand(B, A, batch.num_future, self.modes, 2).clone()
        if self.nan_scored:
            b, a = (int(i) for i in torch.nonzero(batch.score_mask)[0])
            means[b, a, 3] = float("nan")
        tril = 0.5 * torch.eye(2).expand(B, A, batch.num_future, self.modes, 2, 2)
        return Prediction(means, tril, torch.zeros(B, self.modes))


def test_evaluate_takes_a_forecaster_that_predicts_nan_for_agents_it_does_not_score():
    """A model that copies its NaN history for padding agents failed inside torch.distributions; its
    padding agents are never scored, so it is scored as any other, and NaN for a scored agent is named."""
    import numpy as np

    from hstorch.data.dataset import WindowDataset
    from hstorch.data.schema import Recording
    from hstorch.data.windows import WindowSpec
    from hstorch.eval.runner import evaluate

    rows = [(0.4 * f, a, 0.5 * f * (a == 0), 1.0 * a) for f in range(25) for a in range(2)]  # walks, stands
    rows += [(0.4 * f, 2, 3.0, 0.5 * f) for f in range(10)]  # a third who leaves at frame 10: context only
    df = pd.DataFrame(rows, columns=["timestamp", "agent_id", "x", "y"])
    df["frame"] = np.rint(df["timestamp"] / 0.4).astype(int)
    ds = WindowDataset([Recording(df, dt=0.4)], WindowSpec(num_hist=8, num_future=12))
    assert len(ds) == 6  # windows 3 to 5: the third person is in the history but not at its last step
    res = evaluate(_LastSeen(), ds, batch_size=4, progress=False)
    assert res["num_agents_scored"] == 12 and math.isfinite(res["nll"])
    assert res["min_ade"] == pytest.approx(np.mean([0.5 * np.mean(np.arange(1, 13)), 0.0]), rel=1e-5)
    with pytest.raises(ValueError, match=r"non-finite means or Cholesky factors for 1 scored agent\(s\)"):
        evaluate(_LastSeen(nan_scored=True), ds, progress=False)
    with pytest.raises(ValueError, match="predicted 3 modes, and its num_modes says 1"):
        evaluate(_LastSeen(modes=3), ds, progress=False)
