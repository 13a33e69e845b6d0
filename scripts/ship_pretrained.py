"""Copy a run's best checkpoint into the package as a pretrained model and record how it was trained.

    python scripts/ship_pretrained.py RUN_DIR NAME [--note TEXT]
"""

import argparse
import json
import shutil
from pathlib import Path

from hstorch.train.checkpoint import load_model, resolve_checkpoint

DEST = Path(__file__).resolve().parents[1] / "src" / "hstorch" / "pretrained"

p = argparse.ArgumentParser()
p.add_argument("run")
p.add_argument("name")
p.add_argument("--note", default="")
args = p.parse_args()
src = resolve_checkpoint(args.run)
load_model(src)  # it must load
info = json.loads((src.parent / "config.json").read_text())
run = json.loads((Path(args.run) / "run.json").read_text()) if (Path(args.run) / "run.json").is_file() else {}
state = Path(args.run) / "checkpoints" / "latest" / "state.json"
elapsed = json.loads(state.read_text())["elapsed_s"] if state.is_file() else None
shutil.copyfile(src, DEST / f"{args.name}.safetensors")
index_path = DEST / "index.json"
index = json.loads(index_path.read_text()) if index_path.is_file() else {}
index[args.name] = {"file": f"{args.name}.safetensors", "step": info.get("step"),
                    "val": {k.removeprefix("val/"): round(v, 4) for k, v in info.get("metrics", {}).items()
                            if k.startswith("val/")},
                    "train": info.get("train", run.get("train")), "dataset": info.get("dataset"),
                    "scene": info.get("scene"),
                    "dt": info.get("dt", 0.4 if info.get("dataset") == "eth_ucy" else None),
                    "train_minutes": round(elapsed / 60, 1) if elapsed else None,
                    "note": args.note}
index_path.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
print(f"{src} -> {DEST / (args.name + '.safetensors')} ({(DEST / (args.name + '.safetensors')).stat().st_size} bytes)")
