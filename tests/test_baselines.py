import math

import numpy as np
import pytest
import torch

from hstorch import create_model, list_models
from hstorch.data import eth_ucy
from hstorch.data.dataset import SceneBatch, WindowDataset
from hstorch.eval.runner import evaluate
from hstorch.models.baselines import constant_velocity
from hstorch.models.registry import Forecaster


def batch_from(history: torch.Tensor, num_future: int = 3) -> SceneBatch:
    B, A, H, _ = history.shape
    pos = torch.cat([history, torch.full((B, A, num_future, 2), math.nan)], 2)
    return SceneBatch(pos, torch.ones(B, A, dtype=torch.bool), num_hist=H, dt=0.4)


def test_straight_line_is_exact():
    t = torch.arange(5.0)
    hist = torch.stack([t, 2 * t], -1)[None, None]  # [1, 1, 5, 2]
    out = constant_velocity(hist, 3)
    torch.testing.assert_close(out[0, 0], torch.tensor([[5.0, 10.0], [6.0, 12.0], [7.0, 14.0]]))


def test_gaps_single_observation_and_padding():
    hist = torch.full((1, 3, 5, 2), math.nan)
    hist[0, 0, 1] = torch.tensor([0.0, 0.0])
    hist[0, 0, 3] = torch.tensor([2.0, 0.0])  # 1 m/step, last seen one step before the current one
    hist[0, 1, 4] = torch.tensor([5.0, 5.0])  # a single observation: stands still
    out = constant_velocity(hist, 2)
    torch.testing.assert_close(out[0, 0], torch.tensor([[4.0, 0.0], [5.0, 0.0]]))
    torch.testing.assert_close(out[0, 1], torch.tensor([[5.0, 5.0], [5.0, 5.0]]))
    assert torch.isnan(out[0, 2]).all()  # padding agent
    pred = create_model("constant-velocity").forecast(batch_from(hist, 2))
    assert torch.isfinite(pred.means).all() and pred.means.shape == (1, 3, 2, 1, 2)


def test_sampled_is_seeded_and_reduces_to_cv_without_noise():
    t = torch.arange(4.0)
    hist = torch.stack([t, 0 * t], -1)[None, None].expand(2, 3, 4, 2).clone()
    b = batch_from(hist)
    a1 = create_model("constant-velocity-sampled", seed=3).forecast(b).means
    a2 = create_model("constant-velocity-sampled", seed=3).forecast(b).means
    torch.testing.assert_close(a1, a2)
    assert a1.shape == (2, 3, 3, 20, 2) and a1.std(3).sum() > 0
    assert not torch.equal(create_model("constant-velocity-sampled", seed=4).forecast(b).means, a1)
    quiet = create_model("constant-velocity-sampled", num_modes=4, speed_std=0.0, heading_std=0.0)
    cv = create_model("constant-velocity").forecast(b).means
    torch.testing.assert_close(quiet.forecast(b).means, cv.expand(-1, -1, -1, 4, -1))


def test_sampled_draws_are_the_agent_windows_own_whatever_the_batch():
    """An agent-window's modes depend on its own track and the seed, not on what shares its batch: a
    figure of the baseline does not change with --batch-size or bucketing."""
    g = torch.Generator().manual_seed(0)
    hist = torch.randn(3, 5, 4, 2, generator=g).cumsum(2)
    hist[1, 4] = float("nan")  # a padding agent
    hist[2, 0, :2] = float("nan")  # seen from step 2 on
    model = create_model("constant-velocity-sampled")
    whole = model.forecast(batch_from(hist)).means
    again = model.forecast(batch_from(hist)).means  # a second call draws the same, not the next numbers
    torch.testing.assert_close(whole, again)
    alone = model.forecast(batch_from(hist[2:3, :2])).means  # one window, fewer agents
    torch.testing.assert_close(alone, whole[2:3, :2])
    flipped = model.forecast(batch_from(hist.flip(0).flip(1))).means  # batches and agents in reverse
    torch.testing.assert_close(flipped.flip(0).flip(1)[:, 1:], whole[:, 1:])  # (agent 4 of window 1 pads)
    modes = whole[0, 0, -1]  # [M, 2] one agent's 20 modes are 20 different draws
    assert torch.cdist(modes, modes).add(torch.eye(20)).min() > 1e-4


def test_keyed_normals_are_standard_normal_and_independent():
    from scipy import stats

    from hstorch.models.baselines import keyed_normals

    hist = torch.randn(100, 100, 8, 2, generator=torch.Generator().manual_seed(1))
    e = keyed_normals(hist, 20, seed=0)  # [2, B, A, M]
    assert e.shape == (2, 100, 100, 20)
    assert stats.kstest(e.flatten().numpy(), "norm").pvalue > 1e-3
    assert abs(float(np.corrcoef(e[0].flatten(), e[1].flatten())[0, 1])) < 0.01  # 5 sd of 200,000 pairs
    assert abs(float(np.corrcoef(e[0, :, :, 0].flatten(), e[0, :, :, 1].flatten())[0, 1])) < 0.05  # modes: 5 sd
    assert not torch.equal(keyed_normals(hist, 20, seed=-1), e)
    # what "missing" and "zero" are does not hang on bits: a NaN of any sign or payload, -0.0 for 0.0
    h = torch.zeros(1, 2, 3, 2)
    h[0, :, 0] = float("nan")
    other = h.clone()
    other[0, 1, 0] = -other[0, 1, 0]  # -nan
    other[0, 1, 1] = -0.0
    torch.testing.assert_close(keyed_normals(other, 4), keyed_normals(h, 4))


def test_registry():
    assert {"constant-velocity", "constant-velocity-sampled"} <= set(list_models())
    assert isinstance(create_model("constant-velocity"), Forecaster)
    with pytest.raises(ValueError, match="unknown model"):
        create_model("nope")


EXPECTED = {"eth": (364, 1.075, 2.282), "hotel": (1197, 0.319, 0.614), "univ": (24334, 0.524, 1.165),
            "zara1": (2356, 0.427, 0.952), "zara2": (5910, 0.324, 0.724)}


@pytest.mark.parametrize("scene", eth_ucy.SCENES)
def test_constant_velocity_reference_figures(eth_ucy_root, scene):
    ds = WindowDataset(eth_ucy.load_split(eth_ucy_root, scene, "test"), eth_ucy.PROTOCOL)
    r = evaluate(create_model("constant-velocity"), ds, progress=False)
    n, ade, fde = EXPECTED[scene]
    assert r["num_agents_scored"] == n and r["k"] == 1
    assert r["min_ade"] == pytest.approx(ade, abs=1e-3) and r["min_fde"] == pytest.approx(fde, abs=1e-3)
