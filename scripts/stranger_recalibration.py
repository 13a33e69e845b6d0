"""Would a map fitted on validation bring the strangers' chance of a collision down to what happens?

    python scripts/stranger_recalibration.py --data-root ../shared/data/eth_ucy [--radius 0.5]
        [--split val] [--output-json F]

For each shipped ETH/UCY model, its split's recordings (``--split``, validation by default) are dealt
alternately into two halves. On the stranger pair-steps of each half (``hst eval --collision-radius``'s
``collision_strangers_*``: ``hstorch.eval.collision``), a map ``logit(p') = a + b logit(p)`` is fitted by
log-loss (p clipped to 1e-6 .. 1 - 1e-6), and scored on the other half: the mean chance and the Brier
score before and after, against what happened. The rule that it is worth offering (written before the
run, docs/deploy.md): on the held-out halves the Brier score improves on 4 of the 5 splits, and the mean
chance moves toward what happened on 4 of 5. ``--split test`` reads the test splits with the maps fitted
on the whole validation split (to report, once, after the rule has decided).
"""

import argparse
import json

import numpy as np
import torch
from scipy.optimize import minimize
from tqdm import tqdm

from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.eval.collision import check_radius, collision_metrics
from hstorch.eval.runner import bucketed_loader, model_spec
from hstorch.models.hst.pretrained import load_pretrained

CLIP = 1e-6

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--data-root", required=True)
p.add_argument("--split", choices=("val", "test"), default="val")
p.add_argument("--radius", type=float, default=0.5)
p.add_argument("--output-json")
args = p.parse_args()
check_radius(args.radius)


def stranger_pairs(model, recordings, desc: str) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """The strangers' chances and whether each happened, over every pair-step of ``recordings``."""
    ds = WindowDataset(recordings, model_spec(model, eth_ucy.PROTOCOL))
    chance, hit = [], []
    for batch in tqdm(bucketed_loader(ds, 64, 256), desc=desc, unit="batch", leave=False):
        with torch.inference_mode():
            pred = model.forecast(batch)
        F = pred.means.shape[2]
        got = collision_metrics(pred.means, pred.scale_tril, pred.probs, batch.future()[:, :, :F],
                                batch.future_mask()[:, :, :F], args.radius, batch.history())
        keep = torch.isfinite(got["collision_strangers_predicted"])
        chance.append(got["collision_strangers_predicted"][keep].numpy())
        hit.append(got["collision_strangers_observed"][keep].numpy())
    return np.concatenate(chance), np.concatenate(hit)


def logit(q: np.ndarray) -> np.ndarray:
    q = np.clip(q, CLIP, 1 - CLIP)
    return np.log(q) - np.log1p(-q)


def fit(chance: np.ndarray, hit: np.ndarray) -> tuple[float, float]:
    x = logit(chance)

    def loss(ab: np.ndarray) -> float:
        z = ab[0] + ab[1] * x
        return float(np.mean(np.logaddexp(0, z) - hit * z))  # log-loss of sigmoid(z)

    return tuple(minimize(loss, np.array([0.0, 1.0]), method="Nelder-Mead",
                          options={"xatol": 1e-6, "fatol": 1e-10, "maxiter": 4000}).x)


def mapped(chance: np.ndarray, ab: tuple[float, float]) -> np.ndarray:
    return 1 / (1 + np.exp(-(ab[0] + ab[1] * logit(chance))))


def figures(chance: np.ndarray, hit: np.ndarray, ab: tuple[float, float]) -> dict[str, float]:
    after = mapped(chance, ab)
    return {"pair_steps": int(len(hit)), "happened": float(hit.mean()), "chance": float(chance.mean()),
            "chance_mapped": float(after.mean()), "brier": float(np.mean((chance - hit) ** 2)),
            "brier_mapped": float(np.mean((after - hit) ** 2))}


out = {}
for scene in eth_ucy.SCENES:
    model = load_pretrained(f"eth_ucy-{scene}").eval()
    val = eth_ucy.load_split(args.data_root, scene, "val")
    if args.split == "val":
        halves = [stranger_pairs(model, val[i::2], f"{scene} val half {i}") for i in (0, 1)]
        folds = []
        for i in (0, 1):
            ab = fit(*halves[1 - i])
            folds.append({"a": ab[0], "b": ab[1], **figures(*halves[i], ab)})
        chance, hit = (np.concatenate(x) for x in zip(*halves, strict=True))
        rows = {k: sum(f[k] * f["pair_steps"] for f in folds) / len(hit) for k in folds[0]
                if k not in ("a", "b", "pair_steps")}  # the two halves' figures pooled
        out[scene] = {"folds": folds, "held_out": {**rows, "pair_steps": len(hit)}}
        r = out[scene]["held_out"]
    else:
        ab = fit(*stranger_pairs(model, val, f"{scene} val"))
        r = out[scene] = {"a": ab[0], "b": ab[1], **figures(*stranger_pairs(model, eth_ucy.load_split(
            args.data_root, scene, "test"), f"{scene} test"), ab)}
    print(f"{scene:6s} {args.split}: {r['pair_steps']:,} stranger pair-steps, happened {r['happened']:.4f}; chance "
          f"{r['chance']:.4f} -> {r['chance_mapped']:.4f}; Brier {r['brier']:.6f} -> {r['brier_mapped']:.6f}")
if args.split == "val":
    better = sum(out[s]["held_out"]["brier_mapped"] < out[s]["held_out"]["brier"] for s in out)
    toward = sum(abs(out[s]["held_out"]["chance_mapped"] - out[s]["held_out"]["happened"])
                 < abs(out[s]["held_out"]["chance"] - out[s]["held_out"]["happened"]) for s in out)
    print(f"held out: Brier better on {better} of 5, the mean chance nearer what happened on {toward} of 5: "
          f"{'worth offering' if better >= 4 and toward >= 4 else 'not worth offering'} by the rule")
if args.output_json:
    with open(args.output_json, "w") as f:
        json.dump({"split": args.split, "radius": args.radius, "scenes": out}, f, indent=1)
