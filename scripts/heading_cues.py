"""How well the pose cues of ``heading_fallback`` tell where a person goes, and, for two models, one-step
minADE6 by how right the body's facing is (docs/crowd.md, "Heading from the pose").

    python scripts/heading_cues.py --data-root data/crowd [--windows 600] \
        [--model shipped=crowd-keypoints --model fallback=runs/fb-keypoints/calibrated.safetensors]

Validation windows of the crowd benchmark only (the JRDB protocol, no augmentation), drawn with a fixed
seed. Part 1: the mean cosine between each cue's direction and the direction of the next second, and of
the last velocity. Part 2 (with ``--model``): every agent's history cut to its last step, then minADE6 per
model over the agents whose body was seen (its facing within about 18 degrees of where the person is 4 s
later, or not), who moved under 1 m, or whose keypoints were not seen.
"""

import argparse
import math

import numpy as np
import torch

from hstorch.data.dataset import SceneBatch, collate_scenes
from hstorch.eval.studies import load_forecaster
from hstorch.models.baselines import velocity_state
from hstorch.models.hst.model import pose_heading, unit_or_east
from hstorch.train.data import crowd_datasets
from hstorch.train.recipe import recipe


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * unit_or_east(torch.nan_to_num(b))).sum(-1)


def cue_agreement(b: SceneBatch) -> None:
    H = b.num_hist
    _, vel, _ = velocity_state(b.history(), 1)
    ahead = b.positions[:, :, H + 2] - b.positions[:, :, H - 1]  # the next second (3 steps of 1/3 s)
    walking = torch.isfinite(ahead).all(-1) & (ahead.norm(dim=-1) > 0.3)
    for cue in ("body", "head_yaw"):
        d, seen = pose_heading(b.keypoints[:, :, :H], b.head_yaw[:, :, :H], cue, vel)
        ok = seen & walking
        moving = ok & (vel.norm(dim=-1) > 0.1)
        print(f"{cue:>8}: {int(ok.sum())} walking agents, cosine to the next second's direction "
              f"{cosine(d, ahead)[ok].mean():.3f}; to the last velocity {cosine(d, vel)[moving].mean():.3f}")


def one_step_errors(b: SceneBatch, models: dict[str, object]) -> None:
    H = b.num_hist
    for t in (b.positions, b.keypoints, b.head_yaw):
        t[:, :, :H - 1] = math.nan  # one observed step for everyone
    future = b.positions[:, :, H:]
    scored = b.score_mask & torch.isfinite(future).all(-1).all(-1) & torch.isfinite(b.positions[:, :, H - 1]).all(-1)
    facing, seen = pose_heading(b.keypoints[:, :, :H], None, "body", b.positions[:, :, 0])
    went = future[:, :, -1] - b.positions[:, :, H - 1]
    right = cosine(facing, went) > 0.95
    far = went.norm(dim=-1) > 1
    errors = {}
    for name, model in models.items():
        with torch.no_grad():
            means = model.forecast(b).means  # [B, A, F, M, 2]
        errors[name] = (means - future[..., None, :]).norm(dim=-1).mean(2).min(-1).values  # [B, A]
    groups = {"body seen, facing where it went": seen & far & right, "body seen, facing elsewhere": seen & far & ~right,
              "body seen, moved under 1 m": seen & ~far, "no keypoints": ~seen}
    for label, sel in groups.items():
        sel = sel & scored
        print(f"{label:>32}: {int(sel.sum()):5d} agents, minADE6 "
              + ", ".join(f"{n} {e[sel].mean():.3f}" for n, e in errors.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--windows", type=int, default=600)
    ap.add_argument("--model", action="append", default=[], metavar="NAME=MODEL")
    args = ap.parse_args()
    r = recipe("crowd-pose")  # the jrdb preset's windows, keypoints and head yaw
    _, val = crowd_datasets(args.data_root, r.model, r.train)
    idx = np.random.default_rng(0).choice(len(val), min(args.windows, len(val)), replace=False)
    batch = collate_scenes([val[int(i)] for i in idx])
    cue_agreement(batch)
    if args.model:
        specs = [pair.partition("=") for pair in args.model]  # NAME=MODEL, or MODEL named by itself
        models = {name: load_forecaster(spec or name) for name, _, spec in specs}
        one_step_errors(batch, models)


if __name__ == "__main__":
    main()
