"""Where the chance of a collision comes from: the shipped ETH/UCY models' pairs, scored as ``hst eval
--collision-radius`` scores them, under variants of the forecast.

    python scripts/collision_diagnosis.py --data-root ../shared/data/eth_ucy [--split test]
        [--scenes eth hotel zara1] [--radius 0.5] [--output-json F]

Each scored agent with a whole future stands in for a robot on its true path; for every other agent and
future step where both are known, the chance the forecast gives of that agent being within ``--radius``
of the robot is set against what happened (``hstorch.eval.collision``). The variants change one thing:

- ``weights: most likely`` / ``uniform`` / ``squared``: the scene's mode weights replaced by the most
  likely mode alone, by equal weights, or sharpened (squared and renormalised);
- ``fan x0.6`` / ``x0.8``: the modes' deviations from the anchor narrowed (``mode_spread``);
- ``mode nearest the truth``: each other agent's chance under its one mode of least ADE against its own
  true future (an oracle: the best a choice of mode could do);
- ``means at the truth``: every mode's mean moved onto the other agent's true position, the covariances
  as predicted (what the spreads alone give);
- the pairs split into companions and strangers (``hstorch.eval.collision.companions``) and by their true
  distance at the first future step.

A variant whose chance meets ``happened`` names what the forecast lacks. No setting is chosen here.
"""

import argparse
import json
from dataclasses import replace

import numpy as np
import torch
from tqdm import tqdm

from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.eval.collision import brier_skill, chances_around, check_radius, companions
from hstorch.eval.runner import bucketed_loader, model_spec
from hstorch.models.hst.pretrained import load_pretrained

DISTANCES = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, np.inf))  # metres, at the first future step

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--data-root", required=True)
p.add_argument("--split", choices=("val", "test"), default="test")
p.add_argument("--scenes", nargs="+", choices=eth_ucy.SCENES, default=["eth", "hotel", "zara1"])
p.add_argument("--radius", type=float, default=0.5)
p.add_argument("--output-json")
args = p.parse_args()
check_radius(args.radius)


class Tally:
    """Chance, happened and squared error summed per variant."""

    def __init__(self) -> None:
        self.sums: dict[str, np.ndarray] = {}

    def add(self, name: str, chance: np.ndarray, hit: np.ndarray) -> None:
        s = self.sums.setdefault(name, np.zeros(4))
        s += [chance.sum(), hit.sum(), ((chance - hit) ** 2).sum(), chance.size]

    def rows(self) -> dict[str, dict[str, float]]:
        out = {}
        for name, (chance, hit, sq, n) in self.sums.items():
            skill = brier_skill(hit / n, sq / n) if n else None
            out[name] = {"chance": chance / n if n else float("nan"), "happened": hit / n if n else float("nan"),
                         "skill": float("nan") if skill is None else skill, "pair_steps": int(n)}
        return out


def score_robot(t: Tally, mu: np.ndarray, cov: np.ndarray, w: np.ndarray, gt: np.ndarray, hist: np.ndarray,
                r: int, full: bool) -> None:
    """One robot ``r`` of one window: ``mu`` ``[A, F, M, 2]``, ``cov`` ``[A, F, M, 2, 2]``, ``w`` ``[M]``,
    ``gt`` ``[A, F, 2]``, ``hist`` ``[A, H, 2]``; ``full``: every variant, else the forecast as it is."""
    others = gt.copy()
    others[r] = np.nan
    p, dist, known = chances_around(mu, cov, others, gt[r], args.radius)  # [A, F, M], [A, F], [A, F]
    hit = (dist <= args.radius).astype(float)
    chance = p @ w  # [A, F]
    t.add("as forecast", chance[known], hit[known])
    if not full:
        return
    M = len(w)
    for name, weights in (("weights: most likely", np.eye(M)[np.argmax(w)]), ("weights: uniform", np.full(M, 1 / M)),
                          ("weights: squared", w**2 / (w**2).sum())):
        t.add(name, (p @ weights)[known], hit[known])
    err = np.where(known[..., None], np.linalg.norm(mu - np.nan_to_num(others)[:, :, None], axis=-1), 0).sum(1)
    nearest = np.take_along_axis(p, err.argmin(-1)[:, None, None].repeat(p.shape[1], 1), -1)[..., 0]  # [A, F]
    t.add("mode nearest the truth", nearest[known], hit[known])
    at_truth = np.broadcast_to(np.where(known[..., None, None], np.nan_to_num(others)[:, :, None], np.nan), mu.shape)
    pt, _, _ = chances_around(at_truth, cov, others, gt[r], args.radius)
    t.add("means at the truth", (pt @ w)[known], hit[known])
    mate = companions(hist, hist[r])  # [A]
    for name, sel in (("companions", mate), ("strangers", ~mate)):
        keep = known & sel[:, None]
        t.add(name, chance[keep], hit[keep])
        t.add(f"{name}, means at the truth", (pt @ w)[keep], hit[keep])
    for lo, hi in DISTANCES:
        keep = known & ((dist[:, 0] >= lo) & (dist[:, 0] < hi))[:, None]
        t.add(f"{lo:g} to {hi:g} m apart at the first step", chance[keep], hit[keep])


results = {}
for scene in args.scenes:
    model = load_pretrained(f"eth_ucy-{scene}").eval()
    spread = model.cfg.mode_spread
    ds = WindowDataset(eth_ucy.load_split(args.data_root, scene, args.split), model_spec(model, eth_ucy.PROTOCOL))
    tally = {}
    for factor in (1.0, 0.8, 0.6):
        model.cfg = replace(model.cfg, mode_spread=spread * factor)
        t = tally[factor] = Tally()
        for batch in tqdm(bucketed_loader(ds, 64, 256), desc=f"{scene} fan x{factor:g}", unit="batch", leave=False):
            with torch.inference_mode():
                pred = model.forecast(batch)
            F = pred.means.shape[2]
            gt = batch.future()[:, :, :F].double().numpy()
            mu, cov, w = pred.means.double().numpy(), pred.covariance.double().numpy(), pred.probs.double().numpy()
            hist = batch.history().double().numpy()
            for b, r in torch.nonzero(batch.future_mask()[:, :, :F].all(-1)).numpy():
                score_robot(t, mu[b], cov[b], w[b], gt[b], hist[b], r, full=factor == 1.0)
    model.cfg = replace(model.cfg, mode_spread=spread)
    rows = tally[1.0].rows()
    for factor in (0.8, 0.6):
        rows[f"fan x{factor:g}"] = tally[factor].rows()["as forecast"]
    results[scene] = rows
    print(f"\n{scene} ({args.split}; within {args.radius:g} m; mode_spread {spread:g})")
    print(f"{'':42s} {'chance':>8s} {'happened':>8s} {'ratio':>6s} {'skill':>7s} {'pair-steps':>11s}")
    for name, v in rows.items():
        ratio = v["chance"] / v["happened"] if v["happened"] else float("inf")
        print(f"{name:42s} {v['chance']:8.4f} {v['happened']:8.4f} {ratio:6.2f} {v['skill']:7.2f} "
              f"{v['pair_steps']:11,d}")
if args.output_json:
    with open(args.output_json, "w") as f:
        json.dump({"split": args.split, "radius": args.radius, "scenes": results}, f, indent=1)
