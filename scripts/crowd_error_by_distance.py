"""minADE of HST runs per scored agent, grouped by the agent's distance from the scene frame's origin and
by the window's agent count, on a crowd or JRDB split. Only agents seen at the current step are counted,
and the origin is the mean of their current positions (the model's own origin also counts agents last
seen earlier, at their last position).

    python scripts/crowd_error_by_distance.py --data-root data/crowd --split val runs/full-0 runs/no_interaction-0

docs/crowd.md ("Ablations") used it to ask whether the no-interaction variant's lead comes from encoding
every agent in its own frame.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from tqdm import tqdm

from hstorch.data import crowd
from hstorch.data import jrdb_protocol as jp
from hstorch.data.dataset import WindowDataset
from hstorch.eval.metrics import ade_per_mode, best_of
from hstorch.eval.runner import bucketed_loader, model_spec
from hstorch.eval.studies import load_forecaster

DISTANCE_BINS = [(0, 1), (1, 2), (2, 3), (3, 5), (5, 8), (8, np.inf)]
COUNT_BINS = [(1, 4), (4, 8), (8, 16), (16, np.inf)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="HST run folders (or pretrained names)")
    p.add_argument("--data-root", required=True, help="the folder `hst data synth` (or a JRDB conversion) wrote")
    p.add_argument("--dataset", choices=["crowd", "jrdb"], default="crowd")
    p.add_argument("--split", choices=["train", "val", "test"], default="val")
    args = p.parse_args()
    models = [load_forecaster(r) for r in args.runs]
    load = crowd.load_split if args.dataset == "crowd" else jp.load_split
    ds = WindowDataset(load(args.data_root, args.split), model_spec(models[0], jp.PROTOCOL),
                       transform=jp.eval_transform(False))
    rows = []
    with torch.no_grad():
        for batch in tqdm(bucketed_loader(ds, 64, 256), desc="windows", unit="batch"):
            if not batch.score_mask.any():
                continue
            last = batch.positions[:, :, batch.num_hist - 1]  # [B, A, 2]
            seen = torch.isfinite(last).all(-1)  # [B, A]
            origin = torch.nan_to_num(last).sum(1) / seen.sum(1, keepdim=True).clamp(min=1)  # [B, 2]
            dist = (last - origin[:, None]).norm(dim=-1)  # [B, A]
            count = torch.isfinite(batch.positions[:, :, :batch.num_hist]).all(-1).any(-1).sum(1)  # [B]
            gt, mask = batch.future(), batch.future_mask()
            ade = [best_of(ade_per_mode(m.forecast(batch).means, gt, mask)) for m in models]  # each [B, A]
            b, a = (batch.score_mask & seen).nonzero(as_tuple=True)
            rows.append(torch.stack([dist[b, a], count[b].float(), *(x[b, a] for x in ade)], 1).numpy())
    r = np.concatenate(rows)
    head = "  ".join(args.runs)
    for name, col, bins in (("distance from the scene origin (m)", 0, DISTANCE_BINS),
                            ("agents in the window", 1, COUNT_BINS)):
        print(f"{name} -> agents, mean minADE of {head}")
        for lo, hi in bins:
            s = (r[:, col] >= lo) & (r[:, col] < hi)
            if s.any():
                print(f"  [{lo}, {hi}): {int(s.sum()):6d}  " + "  ".join(f"{r[s, 2 + i].mean():.3f}"
                                                                      for i in range(len(models))))


if __name__ == "__main__":
    main()
