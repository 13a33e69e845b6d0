"""Copy a run's best checkpoint into the package as a pretrained model and record how it was trained.

    python scripts/ship_pretrained.py RUN_DIR NAME [--note TEXT] [--calibration CAL.json]
    python scripts/ship_pretrained.py --recalibrate NAME --calibration CAL.json [--note TEXT]

``--calibration`` takes the ``--output-json`` of ``hst calibrate`` run on the same model (the run's best
checkpoint, or the shipped NAME for ``--recalibrate``) and ships the model with the spread and
covariance scale it chose, recording the scans' validation figures beside the training ones.
"""

import argparse
import json
import shutil
from pathlib import Path

from hstorch.models.hst.pretrained import pretrained_path
from hstorch.train.checkpoint import load_model, read_model_config, resolve_checkpoint, write_with_config

DEST = Path(__file__).resolve().parents[1] / "src" / "hstorch" / "pretrained"

p = argparse.ArgumentParser()
p.add_argument("run", nargs="?")
p.add_argument("name", nargs="?")
p.add_argument("--note", default="")
p.add_argument("--calibration", help="hst calibrate's --output-json for this model")
p.add_argument("--recalibrate", metavar="NAME", help="give a shipped model the spread of --calibration")
args = p.parse_args()
index_path = DEST / "index.json"
index = json.loads(index_path.read_text()) if index_path.is_file() else {}


def calibration(src: Path) -> dict | None:
    if not args.calibration:
        return None
    cal = json.loads(Path(args.calibration).read_text())
    if Path(cal["model"]).resolve() != src.resolve():
        raise SystemExit(f"{args.calibration} calibrated {cal['model']}, not {src}")
    own, chosen = cal["scan"][str(float(cal["own"]))], cal["scan"][str(float(cal["chosen"]))]
    out = {"mode_spread": cal["chosen"], "own_spread": cal["own"], "data": cal["data"],
           "min_ade": {"own": round(own["min_ade"], 4), "chosen": round(chosen["min_ade"], 4)},
           "min_fde": {"own": round(own["min_fde"], 4), "chosen": round(chosen["min_fde"], 4)}}
    if cal.get("cov_scan"):  # hst calibrate's covariance scale (by the NLL; none with --cov-keep-level)
        c_own, c_chosen = cal["cov_scan"][str(float(cal["cov_own"]))], cal["cov_scan"][str(float(cal["cov_chosen"]))]
        out |= {"cov_scale": cal["cov_chosen"], "own_cov_scale": cal["cov_own"],
                "nll": {"own": round(c_own["nll"], 4), "chosen": round(c_chosen["nll"], 4)}}
    if "cov_steps" in cal:  # hst calibrate --cov-per-step: a scale per future step
        steps = cal["cov_steps"]
        out |= {"cov_scale": steps["scales"], "cov_level": cal["cov_chosen"],
                "cov_per_step": {"nll": {"one_scale": round(steps["nll_all_own"], 4),
                                         "per_step": round(steps["nll_all"], 4)}}}
    return out


def ship(src: Path, dest: Path, cal: dict | None) -> None:
    if cal is None:
        if src != dest:
            shutil.copyfile(src, dest)
    else:
        cfg = read_model_config(src)
        write_with_config(src, dest, cfg.replace(mode_spread=cal["mode_spread"],
                                                 cov_scale=cal.get("cov_scale", cfg.cov_scale)))
    load_model(dest)  # it must load
    print(f"{src} -> {dest} ({dest.stat().st_size} bytes)" + (
        f", mode_spread {cal['mode_spread']}, cov_scale {cal.get('cov_scale', 'as trained')}" if cal else ""))


if args.recalibrate:
    if args.run or args.name or not args.calibration:
        raise SystemExit("--recalibrate NAME takes --calibration and no RUN_DIR")
    path = pretrained_path(args.recalibrate)
    cal = calibration(path)
    ship(path, path, cal)
    entry = index[args.recalibrate]
    entry["calibration"] = cal
    if args.note:
        entry["note"] = f"{entry['note']}; {args.note}"
else:
    if not (args.run and args.name):
        raise SystemExit("give RUN_DIR NAME (or --recalibrate NAME)")
    src = resolve_checkpoint(args.run)
    info = json.loads((src.parent / "config.json").read_text())
    run = json.loads((Path(args.run) / "run.json").read_text()) if (Path(args.run) / "run.json").is_file() else {}
    state = Path(args.run) / "checkpoints" / "latest" / "state.json"
    elapsed = json.loads(state.read_text())["elapsed_s"] if state.is_file() else None
    cal = calibration(src)
    ship(src, DEST / f"{args.name}.safetensors", cal)
    index[args.name] = {"file": f"{args.name}.safetensors", "step": info.get("step"),
                        "val": {k.removeprefix("val/"): round(v, 4) for k, v in info.get("metrics", {}).items()
                                if k.startswith("val/")},
                        "train": info.get("train", run.get("train")), "dataset": info.get("dataset"),
                        "scene": info.get("scene"),
                        "dt": info.get("dt", 0.4 if info.get("dataset") == "eth_ucy" else None),
                        "train_minutes": round(elapsed / 60, 1) if elapsed else None,
                        "note": args.note, **({"calibration": cal} if cal else {})}
index_path.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
