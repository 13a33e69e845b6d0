"""Would a second stage of the collision map, on the chance of anyone, bring it nearer what happened?

    python scripts/anyone_stage.py --which eth --data-root ../shared/data/eth_ucy --out eth.json
    python scripts/anyone_stage.py --which crowd --crowd-roots data/avoid-s11 data/avoid-s12 data/avoid-s13 \
        --out crowd.json

(the crowds: ``hst data synth --out data/avoid-sS --seed S --train 0 --val 6 --test 0 --robot-repulsion 2``
for S = 11, 12, 13). A :class:`~hstorch.eval.collision.CollisionMap` maps each person's chance; the chance
of anyone (a planner's ``anyone`` and ``worst``) follows from the mapped modes (A, what ships). Two
candidates add a stage ``logit(q') = c + d logit(q)`` fitted by log-loss on robot-steps, never below the
largest mapped person's chance: on A's chances of anyone (B), or on the raw chances of anyone (C). Each
split's validation recordings are dealt alternately into two halves; each half is scored with what was
fitted on the other, the halves pooled, at 0.5 and 0.6 m: ``--which eth``, each shipped ETH/UCY model on the
strangers (each scored agent with a whole known future taken for a robot, as ``hst eval
--collision-radius``); ``--which crowd``, crowd-position on the robot's own pairs of crowds that keep out of
its way. The rule, written before the run (docs/deploy.md): the one of B and C with the lower Brier score
summed over all the datasets and radii is worth building if, against A, at each radius, its Brier score is
better on 4 of the 5 ETH/UCY splits and 2 of the 3 crowds, and its mean chance nearer what happened on as
many.
"""

import argparse
import json
from collections.abc import Sequence

import numpy as np
import torch
from tqdm import tqdm

from hstorch.data import crowd, eth_ucy
from hstorch.data import jrdb_protocol as jp
from hstorch.data.dataset import WindowDataset, collate_scenes
from hstorch.eval.collision import (
    CollisionMap,
    chances_around,
    companions,
    fit_collision_map,
    fit_map_coefficients,
)
from hstorch.eval.runner import bucketed_loader, model_spec
from hstorch.models.hst.pretrained import load_pretrained

RADII = (0.5, 0.6)


def robot_steps(model, ds: WindowDataset, kind: str) -> dict[float, dict[str, np.ndarray]]:  # noqa: ANN001
    """Per radius: the pairs (``chance``, ``hit``: what a per-person map is fitted on); the rows of each
    person with a chance at a robot-step (``step``, ``p`` ``[R, M]``); each robot-step's mode weights ``w``
    ``[S, M]`` and whether anyone came within ``any_hit`` ``[S]``. ``kind``: "robot" (the recording's robot
    path) or "strangers" (each scored agent with a whole known future taken for one; its companions left
    out)."""
    got = {r: {k: [] for k in ("chance", "hit", "step", "p", "w", "any_hit")} for r in RADII}
    count = dict.fromkeys(RADII, 0)

    def collate(scenes: Sequence) -> tuple:
        return collate_scenes(scenes), (np.stack([sc.robot for sc in scenes]).astype(np.float64)
                                        if kind == "robot" else None)

    for batch, robot in tqdm(bucketed_loader(ds, 64, collate=collate), desc=kind, unit="batch", leave=False):
        with torch.inference_mode():
            pred = model.forecast(batch)
        F, H = pred.means.shape[2], batch.num_hist
        mu, tril = pred.means.double().numpy(), pred.scale_tril.double()
        cov = (tril @ tril.transpose(-1, -2)).numpy()  # [B, A, F, M, 2, 2]
        w = pred.probs.double().numpy()  # [B, M]
        truth = batch.future()[:, :, :F].double().numpy()  # [B, A, F, 2]
        if kind == "robot":
            jobs = [(mu, cov, truth, robot[:, H:H + F], None, w)]
        else:
            hist = batch.history().double().numpy()
            robots = torch.nonzero(batch.future_mask()[:, :, :F].all(-1)).numpy()  # [R, 2]: (window, agent)
            jobs = []
            for s in range(0, len(robots), 64):
                b, a = robots[s:s + 64].T
                others = truth[b].copy()
                others[np.arange(len(b)), a] = np.nan  # (not the robot itself)
                jobs.append((mu[b], cov[b], others, truth[b, a], ~companions(hist[b], hist[b, a]), w[b]))
        for m, c, t, centre, stranger, ww in jobs:
            for r, g in got.items():
                p, dist, known = chances_around(m, c, t, centre, r)  # [n, A, F, M], [n, A, F] x 2
                ok = known & np.isfinite(centre).all(-1)[:, None]
                if stranger is not None:
                    ok &= stranger[..., None]
                hit = (dist <= r) & ok
                pair = np.einsum("naFm,nm->naF", p, ww)  # [n, A, F]
                g["chance"].append(pair[ok])
                g["hit"].append(hit[ok])
                steps = ok.any(1)  # [n, F]: someone known there
                sid = np.full(steps.shape, -1)
                sid[steps] = np.arange(steps.sum()) + count[r]
                count[r] += int(steps.sum())
                ni, ai, fi = np.nonzero(ok & (pair > 0))
                g["step"].append(sid[ni, fi])
                g["p"].append(p[ni, ai, fi])
                g["w"].append(np.broadcast_to(ww[:, None], steps.shape + ww.shape[-1:])[steps])
                g["any_hit"].append(hit.any(1)[steps])
    return {r: {k: np.concatenate(v) for k, v in g.items()} for r, g in got.items()}


def anyone(d: dict[str, np.ndarray], cmap: CollisionMap | None, r: float) -> tuple[np.ndarray, np.ndarray]:
    """The chance of anyone at each robot-step, each person's modes through ``cmap`` (None: the raw), and the
    largest person's (mapped) chance there."""
    ws = d["w"][d["step"]]  # [R, M]
    p = d["p"] if cmap is None else cmap.per_mode(d["p"], ws, r)
    S, M = d["w"].shape
    none = np.stack([np.bincount(d["step"], np.log1p(-np.minimum(p[:, k], 1 - 1e-15)), S) for k in range(M)], -1)
    floor = np.zeros(S)
    np.maximum.at(floor, d["step"], (p * ws).sum(-1))
    return (d["w"] * -np.expm1(none)).sum(-1), floor


def stage(cd: tuple[float, float], q: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """``q`` through the stage ``(c, d)``, no lower than ``floor``."""
    return np.maximum(CollisionMap((1.0,), (cd[0],), (cd[1],))(q, 1.0), floor)


def held_out(halves: list[dict], r: float) -> dict[str, float]:
    """Each half scored with the maps fitted on the other, pooled: the mean chance of anyone and its Brier
    score, raw and by A, B and C, and how often anyone came within ``r``."""
    got = {k: [] for k in ("hit", "raw", "A", "B", "C")}
    for k in (0, 1):
        fit, sc = halves[1 - k][r], halves[k][r]
        cmap = fit_collision_map({r: (fit["chance"], fit["hit"])})
        b = fit_map_coefficients(anyone(fit, cmap, r)[0], fit["any_hit"])
        c = fit_map_coefficients(anyone(fit, None, r)[0], fit["any_hit"])
        (qa, floor), qr = anyone(sc, cmap, r), anyone(sc, None, r)[0]
        for key, v in (("hit", sc["any_hit"].astype(float)), ("raw", qr), ("A", qa), ("B", stage(b, qa, floor)),
                       ("C", stage(c, qr, floor))):
            got[key].append(v)
    v = {k: np.concatenate(x) for k, x in got.items()}
    out = {"robot_steps": len(v["hit"]), "happened": float(v["hit"].mean())}
    for k in ("raw", "A", "B", "C"):
        out[f"mean_{k}"] = float(v[k].mean())
        out[f"brier_{k}"] = float(np.mean((v[k] - v["hit"]) ** 2))
    return out


p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--which", choices=("eth", "crowd"), required=True)
p.add_argument("--data-root", help="--which eth: the ETH/UCY folder")
p.add_argument("--crowd-roots", nargs="+", default=[], help="--which crowd: hst data synth's folders")
p.add_argument("--out", required=True, help="the figures, as JSON")
args = p.parse_args()
out = {}
if args.which == "eth":
    if not args.data_root:
        p.error("--which eth: pass --data-root")
    for scene in eth_ucy.SCENES:
        model = load_pretrained(f"eth_ucy-{scene}").eval()
        val = eth_ucy.load_split(args.data_root, scene, "val")
        halves = [robot_steps(model, WindowDataset(val[i::2], model_spec(model, eth_ucy.PROTOCOL)), "strangers")
                  for i in (0, 1)]
        out[scene] = {f"{r:g}": held_out(halves, r) for r in RADII}
else:
    if not args.crowd_roots:
        p.error("--which crowd: pass --crowd-roots")
    model = load_pretrained("crowd-position").eval()
    for root in args.crowd_roots:
        recs = crowd.load_split(root, "val")
        halves = [robot_steps(model, WindowDataset(recs[i::2], model_spec(model, jp.PROTOCOL),
                                                   transform=jp.eval_transform(False)), "robot") for i in (0, 1)]
        out[root] = {f"{r:g}": held_out(halves, r) for r in RADII}
for name, rows in out.items():
    for r, f in rows.items():
        print(f"{name} {r} m: {f['robot_steps']:,} robot-steps, happened {f['happened']:.4f}; chance raw "
              f"{f['mean_raw']:.4f}, A {f['mean_A']:.4f}, B {f['mean_B']:.4f}, C {f['mean_C']:.4f}; Brier A "
              f"{f['brier_A']:.6f}, B {f['brier_B']:.6f}, C {f['brier_C']:.6f}", flush=True)
with open(args.out, "w") as f:
    json.dump(out, f, indent=1)
