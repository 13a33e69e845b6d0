"""Would a map fitted on validation bring the strangers' chance of a collision down to what happens?

    python scripts/stranger_recalibration.py --data-root ../shared/data/eth_ucy [--radii 0.5,0.6,1]
        [--check 0.5,0.6,1] [--split val] [--output-json F]

For each shipped ETH/UCY model, its split's recordings (``--split``, validation by default) are dealt
alternately into two halves. On the stranger pair-steps of each half (``hst eval --collision-radius``'s
``collision_strangers_*``: ``hstorch.eval.calibrate.stranger_pairs``), a ``CollisionMap`` (``logit(p') = a +
b logit(p)`` by log-loss at each of ``--radii``: ``hstorch.eval.collision``, what ``hst calibrate
--collision-map`` fits) is fitted, and scored on the other half at each of ``--check`` (radii it was fitted
at: a map refuses others): the mean chance and the Brier score before and after, against what happened. The
rule that it is worth offering (written before the run, docs/deploy.md): on the held-out halves the Brier
score improves on 4 of the 5 splits, and the mean chance moves toward what happened on 4 of 5, at each
checked radius. (At 997b8b1 a map interpolated between its radii; at 0.75 m, between 0.5 and 1, it failed
that rule, so maps now hold at their own radii only.) ``--split test`` reads the test splits with the maps
fitted on the whole validation split (to report, once, after the rule has decided).
"""

import argparse
import json

import numpy as np
import torch
from tqdm import tqdm

from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.eval.calibrate import held_out_maps, stranger_pairs
from hstorch.eval.collision import MAP_RADII, CollisionMap, collision_metrics, fit_collision_map
from hstorch.eval.runner import bucketed_loader, model_spec
from hstorch.models.hst.pretrained import load_pretrained


def radii(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--data-root", required=True)
p.add_argument("--split", choices=("val", "test"), default="val")
p.add_argument("--radii", type=radii, default=list(MAP_RADII), help="the radii the maps are fitted at")
p.add_argument("--check", type=radii, help="the radii they are scored at, among --radii (default: all of them)")
p.add_argument("--anyone", action="store_true",
               help="also score the chance of any stranger on each held-out half, before and after its map (each "
                    "mode's chance mapped, as Forecast.collision_probability maps them; a second pass of the model)")
p.add_argument("--output-json")
args = p.parse_args()
args.check = args.check or args.radii
if set(args.check) - set(args.radii):
    p.error("--check: a map holds at the radii it was fitted at only; name radii of --radii")
every = sorted(set(args.radii) | set(args.check))


def pairs(model, recordings, desc: str) -> dict[float, tuple[np.ndarray, np.ndarray]]:  # noqa: ANN001
    return stranger_pairs(model, WindowDataset(recordings, model_spec(model, eth_ucy.PROTOCOL)), every, desc=desc)


def figures(chance: np.ndarray, after: np.ndarray, hit: np.ndarray) -> dict[str, float]:
    return {"pair_steps": int(len(hit)), "happened": float(hit.mean()), "chance": float(chance.mean()),
            "chance_mapped": float(after.mean()), "brier": float(np.mean((chance - hit) ** 2)),
            "brier_mapped": float(np.mean((after - hit) ** 2))}


def pooled(folds: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """The two held-out halves' figures, pooled over their robot-steps."""
    out = {}
    for r in folds[0]:
        n = sum(f[r]["robot_steps"] for f in folds)
        out[r] = {k: sum(f[r][k] * f[r]["robot_steps"] for f in folds) / n for k in folds[0][r] if k != "robot_steps"}
        out[r]["robot_steps"] = n
    return out


def anyone(model, recordings, cmap: CollisionMap, desc: str) -> dict[str, dict[str, float]]:  # noqa: ANN001
    """The chance of any stranger within each checked radius of each robot-step, before and after ``cmap``."""
    ds = WindowDataset(recordings, model_spec(model, eth_ucy.PROTOCOL))
    sums = {r: np.zeros(6) for r in args.check}  # robot-steps, happened, chance, mapped, Brier, Brier mapped
    for batch in tqdm(bucketed_loader(ds, 64, 256), desc=desc, unit="batch", leave=False):
        with torch.inference_mode():
            pred = model.forecast(batch)
        F = pred.means.shape[2]
        inputs = (pred.means, pred.scale_tril, pred.probs, batch.future()[:, :, :F], batch.future_mask()[:, :, :F])
        for r in args.check:
            raw = collision_metrics(*inputs, r, batch.history())
            got = collision_metrics(*inputs, r, batch.history(), collision_map=cmap)
            o = raw["collision_strangers_anyone_observed"].numpy()
            c = raw["collision_strangers_anyone_predicted"].numpy()
            m = got["collision_strangers_anyone_predicted"].numpy()
            sums[r] += [len(o), o.sum(), c.sum(), m.sum(), ((c - o) ** 2).sum(), ((m - o) ** 2).sum()]
    return {f"{r:g}": {"robot_steps": int(v[0]), "happened": v[1] / v[0], "chance": v[2] / v[0],
                       "chance_mapped": v[3] / v[0], "brier": v[4] / v[0], "brier_mapped": v[5] / v[0]}
            for r, v in sums.items()}



out = {}
for scene in eth_ucy.SCENES:
    model = load_pretrained(f"eth_ucy-{scene}").eval()
    val = eth_ucy.load_split(args.data_root, scene, "val")
    if args.split == "val":
        held, maps = held_out_maps([pairs(model, val[i::2], f"{scene} val half {i}") for i in (0, 1)], args.radii)
        if missing := [f"{r:g}" for r in args.check if r not in held]:
            print(f"({scene}: in a half nobody came within {', '.join(missing)} m: no held-out figures there)")
        rows = {f"{r:g}": figures(*held[r]) for r in args.check if r in held}
        out[scene] = {"maps": [m.to_dict() for m in maps], "held_out": rows}
        if args.anyone and maps:
            out[scene]["anyone"] = pooled([anyone(model, val[i::2], maps[i], f"{scene} anyone, half {i}")
                                           for i in (0, 1)])
            for r, f in out[scene]["anyone"].items():
                print(f"{scene:6s} {args.split} {r} m, any stranger: {f['robot_steps']:,} robot-steps, happened "
                      f"{f['happened']:.4f}; chance {f['chance']:.4f} -> {f['chance_mapped']:.4f}; Brier "
                      f"{f['brier']:.6f} -> {f['brier_mapped']:.6f}", flush=True)
    else:
        cmap = fit_collision_map(pairs(model, val, f"{scene} val"), drop_empty=True)
        test = pairs(model, eth_ucy.load_split(args.data_root, scene, "test"), f"{scene} test")
        rows = {f"{r:g}": figures(test[r][0], cmap(test[r][0], r), test[r][1]) for r in args.check if r in cmap.radii}
        out[scene] = {"map": cmap.to_dict(), **rows}
    for r, f in rows.items():
        print(f"{scene:6s} {args.split} {r} m: {f['pair_steps']:,} stranger pair-steps, happened {f['happened']:.4f}; "
              f"chance {f['chance']:.4f} -> {f['chance_mapped']:.4f}; Brier {f['brier']:.6f} -> "
              f"{f['brier_mapped']:.6f}", flush=True)
if args.split == "val":
    for r in args.check:
        held = [out[s]["held_out"][f"{r:g}"] for s in out if f"{r:g}" in out[s]["held_out"]]
        better = sum(f["brier_mapped"] < f["brier"] for f in held)
        toward = sum(abs(f["chance_mapped"] - f["happened"]) < abs(f["chance"] - f["happened"]) for f in held)
        print(f"held out, {r:g} m: Brier better on {better} of 5, the mean chance nearer what happened on {toward} "
              f"of 5: {'worth offering' if better >= 4 and toward >= 4 else 'not worth offering'} by the rule")
if args.output_json:
    with open(args.output_json, "w") as f:
        json.dump({"split": args.split, "radii": args.radii, "check": args.check, "scenes": out}, f, indent=1)
