"""Give the shipped ETH/UCY models a covariance scale for a place they have never seen.

    python scripts/unseen_cov_scale.py --data-root ../shared/data/eth_ucy [--output-json F] [--write]

``hst calibrate`` chooses each model's covariance scale on its validation split, whose files come from the
very places the model was trained on; a held-out scene is a new place. Every shipped model X has a place
it never saw, its own test scene, and the validation files of that place sit in every other split's
validation folder (``hstorch.data.eth_ucy.place_files``). So for each model X this script measures the
NLL on those files of X's place (as they are, no time stretch) for its covariance scale times a factor
r (its curve), and gives split S the factor of least mean NLL over the other four models' curves
(``hstorch.eval.calibrate.shared_ratio``: 1 unless 0.01 nats better): only files of S's own validation
folder are read for S, and neither model S nor scene S takes part. The scale S ships with is its
validation-chosen one (``val_cov_scale`` in the index, recorded by this script) times that factor.
``--write`` re-ships every model whose scale changes and records the choice in ``index.json``.
"""

import argparse
import hashlib
import json
from pathlib import Path

import torch

from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.data.readers import read_eth_ucy_file
from hstorch.eval.calibrate import cov_scan, shared_ratio, widen_scan
from hstorch.eval.runner import model_spec
from hstorch.models.hst.pretrained import load_pretrained, pretrained_path
from hstorch.train.checkpoint import load_model, read_model_config, write_with_config

INDEX = Path(__file__).resolve().parents[1] / "src" / "hstorch" / "pretrained" / "index.json"
GRID = tuple(round(0.8 + 0.05 * i, 2) for i in range(35))  # 0.8 .. 2.5

p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
p.add_argument("--data-root", required=True)
p.add_argument("--output-json")
p.add_argument("--write", action="store_true", help="re-ship the models whose scale changes")
p.add_argument("--tolerance", type=float, default=0.01, help="nats a factor must win by over 1")
p.add_argument("--batch-size", type=int, default=64)
args = p.parse_args()
root = Path(args.data_root)
index = json.loads(INDEX.read_text())


def base_scale(scene: str) -> float:
    """The model's validation-chosen covariance scale (before any factor of this script)."""
    cal = index[f"eth_ucy-{scene}"].get("calibration") or {}
    return float(cal.get("val_cov_scale", cal.get("cov_scale", 1.0)))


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


curves, files = {}, {}
for place in eth_ucy.SCENES:
    model = load_pretrained(f"eth_ucy-{place}").eval()
    base = base_scale(place)
    recs, files[place] = place_recordings(place)
    ds = WindowDataset(recs, model_spec(model, eth_ucy.PROTOCOL))

    def scan_fn(rs, model=model, ds=ds, base=base):  # noqa: ANN001, ANN202
        scan = cov_scan(model, ds, [r * base for r in rs], batch_size=args.batch_size)
        return {float(r): scan[float(r * base)] for r in rs}

    with torch.inference_mode():
        scan, _ = widen_scan(scan_fn, GRID, key="nll")
    curves[place] = {r: v["nll"] for r, v in scan.items()}
    best = min(curves[place], key=curves[place].get)
    print(f"{place:6s} model on its own place ({', '.join(files[place])}; {len(ds)} windows), scale {base} x r: "
          f"NLL {curves[place][1.0]:.4f} at r = 1, least {curves[place][best]:.4f} at r = {best}")

choice = {}
for split in eth_ucy.SCENES:
    r, mean = shared_ratio(curves, exclude=split, tolerance=args.tolerance)
    base = base_scale(split)
    new = round(r * base, 2)
    choice[split] = {"ratio": r, "val_cov_scale": base, "cov_scale": new,
                     "mean_nll": {"at_1": round(mean[1.0], 4), "chosen": round(mean[r], 4)},
                     "places": {x: files[x] for x in eth_ucy.SCENES if x != split}}
    print(f"split {split:6s}: factor {r} from the other four places (mean NLL {mean[r]:.4f} vs {mean[1.0]:.4f} "
          f"at 1): covariance scale {base} -> {new}")

if args.output_json:
    Path(args.output_json).write_text(json.dumps(
        {"curves": {x: {str(r): v for r, v in c.items()} for x, c in curves.items()}, "choice": choice},
        indent=2) + "\n")

if args.write:
    for split, c in choice.items():
        name = f"eth_ucy-{split}"
        path = pretrained_path(name)
        cfg = read_model_config(path)
        if c["cov_scale"] == cfg.cov_scale:
            print(f"{name}: keeps covariance scale {cfg.cov_scale}")
            continue
        write_with_config(path, path, cfg.replace(cov_scale=c["cov_scale"]))
        load_model(path)  # it must load
        cal = index[name].setdefault("calibration", {})
        cal["val_cov_scale"] = c["val_cov_scale"]
        cal["cov_scale"] = c["cov_scale"]
        cal["unseen_place"] = {k: v for k, v in c.items() if k not in ("cov_scale", "val_cov_scale")}
        print(f"{name}: covariance scale {cfg.cov_scale} -> {c['cov_scale']}")
    INDEX.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
