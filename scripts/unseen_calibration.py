"""Calibrate the shipped ETH/UCY models for a place they have never seen: covariance scale or mode spread.

    python scripts/unseen_calibration.py --data-root ../shared/data/eth_ucy [--scan cov|spread|cov-step]
        [--output-json F] [--write]

``hst calibrate`` chooses each model's covariance scale and mode spread on its validation split, whose
files come from the very places the model was trained on; a held-out scene is a new place. Every shipped
model X has a place it never saw, its own test scene, and the validation files of that place sit in every
other split's validation folder (``hstorch.data.eth_ucy.place_files``). So for each model X this script
measures, on those files of X's place (as they are, no time stretch), its NLL for its covariance scale
times a factor r (``--scan cov``) or its minADE for its mode spread times r (``--scan spread``): its
curve. Split S then gets a factor from the other four models' curves; only files of S's own validation
folder are read for S, and neither model S nor scene S takes part.

- cov: the factor of least mean NLL over the four curves, 1 unless 0.01 nats better
  (``hstorch.eval.calibrate.shared_ratio``); grid 0.8 .. 2.5.
- spread: the grid factor nearest the median of the four curves' best factors, adopted only if it makes
  the four places' minADE 0.5% better on average (``hstorch.eval.calibrate.median_ratio``); grid 0.8 .. 1.5.
- cov-step: the ratios between the future steps' covariance scales (the shape; each model's level kept).
  Each model's log-likelihood per step and factor on its place (``cov_step_scan``, 49 factors 0.25 .. 4 on
  its own scales); for split S the four other places pooled, each weighing the same (``pool_steps``), give
  step f's factor b_f and the one factor c for all steps; S's scales become its own times b_f / c, adopted
  only if b and c fitted on three of the four places beat c alone on the fourth by 0.01 nats a position or
  more, on average over the four (``held_out_part_gains``).

The factor multiplies the validation-chosen value (``val_cov_scale`` / ``val_mode_spread`` in the index,
recorded here the first time a model is changed). ``--write`` re-ships every model whose value changes and
records the choice in ``index.json``.
"""

import argparse
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import torch

from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.data.readers import read_eth_ucy_file
from hstorch.eval.calibrate import (
    cov_scan,
    cov_step_scan,
    forecast_rows,
    held_out_part_gains,
    median_ratio,
    per_step_scales,
    pool_steps,
    shared_ratio,
    spread_scan,
    widen_scan,
)
from hstorch.eval.online import SCALES as STEP_FACTORS
from hstorch.eval.runner import model_spec
from hstorch.models.hst.config import cov_level, cov_scales
from hstorch.models.hst.pretrained import load_pretrained, pretrained_path
from hstorch.train.checkpoint import load_model, read_model_config, write_with_config

INDEX = Path(__file__).resolve().parents[1] / "src" / "hstorch" / "pretrained" / "index.json"
SCANS = {  # what is scanned: the config field, its index entry, the metric, the grid of factors
    "cov": ("cov_scale", "nll", tuple(round(0.8 + 0.05 * i, 2) for i in range(35))),  # 0.8 .. 2.5
    "spread": ("mode_spread", "min_ade", tuple(round(0.8 + 0.05 * i, 2) for i in range(15))),  # 0.8 .. 1.5
    "cov-step": ("cov_scale", "nll", STEP_FACTORS),  # 0.25 .. 4, a factor per future step
}
MIN_STEP_GAIN = 0.01  # nats a position, on a place held out of the fit (cov-step)

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--data-root", required=True)
p.add_argument("--scan", choices=list(SCANS), default="cov")
p.add_argument("--output-json")
p.add_argument("--write", action="store_true", help="re-ship the models whose value changes")
p.add_argument("--batch-size", type=int, default=64)
args = p.parse_args()
root = Path(args.data_root)
index = json.loads(INDEX.read_text())
field, key, grid = SCANS[args.scan]


def base_value(scene: str) -> float:
    """The model's validation-chosen value (before any factor of this script); for the covariances their
    level (a model with a scale per future step: the geometric mean; the scan keeps their ratios)."""
    cal = index[f"eth_ucy-{scene}"].get("calibration") or {}
    if field == "cov_scale":
        level = cov_level(read_model_config(pretrained_path(f"eth_ucy-{scene}")))
        return round(level / float((cal.get("unseen_place_cov") or {}).get("ratio", 1.0)), 6)
    return float(cal.get(f"val_{field}", cal.get(field, 1.0)))


def place_recordings(place: str) -> tuple[list, list[str]]:
    """The place's validation recordings, read from the first split that has them; the same bytes must be
    in every split that has them (so each split's own folder gives the same curve)."""
    holders = [s for s in eth_ucy.SCENES if s != place]
    names = eth_ucy.place_files(place, holders[0])
    for name in names:
        digests = {s: hashlib.sha256((root / s / "val" / name).read_bytes()).hexdigest() for s in holders}
        if len(set(digests.values())) != 1:
            raise SystemExit(f"{name} differs between the splits' val folders: {digests}")
    return [read_eth_ucy_file(root / holders[0] / "val" / n) for n in names], names


def scan(model, fc, values):  # noqa: ANN001, ANN201
    return (cov_scan if args.scan == "cov" else spread_scan)(model, fc, values)


curves, files = {}, {}
for place in eth_ucy.SCENES:
    model = load_pretrained(f"eth_ucy-{place}").eval()
    base = base_value(place)
    recs, files[place] = place_recordings(place)
    ds = WindowDataset(recs, model_spec(model, eth_ucy.PROTOCOL))
    if args.scan == "cov-step":
        with torch.inference_mode():
            curves[place] = cov_step_scan(model, ds, grid, batch_size=args.batch_size)
        sums, counts = curves[place]
        _, b, c = per_step_scales(sums, np.ones(len(sums)), 1.0, grid, counts)
        print(f"{place:6s} model on its own place ({', '.join(files[place])}; {len(ds)} windows): factor for all "
              f"steps {grid[int(c)]:.3f}, per step {' '.join(f'{grid[k]:.2f}' for k in b)}")
        continue

    with torch.inference_mode():  # the model runs once; a widened scan rescales the same forecasts
        fc = forecast_rows(model, ds, args.batch_size)

    def scan_fn(rs, model=model, fc=fc, base=base):  # noqa: ANN001, ANN202
        out = scan(model, fc, [r * base for r in rs])
        return {float(r): out[float(r * base)] for r in rs}

    with torch.inference_mode():
        result, _ = widen_scan(scan_fn, grid, key=key)
    curves[place] = {r: v[key] for r, v in result.items()}
    best = min(curves[place], key=curves[place].get)
    print(f"{place:6s} model on its own place ({', '.join(files[place])}; {len(ds)} windows), {field} {base} x r: "
          f"{key} {curves[place][1.0]:.4f} at r = 1, least {curves[place][best]:.4f} at r = {best}")

choice = {}
for split in eth_ucy.SCENES:
    if args.scan == "cov-step":
        others = {x: curves[x] for x in eth_ucy.SCENES if x != split}
        gains = held_out_part_gains(others, grid)
        gain = sum(gains.values()) / len(gains)
        own = cov_scales(read_model_config(pretrained_path(f"eth_ucy-{split}")))
        sums, counts = pool_steps(others.values())
        scales, b, c = per_step_scales(sums, own, math.exp(np.log(own).mean()), grid, counts)
        adopt = gain >= MIN_STEP_GAIN
        new = [round(x, 4) for x in (scales if adopt else own)]
        choice[split] = {"adopted": adopt, "held_out_gain": round(gain, 4),
                         "place_gains": {x: round(g, 4) for x, g in gains.items()},
                         "step_factors": [round(grid[k] / grid[int(c)], 4) for k in b],
                         "shipped_cov_scale": [round(x, 4) for x in own], field: new,
                         "places": {x: files[x] for x in others}}
        each = ", ".join(f"{x} {g:+.4f}" for x, g in gains.items())
        print(f"split {split:6s}: held-out gain {gain:+.4f} nats ({each}) -> {'adopted' if adopt else 'kept'}; "
              f"step factors "
              f"{' '.join(f'{v:.2f}' for v in choice[split]['step_factors'])}")
        continue
    if args.scan == "cov":
        r, mean = shared_ratio(curves, exclude=split)
        how = f"mean NLL {mean[r]:.4f} vs {mean[1.0]:.4f} at 1"
    else:
        r, mean = median_ratio(curves, exclude=split)
        how = f"the four places' minADE x {mean[r]:.4f} of theirs at 1"
    base = base_value(split)
    new = round(r * base, 2)
    choice[split] = {"ratio": r, f"val_{field}": base, field: new,
                     "mean": {"at_1": round(mean[1.0], 4), "chosen": round(mean[r], 4)},
                     "places": {x: files[x] for x in eth_ucy.SCENES if x != split}}
    print(f"split {split:6s}: factor {r} from the other four places ({how}): {field} {base} -> {new}")

if args.output_json:
    if args.scan == "cov-step":
        saved = {x: {"factors": list(grid), "loglik": s.tolist(), "counts": n.tolist()} for x, (s, n) in curves.items()}
    else:
        saved = {x: {str(r): v for r, v in c.items()} for x, c in curves.items()}
    Path(args.output_json).write_text(json.dumps({"scan": args.scan, "curves": saved, "choice": choice},
                                                 indent=2) + "\n")

if args.write:
    for split, c in choice.items():
        name = f"eth_ucy-{split}"
        path = pretrained_path(name)
        cfg = read_model_config(path)
        if args.scan == "cov-step":
            if not c["adopted"]:
                print(f"{name}: keeps its cov_scale")
                continue
            write_with_config(path, path, cfg.replace(cov_scale=tuple(c[field])))
            load_model(path)  # it must load
            cal = index[name].setdefault("calibration", {})
            cal[field] = c[field]
            cal["unseen_place_cov_step"] = {k: v for k, v in c.items() if k != field}
            print(f"{name}: cov_scale per step {c['shipped_cov_scale']} -> {c[field]}")
            continue
        old = cov_level(cfg) if field == "cov_scale" else getattr(cfg, field)
        if math.isclose(c[field], old, rel_tol=0.01):  # the same but for rounding (a level per step: 0.748)
            print(f"{name}: keeps {field} {getattr(cfg, field)}")
            continue
        if field == "cov_scale" and isinstance(cfg.cov_scale, tuple):  # a scale per step: the new level, same ratios
            c[field] = [round(x * c[field] / old, 4) for x in cfg.cov_scale]
        write_with_config(path, path, cfg.replace(**{field: c[field]}))
        load_model(path)  # it must load
        cal = index[name].setdefault("calibration", {})
        cal[f"val_{field}"] = c[f"val_{field}"]
        cal[field] = c[field]
        cal[f"unseen_place_{args.scan}"] = {k: v for k, v in c.items() if k not in (field, f"val_{field}")}
        print(f"{name}: {field} {getattr(cfg, field)} -> {c[field]}")
    INDEX.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
