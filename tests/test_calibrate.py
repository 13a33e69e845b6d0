import json
from pathlib import Path

import pandas as pd
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from hstorch.cli import main
from hstorch.data.dataset import WindowDataset
from hstorch.data.schema import Recording
from hstorch.data.windows import WindowSpec
from hstorch.eval.calibrate import (
    DEFAULT_GRID,
    choose_spread,
    cov_scan,
    cov_step_scan,
    median_ratio,
    per_step_scales,
    shared_ratio,
    spread_scan,
    widen_scan,
)
from hstorch.eval.runner import evaluate
from hstorch.models.hst import HumanSceneTransformer
from hstorch.models.hst.config import PRESETS, cov_level
from hstorch.train.checkpoint import (
    held_out_scene,
    load_model,
    read_model_config,
    recorded_dt,
    save_model_file,
    write_with_config,
)

TINY = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity")


def recording(seed=0, agents=4, frames=40) -> Recording:
    """Walkers that curve: the constant-velocity anchor is off, so the spread matters."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for a in range(agents):
        p, v = torch.rand(2, generator=g) * 6, torch.randn(2, generator=g) * 0.4
        turn = float(torch.randn(1, generator=g)) * 0.1
        for t in range(frames):
            c, s = torch.cos(torch.tensor(turn)), torch.sin(torch.tensor(turn))
            v = torch.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])
            p = p + v
            rows.append({"timestamp": t * 0.4, "frame": t, "agent_id": a, "x": float(p[0]), "y": float(p[1])})
    return Recording(pd.DataFrame(rows).sort_values(["frame", "agent_id"], ignore_index=True), dt=0.4,
                     name=f"curves{seed}")


def dataset(seed=0) -> WindowDataset:
    return WindowDataset([recording(seed)], WindowSpec(8, 12, stride=2, score="future"))


def test_spread_scan_entry_at_the_models_spread_is_its_plain_prediction():
    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY.replace(mode_spread=1.3)).eval()
    ds = dataset()
    scan = spread_scan(m, ds, [0.5, 1.3, 2.0], progress=False)
    plain = evaluate(m, ds, progress=False)
    assert scan[1.3]["min_ade"] == pytest.approx(plain["min_ade"], rel=1e-5)
    assert scan[1.3]["min_fde"] == pytest.approx(plain["min_fde"], rel=1e-5)
    assert scan[1.3]["num_agents_scored"] == plain["num_agents_scored"] > 0
    assert len({round(r["min_ade"], 6) for r in scan.values()}) == 3  # the spread changes the score


def test_spread_scan_finds_the_spread_that_undoes_a_known_overshoot():
    """A model whose head is silenced except for one mode that predicts exactly 3x the true deviation from
    constant velocity is best at spread 1/3."""
    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY).eval()
    ds = dataset()

    class Overshoot(torch.nn.Module):  # the head: the truth's deviation from the anchor, times 3
        def forward(self, x):
            B, A, F, M, _ = x.shape
            return torch.zeros(B, A, F, M, 2), torch.eye(2).expand(B, A, F, M, 2, 2) * 0.1

    m.head = Overshoot()
    truth: dict = {}

    def forward_hook(module, args, out):
        mean, tril = out
        return mean + truth["dev"][:, :, :, None] * 3, tril

    m.head.register_forward_hook(forward_hook)
    orig = m.forecast

    def forecast(batch):
        truth["dev"] = torch.nan_to_num(batch.future() - m.anchor(batch))
        return orig(batch)

    m.forecast = forecast
    scan = spread_scan(m, ds, [0.25, 1 / 3, 0.5, 1.0], progress=False)
    assert min(scan, key=lambda s: scan[s]["min_ade"]) == pytest.approx(1 / 3)
    assert scan[1 / 3]["min_ade"] < 1e-4 < scan[1.0]["min_ade"]


@pytest.mark.parametrize(("true_best", "passes"), [(2.3, 3), (0.2, 2), (1.0, 1), (6.0, 6)])
def test_widen_scan_goes_past_an_edge_until_the_best_is_inside(true_best, passes):
    """The default range, 0.5 to 1.5, widened while its best is at an edge: a best of 2.3 or 0.2 is found
    (to the grid's 0.05), one inside the range leaves it as it was, and the range stops at ``most``."""
    calls: list[list[float]] = []

    def scan_fn(grid):
        calls.append(list(grid))
        return {float(s): {"min_ade": (s - true_best) ** 2} for s in grid}

    scan, widened = widen_scan(scan_fn, DEFAULT_GRID)
    best = min(scan, key=lambda s: scan[s]["min_ade"])
    assert list(scan) == sorted(scan) and set(DEFAULT_GRID) <= set(scan)
    if true_best <= 4.0:
        assert best == pytest.approx(true_best, abs=0.026) and min(scan) < best < max(scan)
    else:
        assert best == max(scan) == pytest.approx(4.0)
    assert widened == (true_best != 1.0) and len(calls) == passes  # ten more spreads a pass
    assert all(len(c) <= 10 for c in calls[1:])


def test_cli_calibrate_widens_the_default_range(tmp_path, capsys):
    """A model whose every mode overshoots the constant-velocity anchor's deviation needs a spread under
    0.5: the default scan goes below its range and says so."""
    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY).eval()
    with torch.no_grad():
        m.head.proj.weight.mul_(40)
    src = tmp_path / "m.safetensors"
    save_model_file(m, src)
    rec = tmp_path / "val.parquet"
    recording(1).to_parquet(rec)
    js = tmp_path / "scan.json"
    assert main(["calibrate", "--checkpoint", str(src), "--dataset", "table", "--files", str(rec),
                 "--output-json", str(js)]) == 0
    text = capsys.readouterr().out
    scan = json.loads(js.read_text())
    assert "was at the range's edge" in text and min(map(float, scan["scan"])) < 0.5
    assert scan["chosen"] < 0.5
    # without --write nothing is saved, and the last line says so and how to keep the choice
    last = text.strip().splitlines()[-1]
    assert last.startswith(f"chosen: mode_spread {scan['chosen']:g}, cov_scale {scan['cov_chosen']:g}")
    assert "--write FILE" in last and sorted(tmp_path.glob("*.safetensors")) == [src]


def test_choose_spread_keeps_the_models_own_within_tolerance():
    scan = {s: {"min_ade": a} for s, a in [(0.8, 0.2005), (1.0, 0.2010), (1.2, 0.2030)]}
    assert choose_spread(scan, keep=1.0, tolerance=1e-3) == 1.0
    assert choose_spread(scan, keep=1.0, tolerance=1e-4) == 0.8
    assert choose_spread(scan, keep=1.2, tolerance=1e-3) == 0.8


@given(st.dictionaries(st.sampled_from("abcde"), st.floats(0.5, 2.0), min_size=2, max_size=5),
       st.floats(0.0, 0.05))
def test_shared_ratio_minimises_the_mean_of_the_other_curves(bests, tolerance):
    """Parabolas of known least: the factor is the grid point of least mean over every curve but the
    excluded one (1 within the tolerance), on the grid points all of them share."""
    grid = [round(0.5 + 0.05 * i, 2) for i in range(31)]
    curves = {k: {r: (r - b) ** 2 for r in grid[i % 3:]} for i, (k, b) in enumerate(bests.items())}
    exclude = sorted(bests)[0]
    r, mean = shared_ratio(curves, exclude=exclude, tolerance=tolerance)
    shared = [x for x in grid if all(x in c for k, c in curves.items() if k != exclude)]
    assert sorted(mean) == shared
    target = sum(b for k, b in bests.items() if k != exclude) / (len(bests) - 1)  # a mean of parabolas
    best = min(shared, key=lambda x: (x - target) ** 2)
    assert mean[best] == pytest.approx(min(mean.values()), abs=1e-12)
    if mean[1.0] - mean[best] > tolerance + 1e-12:
        assert mean[r] == pytest.approx(mean[best], abs=1e-12)  # the least (either of two on a tie)
    elif mean[1.0] - mean[best] < tolerance - 1e-12:
        assert r == 1.0


def test_median_ratio_follows_the_middle_curves_not_an_outlier():
    """Best factors 1.1, 1.1, 1.2 and an outlier 2.0: the median (1.15) wins, not the mean (1.35); the excluded
    curve takes no part; a gain under min_gain keeps 1."""
    grid = [round(0.8 + 0.05 * i, 2) for i in range(30)]

    def parabola(best, depth):
        return {r: 0.2 * (1 + depth * (r - best) ** 2) for r in grid}
    curves = {"a": parabola(1.1, 1.0), "b": parabola(1.1, 1.0), "c": parabola(1.2, 1.0), "d": parabola(2.0, 1.0),
              "e": parabola(0.8, 50.0)}
    r, mean = median_ratio(curves, exclude="e")
    assert r == pytest.approx(1.15) and mean[1.0] == pytest.approx(1.0)
    assert mean[r] == pytest.approx(sum(c[r] / c[1.0] for k, c in curves.items() if k != "e") / 4)
    r_a, mean_a = median_ratio(curves, exclude="a")  # "e" in: the median stays 1.15, but "e" loses so much there
    assert r_a == 1.0 and mean_a[1.15] > 1.0  # that the four get worse on average: 1 is kept
    assert median_ratio(curves, exclude="e", min_gain=0.5)[0] == 1.0
    flat = {k: {x: 0.2 for x in grid} for k in "ab"}
    assert median_ratio(flat)[0] == 1.0


def test_shared_ratio_refuses_curves_without_the_plain_scale():
    with pytest.raises(ValueError, match="factor 1"):
        shared_ratio({"a": {0.9: 1.0, 1.1: 0.5}, "b": {0.9: 1.0, 1.0: 0.2, 1.1: 0.5}})
    with pytest.raises(ValueError, match="no curve"):
        shared_ratio({"a": {1.0: 0.0}}, exclude="a")


def test_cov_scan_entry_at_the_models_scale_is_its_plain_nll():
    """The scale the model has gives evaluate's NLL; at another spread, the NLL of the model built with it."""
    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY.replace(cov_scale=1.2)).eval()
    ds = dataset()
    scan = cov_scan(m, ds, [0.5, 1.2, 2.0], progress=False)
    assert scan[1.2]["nll"] == pytest.approx(evaluate(m, ds, progress=False)["nll"], rel=1e-5)
    assert len({round(r["nll"], 6) for r in scan.values()}) == 3  # the scale changes the NLL
    wide = HumanSceneTransformer(TINY.replace(cov_scale=1.2, mode_spread=1.4)).eval()
    wide.load_state_dict(m.state_dict())
    at_spread = cov_scan(m, ds, [1.2], spread=1.4, progress=False)[1.2]["nll"]
    assert at_spread == pytest.approx(evaluate(wide, ds, progress=False)["nll"], rel=1e-5)
    assert at_spread != pytest.approx(scan[1.2]["nll"], rel=1e-3)


def missing_by(offset: torch.Tensor) -> HumanSceneTransformer:
    """A model whose every mode misses the truth by ``offset`` (broadcast to ``[B, A, F, M, 2]``) with a
    Cholesky factor of 0.1 m (its head replaced by one that reads the truth)."""
    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY).eval()

    class Exact(torch.nn.Module):  # the head: silent, sigma 0.1 (its output is replaced below)
        def forward(self, x):
            B, A, F, M, _ = x.shape
            return torch.zeros(B, A, F, M, 2), torch.eye(2).expand(B, A, F, M, 2, 2) * 0.1

    m.head = Exact()
    truth: dict = {}
    m.head.register_forward_hook(lambda module, args, out: (out[0] + truth["dev"][:, :, :, None] + offset, out[1]))
    orig = m.forecast

    def forecast(batch):
        truth["dev"] = torch.nan_to_num(batch.future() - m.anchor(batch))
        return orig(batch)

    m.forecast = forecast
    return m


def test_cov_scan_finds_the_scale_of_a_known_error():
    """Every mode misses the truth by exactly 0.3 m along x with sigma 0.1: a 2-D Gaussian's NLL,
    log(2 pi s^2) + e^2 / (2 s^2), is least at s = e / sqrt(2), so at scale 0.3 / (0.1 sqrt(2))."""
    m, ds = missing_by(torch.tensor([0.3, 0.0])), dataset()
    best = 0.3 / (0.1 * 2 ** 0.5)
    scan = cov_scan(m, ds, [1.0, 2.0, best, 2.5], progress=False)
    assert min(scan, key=lambda s: scan[s]["nll"]) == pytest.approx(best)
    expected = torch.log(torch.tensor(2 * torch.pi * (0.1 * best) ** 2)) + 0.09 / (2 * (0.1 * best) ** 2)
    assert scan[best]["nll"] == pytest.approx(float(expected), abs=1e-4)
    assert choose_spread(scan, keep=1.0, tolerance=1e-2, key="nll") == pytest.approx(best)
    with pytest.raises(ValueError, match="positive"):
        cov_scan(m, ds, [0.0, 1.0])


def test_cov_step_scan_finds_each_steps_scale_of_a_known_error():
    """Every mode misses the truth along x by e_f at step f, sigma 0.1: each step's NLL is least at scale
    e_f / (0.1 sqrt(2)), which per_step_scales gives back at the level of least NLL, and the ratios of those
    at any other level; at factor 1 over all steps the scan is cov_scan's at the model's own scale."""
    import numpy as np

    from hstorch.eval.online import SCALES

    k = [12 + 2 * f for f in range(12)]  # each step's best factor, on the grid: 0.5 .. 3.2
    miss = torch.tensor([SCALES[i] * 0.1 * 2 ** 0.5 for i in k])  # [F]
    m, ds = missing_by(torch.stack([miss, torch.zeros(12)], -1)[:, None]), dataset()  # off by [F, 1, 2]
    sums, counts = cov_step_scan(m, ds, SCALES, progress=False)
    at_one = cov_scan(m, ds, [1.0], progress=False)[1.0]
    assert sums.shape == (12, len(SCALES)) and (counts > 0).all() and counts.sum() == at_one["num_steps_scored"]
    assert sums.argmax(1).tolist() == k
    one = SCALES.index(1.0)
    assert -sums[:, one].sum() / counts.sum() == pytest.approx(at_one["nll"], rel=1e-5)
    c = int(sums.sum(0).argmax())
    best, b, cc = per_step_scales(sums, (1.0,) * 12, SCALES[c])
    assert best == pytest.approx([SCALES[i] for i in k]) and b.tolist() == k and int(cc) == c
    kept, _, _ = per_step_scales(sums, (1.0,) * 12, 1.0)  # the model's own level: the ratios only
    assert np.asarray(kept) == pytest.approx(np.asarray(best) / SCALES[c])
    few = counts.copy()
    few[-3:] = [19, 0, 0]  # the last steps of a short log: too few positions to go by, the factor for all
    short = np.where(few[:, None] > 0, sums, 0.0)
    sparse, b_few, c_few = per_step_scales(short, (1.0,) * 12, 1.0, counts=few)
    assert int(c_few) == int(short.sum(0).argmax()) and b_few.tolist() == k[:-3] + [int(c_few)] * 3
    assert sparse[-3:] == pytest.approx([1.0] * 3) and sparse[0] == pytest.approx(SCALES[k[0]] / SCALES[int(c_few)])
    with pytest.raises(ValueError, match="positive"):
        cov_step_scan(m, ds, [0.0, 1.0])


def test_held_out_check_scores_each_halfs_ratios_on_the_other():
    """recording_halves splits by recording (even, odd), through a Subset too; held_out_step_gain fits b and c
    on one half and scores them on the other: on halves that want the same per-step factors the gain is the
    per-step gain, on halves that want opposite ones it is negative."""
    import numpy as np
    from torch.utils.data import Subset

    from hstorch.eval.calibrate import held_out_step_gain, recording_halves

    ds = WindowDataset([recording(s) for s in range(3)], WindowSpec(8, 12, stride=2, score="future"))
    a, b = recording_halves(ds)
    assert a.indices == [*ds.windows_of(0), *ds.windows_of(2)] and b.indices == list(ds.windows_of(1))
    sub_a, sub_b = recording_halves(Subset(ds, list(range(0, len(ds), 2))))
    assert sub_a.indices == [i for i in range(0, len(ds), 2) if i not in ds.windows_of(1)]
    assert recording_halves(WindowDataset([recording(0)], WindowSpec(8, 12))) is None
    factors = (0.5, 1.0, 2.0)
    want = np.array([[0.0, -1.0, -3.0], [-3.0, -1.0, 0.0]])  # step 1 wants 0.5, step 2 wants 2; together 1
    counts = np.array([100, 100])
    same = held_out_step_gain([(want, counts), (want, counts)], factors)
    assert same == pytest.approx((1.0 + 1.0) * 2 / 400)  # each way: 0 - (-1) at both steps, over 200 positions
    opposite = held_out_step_gain([(want, counts), (want[:, ::-1].copy(), counts)], factors)
    assert opposite == pytest.approx(2 * (-3.0 - 3.0 - (-1.0 - 1.0)) / 400)  # each way: b scores -6, c -2
    assert held_out_step_gain([(want, np.array([5, 5])), (want, counts)], factors) == pytest.approx(
        (0.0 + 2.0) / 210)  # too few positions on the first half: its factor for all steps, no gain that way


def test_pooled_parts_weigh_the_same_and_each_is_scored_on_the_others_fit():
    """pool_steps adds the parts' sums each over its own positions (a part with ten times the positions does
    not outvote the others); held_out_part_gains fits b and c on all parts but one and scores the one left
    out: a part that wants what the others want gains, one that wants the opposite loses."""
    import numpy as np

    from hstorch.eval.calibrate import held_out_part_gains, pool_steps

    factors = (0.5, 1.0, 2.0)
    want = np.array([[0.0, -1.0, -3.0], [-3.0, -1.0, 0.0]])  # step 1 wants 0.5, step 2 wants 2; together 1
    other = want[:, ::-1].copy()  # step 1 wants 2, step 2 wants 0.5
    counts = np.array([50, 50])
    sums, n = pool_steps([(want * 10, counts * 10), (other, counts)])  # ten times the positions, the same weight
    assert n.tolist() == [550, 550] and sums == pytest.approx(want / 100 + other / 100)
    with pytest.raises(ValueError, match="nothing"):
        pool_steps([])
    flat = np.zeros((2, 3))  # no factor better than another
    gains = held_out_part_gains({"a": (want, counts), "b": (want, counts), "flat": (flat, counts)}, factors)
    assert gains["a"] == pytest.approx(2.0 / 100)  # fitted on b (and flat): 0 - (-1) at both steps
    assert gains["flat"] == 0.0
    gains = held_out_part_gains({"a": (want, counts), "b": (want, counts), "c": (other * 2, counts * 2)}, factors)
    assert gains["c"] == pytest.approx(2 * (-3.0 - 3.0 - (-1.0 - 1.0)) / 200)  # fitted on a and b: the opposite
    assert gains["a"] == 0.0  # fitted on b and c, which weigh the same and cancel: 1 at every step
    with pytest.raises(ValueError, match="two parts"):
        held_out_part_gains({"a": (want, counts)}, factors)


def test_cov_scan_of_a_model_with_a_scale_per_step_keeps_its_ratios():
    """Levels for a per-step model: at its own (the geometric mean of its scales) the plain NLL, and level L
    is the model with its scales times L over that mean."""
    import math

    torch.manual_seed(0)
    steps = tuple(0.6 + 0.08 * f for f in range(12))
    m = HumanSceneTransformer(TINY.replace(cov_scale=steps)).eval()
    ds = dataset()
    own = math.exp(sum(map(math.log, steps)) / 12)
    scan = cov_scan(m, ds, [own, 1.5], progress=False)
    assert scan[own]["nll"] == pytest.approx(evaluate(m, ds, progress=False)["nll"], rel=1e-5)
    wider = HumanSceneTransformer(TINY.replace(cov_scale=tuple(s * 1.5 / own for s in steps))).eval()
    wider.load_state_dict(m.state_dict())
    assert scan[1.5]["nll"] == pytest.approx(evaluate(wider, ds, progress=False)["nll"], rel=1e-5)


def test_spread_scan_refuses_what_it_cannot_scale():
    with pytest.raises(ValueError, match="anchor='origin'"):
        spread_scan(HumanSceneTransformer(TINY.replace(anchor="origin")), dataset(), [1.0])
    with pytest.raises(ValueError, match="positive"):
        spread_scan(HumanSceneTransformer(TINY), dataset(), [0.0, 1.0])


def test_write_with_config_keeps_weights_and_metadata(tmp_path):
    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY).eval()
    src = tmp_path / "m.safetensors"
    save_model_file(m, src, extra={"step": 7})
    dest = write_with_config(src, tmp_path / "out" / "m.safetensors", m.cfg.replace(mode_spread=0.8))
    assert read_model_config(dest).mode_spread == 0.8 and read_model_config(src).mode_spread == 1.0
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(dest), framework="pt") as f:
        assert json.loads(f.metadata()["hstorch_info"]) == {"step": 7}
    a, b = load_file(str(src)), load_file(str(dest))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(RuntimeError):  # a config that does not fit the weights
        write_with_config(src, tmp_path / "bad.safetensors", m.cfg.replace(hidden=64, ff=64))
    assert not (tmp_path / "bad.safetensors").exists()


def test_cli_calibrate_on_recordings_writes_the_chosen_spread(tmp_path, capsys):
    torch.manual_seed(0)
    src = tmp_path / "m.safetensors"
    save_model_file(HumanSceneTransformer(TINY).eval(), src)
    rec = tmp_path / "val.parquet"
    recording(1).to_parquet(rec)
    out, js = tmp_path / "cal.safetensors", tmp_path / "scan.json"
    assert main(["calibrate", "--checkpoint", str(src), "--dataset", "table", "--files", str(rec),
                 "--grid", "0.5", "2.0", "--cov-grid", "0.25", "4.0", "--cov-tolerance", "0",
                 "--write", str(out), "--output-json", str(js)]) == 0
    text = capsys.readouterr().out
    scan = json.loads(js.read_text())
    assert set(scan["scan"]) == {"0.5", "1.0", "2.0"} and "<- chosen" in text
    assert "Nothing was written" not in text and f"wrote {out}" in text
    best = min(scan["scan"], key=lambda s: scan["scan"][s]["min_ade"])
    assert scan["chosen"] == float(best) == read_model_config(out).mode_spread
    # the covariance scale: by the NLL, at the chosen spread
    assert set(scan["cov_scan"]) == {"0.25", "1.0", "4.0"} and scan["cov_own"] == 1.0
    cbest = min(scan["cov_scan"], key=lambda s: scan["cov_scan"][s]["nll"])
    assert scan["cov_chosen"] == float(cbest) == read_model_config(out).cov_scale
    ds = WindowDataset([recording(1)], WindowSpec(8, 12, stride=1, score="future"))  # the CLI's windows
    direct = cov_scan(load_model(src), ds, [float(cbest)], spread=float(best), progress=False)
    assert scan["cov_scan"][cbest]["nll"] == pytest.approx(direct[float(cbest)]["nll"], rel=1e-6)
    assert recorded_dt(out) is None  # a bare model file records no dt; one from a run does (below)


def test_cli_calibrate_per_step_writes_a_scale_per_future_step(tmp_path, capsys):
    """--cov-per-step: twelve scales written, the JSON's NLL after is the written model's plain NLL and
    the NLL before the input's; --cov-keep-level takes the model's own level; without --cov-per-step a
    per-step model keeps its ratios; --cov-keep-level alone is refused."""
    import numpy as np

    from hstorch.eval.calibrate import per_step_scales
    from hstorch.eval.online import SCALES

    torch.manual_seed(0)
    src = tmp_path / "m.safetensors"
    save_model_file(HumanSceneTransformer(TINY.replace(cov_scale=0.9)).eval(), src)
    rec = tmp_path / "val.parquet"
    recording(1).to_parquet(rec)
    ds = WindowDataset([recording(1)], WindowSpec(8, 12, stride=1, score="future"))  # the CLI's windows
    out, js = tmp_path / "cal.safetensors", tmp_path / "scan.json"
    assert main(["calibrate", "--checkpoint", str(src), "--files", str(rec), "--grid", "1.0", "--cov-per-step",
                 "--cov-keep-level", "--write", str(out), "--output-json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "covariance level kept: 0.9" in text and "per step" in text and "one recording" in text
    scan = json.loads(js.read_text())
    assert scan["cov_steps"]["held_out_gain"] is None
    written = read_model_config(out).cov_scale
    assert isinstance(written, tuple) and len(written) == 12 and list(written) == scan["cov_steps"]["scales"]
    sums, _ = cov_step_scan(load_model(src), ds, SCALES, progress=False)
    assert written == pytest.approx(per_step_scales(sums, (0.9,) * 12, 0.9)[0])  # the model's level, new ratios
    assert scan["cov_steps"]["nll_all"] == pytest.approx(evaluate(load_model(out), ds, progress=False)["nll"],
                                                         rel=1e-5)
    assert scan["cov_steps"]["nll_all_own"] == pytest.approx(evaluate(load_model(src), ds, progress=False)["nll"],
                                                             rel=1e-5)
    # calibrated again without --cov-per-step: a level for the per-step model, its ratios kept
    far = write_with_config(out, tmp_path / "far.safetensors",
                            read_model_config(out).replace(cov_scale=tuple(5 * s for s in written)))
    again, js2 = tmp_path / "again.safetensors", tmp_path / "again.json"
    assert main(["calibrate", "--checkpoint", str(far), "--files", str(rec), "--grid", "1.0",
                 "--cov-tolerance", "0", "--write", str(again), "--output-json", str(js2)]) == 0
    level = json.loads(js2.read_text())["cov_chosen"]
    assert level != pytest.approx(5 * np.exp(np.log(written).mean())) and "level" in capsys.readouterr().out
    ratios = np.asarray(read_model_config(again).cov_scale) / np.asarray(written)
    assert ratios == pytest.approx(np.full(12, ratios[0])) and np.exp(np.log(read_model_config(again).cov_scale)
                                                                      .mean()) == pytest.approx(level)
    with pytest.raises(SystemExit, match="needs --cov-per-step"):
        main(["calibrate", "--checkpoint", str(src), "--files", str(rec), "--cov-keep-level"])


def test_cli_calibrate_of_a_model_without_an_anchor_scans_the_covariances_only(tmp_path, capsys):
    """anchor='origin' (the presets' default): no spread to choose, the covariance scale is still
    chosen and written; --grid is refused; recordings with no window are refused by name."""
    torch.manual_seed(0)
    src = tmp_path / "m.safetensors"
    save_model_file(HumanSceneTransformer(TINY.replace(anchor="origin")).eval(), src)
    rec, short = tmp_path / "val.parquet", tmp_path / "short.parquet"
    recording(1).to_parquet(rec)
    recording(2, frames=12).to_parquet(short)
    out, js = tmp_path / "cal.safetensors", tmp_path / "scan.json"
    assert main(["calibrate", "--checkpoint", str(src), "--files", str(rec), "--cov-grid", "0.25", "4.0",
                 "--cov-tolerance", "0", "--write", str(out), "--output-json", str(js)]) == 0
    assert "no mode spread to choose (it stays 1)" in capsys.readouterr().out
    scan = json.loads(js.read_text())
    assert scan["scan"] == {} and scan["chosen"] == 1.0 == read_model_config(out).mode_spread
    cbest = min(scan["cov_scan"], key=lambda s: scan["cov_scan"][s]["nll"])
    assert set(scan["cov_scan"]) == {"0.25", "1.0", "4.0"} and float(cbest) == read_model_config(out).cov_scale
    with pytest.raises(SystemExit, match="--grid scans the mode spread"):
        main(["calibrate", "--checkpoint", str(src), "--files", str(rec), "--grid", "0.5"])
    with pytest.raises(SystemExit, match=r"no window of 20 steps to calibrate on .*short\.parquet"):
        main(["calibrate", "--checkpoint", str(src), "--files", str(short)])


def test_calibrated_file_of_a_run_stands_alone(tmp_path):
    """--write from a run's checkpoint: the written file carries the run's dt, so a Predictor needs no dt=."""
    from hstorch.deploy import Predictor

    torch.manual_seed(0)
    ckpt = tmp_path / "run" / "checkpoints" / "best"
    ckpt.mkdir(parents=True)
    save_model_file(HumanSceneTransformer(TINY).eval(), ckpt / "model.safetensors")
    (ckpt / "config.json").write_text(json.dumps({"dt": 0.4, "scene": "zara1", "train": {}}))
    rec = tmp_path / "val.parquet"
    recording(2).to_parquet(rec)
    out = tmp_path / "calibrated.safetensors"
    assert main(["calibrate", "--checkpoint", str(tmp_path / "run"), "--dataset", "table", "--files", str(rec),
                 "--grid", "0.5", "--tolerance", "0", "--write", str(out)]) == 0
    assert recorded_dt(out) == 0.4
    assert Predictor.from_checkpoint(out).dt == 0.4
    assert held_out_scene(out) is None  # the run recorded a scene but no dataset: nothing to say
    info = json.loads((ckpt / "config.json").read_text())
    (ckpt / "config.json").write_text(json.dumps({**info, "dataset": "eth_ucy"}))
    assert main(["calibrate", "--checkpoint", str(tmp_path / "run"), "--dataset", "table", "--files", str(rec),
                 "--grid", "0.5", "--tolerance", "0", "--write", str(out)]) == 0
    assert held_out_scene(out) == "zara1"  # the written file knows the scene its run held out


def test_cli_calibrate_on_a_table_run_takes_its_own_recordings(tmp_path, capsys):
    """``hst calibrate --checkpoint RUN`` of an ``hst train --dataset table`` run: its validation files (its
    training files with --split train), the same scan as naming them."""
    files = []
    for seed in (1, 2):
        files.append(str(tmp_path / f"r{seed}.parquet"))
        recording(seed, agents=5, frames=60).to_parquet(files[-1])
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"preset": "eth_ucy", "hidden": 16, "ff": 16, "num_modes": 2, "attention_dropout": 0.0,
                               "anchor": "velocity", "train": {"batch_size": 4, "warmup_steps": 0}}))
    run = str(tmp_path / "run")
    assert main(["train", "--config", str(cfg), "--dataset", "table", "--train-files", files[0], "--val-files",
                 files[1], "--out", run, "--max-steps", "1"]) == 0
    grids = ["--grid", "0.5", "--cov-grid", "0.5"]
    for split, named in (("val", files[1]), ("train", files[0])):
        capsys.readouterr()
        assert main(["calibrate", "--checkpoint", run, "--split", split, *grids,
                     "--output-json", str(tmp_path / "own.json")]) == 0
        assert f"on the run's {'validation' if split == 'val' else 'training'} recordings: " \
               f"{Path(named).name}" in capsys.readouterr().out
        assert main(["calibrate", "--checkpoint", run, "--dataset", "table", "--files", named, *grids,
                     "--output-json", str(tmp_path / "named.json")]) == 0
        own, given = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("own", "named"))
        assert own["scan"] == given["scan"] and own["cov_scan"] == given["cov_scan"]
    config = Path(run) / "checkpoints" / "best" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "dataset": "crowd"}))
    with pytest.raises(SystemExit, match="calibrate --dataset crowd: pass --data-root, the folder `hst data synth`"):
        main(["calibrate", "--checkpoint", run])  # a crowd run (its data root is the table run's: none)


def test_cli_calibrate_refuses_the_test_split(capsys):
    with pytest.raises(SystemExit):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--split", "test", "--data-root", "."])
    assert "invalid choice: 'test'" in capsys.readouterr().err


def test_cli_calibrate_pretrained_on_eth_ucy_val(eth_ucy_root, capsys):
    """The scene and the validation time stretch come from the package's record of the training run."""
    assert main(["calibrate", "--pretrained", "eth_ucy-eth", "--data-root", str(eth_ucy_root),
                 "--grid", "1.0", "--every", "20"]) == 0
    assert "eth_ucy/eth/val, stretched x1.667 in time, one window in 20" in capsys.readouterr().out


def test_forecasts_rescaled_are_the_forecasts_of_the_model_built_with_those_settings():
    """One forward pass serves every scan: the forecasts at another spread and other covariance scales
    per step are those of the model built with them, and a scan of them is the scan of the dataset."""
    from hstorch.eval.calibrate import Forecasts, forecast_rows

    torch.manual_seed(0)
    m = HumanSceneTransformer(TINY.replace(cov_scale=1.2, mode_spread=0.8)).eval()
    ds = WindowDataset([recording(0), recording(3)], WindowSpec(8, 12, stride=2, score="future"))
    fc = forecast_rows(m, ds, batch_size=4, progress=False)  # several batches, agents of several windows
    assert len(fc) == sum(int(ds[i].score_mask.sum()) for i in range(len(ds)))
    steps = tuple(0.5 + 0.1 * f for f in range(12))
    built = HumanSceneTransformer(TINY.replace(cov_scale=steps, mode_spread=1.4)).eval()
    built.load_state_dict(m.state_dict())
    other = forecast_rows(built, ds, batch_size=64, progress=False)  # other batches: the same rows, in order
    torch.testing.assert_close(fc.means_at(1.4), other.means, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fc.at_cov_scales(steps).scale_tril, other.scale_tril, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(fc.means_at(1.4), fc.means, atol=1e-3)
    torch.testing.assert_close(fc.future, other.future, equal_nan=True)
    for a, b in ((spread_scan(None, fc, [0.7, 1.4]), spread_scan(m, ds, [0.7, 1.4], progress=False)),
                 (cov_scan(m, fc, [0.8, 1.6], spread=1.4), cov_scan(m, ds, [0.8, 1.6], spread=1.4, progress=False))):
        assert a.keys() == b.keys() and all(a[k] == pytest.approx(b[k], rel=1e-7) for k in a)  # batches of 4, 64
    own = cov_level(built.cfg)  # the level of its scales per step
    assert cov_scan(None, other, [own])[own]["nll"] == pytest.approx(evaluate(built, ds, progress=False)["nll"],
                                                                     rel=1e-5)
    twice, once = spread_scan(None, Forecasts.cat([fc, fc]), [1.0])[1.0], spread_scan(None, fc, [1.0])[1.0]
    assert twice["num_agents_scored"] == 2 * once["num_agents_scored"]
    assert twice["min_ade"] == pytest.approx(once["min_ade"]) and twice["min_fde"] == pytest.approx(once["min_fde"])
    with pytest.raises(ValueError, match="other spreads"):
        Forecasts.cat([fc, other])
    with pytest.raises(ValueError, match="needs the model"):
        spread_scan(None, ds, [1.0])


def test_cli_calibrate_runs_the_model_once_over_the_windows(tmp_path, monkeypatch, capsys):
    """hst calibrate --cov-per-step with the default grid (widened at its edge): every window goes through
    the model once, for the spread scan, the covariance level, the scales per step, their held-out check
    in two halves by recording and the NLL at the chosen scales. A split too large to hold (HOLD_BYTES) is
    forecast again for each scan, to the same result."""
    torch.manual_seed(0)
    src = tmp_path / "m.safetensors"
    save_model_file(HumanSceneTransformer(TINY.replace(mode_spread=0.3)).eval(), src)
    files = []
    for seed in (1, 2):
        files.append(tmp_path / f"val{seed}.parquet")
        recording(seed).to_parquet(files[-1])
    ds = WindowDataset([recording(1), recording(2)], WindowSpec(8, 12, stride=1, score="future"))  # the CLI's
    seen = []
    forecast = HumanSceneTransformer.forecast
    monkeypatch.setattr(HumanSceneTransformer, "forecast",
                        lambda self, batch: seen.append(batch.positions.shape[0]) or forecast(self, batch))
    js = tmp_path / "scan.json"
    assert main(["calibrate", "--checkpoint", str(src), "--files", *map(str, files), "--cov-per-step",
                 "--output-json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "held out: the ratios chosen on half the recordings" in out
    assert sum(seen) == len(ds)
    held = json.loads(js.read_text())
    assert len(held["cov_steps"]["scales"]) == 12 and not 0.5 <= held["chosen"] <= 1.5  # widened
    # a split too large to hold: the model runs again for each scan, with the same choices and figures
    import hstorch.eval.calibrate as calibration

    monkeypatch.setattr(calibration, "HOLD_BYTES", 0)
    seen.clear()
    assert main(["calibrate", "--checkpoint", str(src), "--files", *map(str, files), "--cov-per-step",
                 "--output-json", str(js)]) == 0
    assert "the model runs again for each scan" in capsys.readouterr().out and sum(seen) > 3 * len(ds)
    again = json.loads(js.read_text())
    assert again["chosen"] == held["chosen"] and again["cov_chosen"] == held["cov_chosen"]
    assert again["cov_steps"]["scales"] == pytest.approx(held["cov_steps"]["scales"], rel=1e-6)
    for key in ("scan", "cov_scan"):
        assert again[key].keys() == held[key].keys()
        assert all(again[key][k] == pytest.approx(held[key][k], rel=1e-6) for k in held[key])
    assert again["cov_steps"]["held_out_gain"] == pytest.approx(held["cov_steps"]["held_out_gain"], rel=1e-6)
