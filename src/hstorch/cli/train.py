"""``hst train``: a training run, its folder and its resumption."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
from pathlib import Path

from .._summary import count, did_you_mean
from ..data import eth_ucy
from ..data.readers import recording_files
from ._common import positive, short_horizon, spec_dt, split_jumps_flag


def _parse_sets(pairs: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set expects KEY=VALUE, got '{pair}'")
        key, value = pair.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


RESUME_MAY_CHANGE = ("max_minutes", "num_workers", "checkpoint_minutes")


RUN_DATA_ARGS = ("dataset", "scene", "data_root", "train_files", "val_files", "dt", "resample", "split_jumps")


RESUME_DATA_FIXED = ("dataset", "scene", "dt", "resample", "split_jumps")


def _run_data(args: argparse.Namespace) -> dict[str, object]:
    """The data flags of a run for its run.json beside its dataset and scene, paths made absolute (a resume
    may start in another folder)."""
    def absolute(p: str) -> str:
        return str(Path(p).resolve())

    return {"data_root": absolute(args.data_root) if args.data_root else None,
            "train_files": [absolute(f) for f in args.train_files] if args.train_files else None,
            "val_files": [absolute(f) for f in args.val_files] if args.val_files else None,
            "dt": args.dt, "resample": args.resample, "split_jumps": args.split_jumps}


def _resume_data(args: argparse.Namespace, saved: dict) -> None:
    """``hst train --resume``: the data flags not given come from the run; one that would change which
    windows it trains on (another dataset, scene or step) is refused."""
    was = {"dataset": saved.get("dataset"), "scene": saved.get("scene"), **saved.get("data", {})}
    fixed = {**was, "resample": saved.get("dt")}  # the grid the windows were cut on, resampled or not
    clash = [f"--{k.replace('_', '-')} {getattr(args, k)} (the run's: {fixed[k]})" for k in RESUME_DATA_FIXED
             if getattr(args, k) is not None and fixed.get(k) is not None and getattr(args, k) != fixed[k]]
    if clash:
        raise SystemExit(f"hst train --resume continues {args.out} on the data it started on; it cannot change "
                         f"{', '.join(clash)}. Drop them, or start a new run from its weights: --init-from "
                         f"{args.out} --out NEW_RUN")
    for k in RUN_DATA_ARGS:
        if getattr(args, k) is None and was.get(k) is not None:
            setattr(args, k, was[k])


RUN_FILES = ("run.json", "checkpoints", "metrics.csv", "tensorboard")


def _new_run_folder(args: argparse.Namespace, out: Path, main_rank: bool) -> list[str]:
    """A new run (not ``--resume``) in a folder that holds one is refused: its best checkpoint and logs would
    be mixed with the new run's, or lost; with ``--overwrite`` the run's files to delete before training
    (:func:`_clear_run`, once every other check has passed). Under torchrun rank 0 alone looks (the others
    could see what rank 0 has begun to write), and its refusal stops them all."""
    if args.resume and args.overwrite:
        raise SystemExit("hst train: --resume continues the run in --out, --overwrite deletes it: pass one of them")
    if out.exists() and not out.is_dir():
        raise SystemExit(f"hst train: --out {out} is a file; name the run's folder")
    held = [n for n in RUN_FILES if (out / n).exists()]
    if args.resume or not held or not main_rank:
        return []
    if not args.overwrite:
        raise SystemExit(f"hst train: {out} holds a run already ({', '.join(held)}): `hst train --resume --out "
                         f"{out}` continues it, `--init-from {out} --out NEW_RUN` starts a new run from its "
                         "weights, and --overwrite deletes it and starts afresh")
    from ..train.trainer import lock_holder

    if pid := lock_holder(out):  # not while a run writes it
        raise SystemExit(f"hst train: {out}: another hst train (process {pid}) is writing this run; --overwrite "
                         "would delete it under that run: wait for it, or stop it first")
    src = Path(args.init_from).resolve() if args.init_from and Path(args.init_from).exists() else None
    if src is not None and (src == out.resolve() or out.resolve() in src.parents):
        raise SystemExit(f"hst train: --init-from {args.init_from} lies in {out}, which --overwrite would delete "
                         "first; pass another --out")
    return held


def _clear_run(out: Path, names: list[str]) -> None:
    """Delete an old run's files (``--overwrite``), just before the new run starts."""
    import shutil

    for name in names:
        (shutil.rmtree if (out / name).is_dir() else Path.unlink)(out / name)


TABLE_RECIPE = "eth_ucy-zara1"
"""How ``hst train --train-files`` trains when no model is named (no --config, --recipe or --init-from)."""
FINE_TUNE = {"max_steps": 400, "lr": 2e-4}
"""``hst train --init-from``'s schedule where the command names none (no ``--max-steps``, ``--lr``, nor a
``--config`` file's): from the shipped crowd models on the cluttered halls it made every run of 3 seeds
better on validation than its start, in 6 to 8 minutes on one thread (docs/crowd.md, "Fine-tuned on
cluttered halls"), where the authors' 100,000 steps would take about a day."""


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from ..models.hst import load_config
    from ..models.hst.config import from_dict
    from ..train.data import crowd_datasets, eth_ucy_datasets, jrdb_datasets, table_datasets
    from ..train.trainer import TrainConfig, train, train_config_from_dict

    out = Path(args.out)
    main_rank = int(os.environ.get("RANK", "0")) == 0  # under torchrun, one process speaks for all
    say = print if main_rank else (lambda *a, **k: None)
    if not main_rank:
        logging.getLogger("hstorch").setLevel(logging.ERROR)
    doomed = _new_run_folder(args, out, main_rank)  # deleted only once the configs and data have passed
    saved = None
    if args.resume:
        if args.recipe or args.init_from:
            what = "--recipe" if args.recipe else "--init-from"
            raise SystemExit(f"hst train: {what} starts a new run; --resume continues one: pass one of them")
        saved = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else None
        if saved is None:
            raise SystemExit(f"hst train: --resume: {out}/run.json not found; nothing to resume")
        _resume_data(args, saved)
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    sets = _parse_sets(args.set or [])
    from ..models.hst.config import HSTConfig

    known = train_fields | {f.name for f in dataclasses.fields(HSTConfig)} - {"extra"}
    for key in sets:
        if key not in known:
            raise SystemExit(f"hst train: --set {key}: no model or training field of that name"
                             + (did_you_mean([key], known) or " (the fields: docs/model.md and docs/training.md)"))
    train_overrides = {k: v for k, v in sets.items() if k in train_fields}
    model_overrides = {k: v for k, v in sets.items() if k not in train_fields}
    for key, flag in (("max_steps", "max_steps"), ("max_minutes", "max_minutes"), ("batch_size", "batch_size"),
                      ("lr", "lr"), ("seed", "seed"), ("mode_selection", "mode_selection"),
                      ("num_workers", "num_workers"), ("val_every", "val_every"),
                      ("checkpoint_minutes", "checkpoint_minutes")):
        if getattr(args, flag) is not None:
            train_overrides[key] = getattr(args, flag)
    if args.bf16:
        train_overrides["bf16"] = True
    rcp = None
    if (not args.recipe and args.config is None and not args.init_from and not args.resume and not args.ablation
            and args.train_files and args.dataset in (None, "table")):
        # your recordings with no model named: the shipped models' way, not the authors' preset, which in
        # the same minutes trains far worse (docs/training.md, "Your own recordings")
        args.recipe = TABLE_RECIPE
        say(f"your recordings, no --config: trained with --recipe {TABLE_RECIPE} (--config eth_ucy for the "
            "authors' preset)")
    if args.recipe:  # a shipped model's configs, then the command line's changes
        from ..train.recipe import recipe

        clash = [flag for flag, v in (("--config", args.config), ("--init-from", args.init_from),
                                      ("--ablation", args.ablation)) if v]
        if clash:
            raise SystemExit(f"hst train --recipe: the recipe sets the model and the schedule; drop {', '.join(clash)}"
                             " (change single fields with --set KEY=VALUE)")
        try:
            rcp = recipe(args.recipe, model_overrides, train_overrides)
        except ValueError as e:
            raise SystemExit(f"hst train --recipe: {e}") from None
        if args.dataset is None:  # recordings named: the recipe's model and schedule on them
            args.dataset = "table" if args.train_files else rcp.dataset
        elif args.dataset not in (rcp.dataset, "table"):
            raise SystemExit(f"hst train --recipe {args.recipe}: it trains on {rcp.dataset}, not "
                             f"--dataset {args.dataset} (a recipe may also train on your recordings: "
                             "--train-files)")
        if args.scene is None and args.dataset == rcp.dataset:
            args.scene = rcp.scene
    args.dataset = args.dataset or ("table" if args.train_files else "eth_ucy")  # recordings named: a table
    if args.dataset == "eth_ucy" and args.scene not in eth_ucy.SCENES:
        raise SystemExit(f"hst train: --scene must be one of {', '.join(eth_ucy.SCENES)}")
    if args.dataset == "eth_ucy" and not args.data_root:
        raise SystemExit("hst train: --dataset eth_ucy needs --data-root DIR")
    if args.dataset == "table" and not args.train_files:
        raise SystemExit("hst train: --dataset table needs --train-files")
    if args.init_from:
        from ..train.checkpoint import held_out_scene, read_model_config, resolve_weights

        try:
            init_file = resolve_weights(args.init_from)
        except FileNotFoundError as e:
            raise SystemExit(f"hst train: --init-from: {e}") from None
        held = held_out_scene(args.init_from)
        if args.dataset == "eth_ucy" and held is not None and held != args.scene:
            raise SystemExit(f"hst train: --init-from {args.init_from} was trained with {held} held out, so its "
                             f"weights have seen the recordings of {args.scene}; a model for --scene {args.scene} "
                             "that starts from them would be scored on data it learnt from. Start from weights "
                             f"trained with {args.scene} held out (eth_ucy-{args.scene}), or from scratch")
        train_overrides["init_from"] = str(args.init_from)
        if args.config is None:  # the weights' own architecture, with any --set model overrides
            from ..models.hst.config import ABLATIONS, to_dict

            init_cfg = to_dict(read_model_config(init_file))
            if args.ablation:
                init_cfg.update(ABLATIONS[args.ablation])
    if rcp is not None:
        model_cfg, cfg = rcp.model, rcp.train
        on = f" (a model of {rcp.dataset}) on your recordings" if args.dataset != rcp.dataset else ""
        say(f"the recipe of {args.recipe}{on}: {cfg.max_steps} steps"
            + (f" or {cfg.max_minutes:g} min" if cfg.max_minutes else "") + f", seed {cfg.seed}; afterwards "
            f"`hst calibrate` chooses the spread on validation, as for the shipped model")
    elif saved is not None:
        changed = [f"{k}={v!r} (the run's: {saved[part].get(k)!r})"
                   for part, given in (("train", train_overrides), ("model", model_overrides))
                   for k, v in given.items() if k not in RESUME_MAY_CHANGE
                   and json.loads(json.dumps(v)) != saved[part].get(k)]
        if changed:
            raise SystemExit(f"hst train --resume continues {out} as it was configured; it cannot change "
                             f"{', '.join(changed)}. Drop them, or start a new run from its weights: --init-from "
                             f"{out} --out NEW_RUN")
        model_cfg = from_dict(saved["model"])
        budget = {k: train_overrides[k] for k in RESUME_MAY_CHANGE if k in train_overrides}
        cfg = train_config_from_dict({**saved["train"], **budget})
    else:
        file_train = {}
        if args.config is not None and Path(args.config).is_file():
            file_train = json.loads(Path(args.config).read_text()).pop("train", {})
        if args.init_from and args.config is None:
            model_cfg = from_dict({**init_cfg, **model_overrides})
        else:
            model_cfg = load_config(args.config or "eth_ucy", ablation=args.ablation, **model_overrides)
        if args.dataset in ("jrdb", "crowd"):
            file_train.setdefault("max_agents", 8)  # the authors' JRDB cap
        if args.init_from:  # a fine-tune: a short schedule unless one is named, not the authors' 100,000 steps
            short = {k: v for k, v in FINE_TUNE.items() if k not in file_train and k not in train_overrides}
            file_train.update(short)
            if short:
                said = {"max_steps": "{:g} steps", "lr": "a peak learning rate of {:g}"}
                say(f"fine-tuning {args.init_from}: {' at '.join(said[k].format(v) for k, v in short.items())} "
                    "(the short schedule of docs/training.md; --max-steps and --lr change it)")
        cfg = train_config_from_dict({**file_train, **train_overrides})
    if args.dataset == "eth_ucy":
        train_set, val_set = eth_ucy_datasets(args.data_root, args.scene, model_cfg, cfg)
        where = f"eth_ucy/{args.scene}"
    elif args.dataset == "jrdb":
        if not args.data_root:
            raise SystemExit("hst train --dataset jrdb: pass --data-root, the folder `hst data convert --format "
                             "jrdb` wrote")
        train_set, val_set = jrdb_datasets(args.data_root, model_cfg, cfg)
        where = f"jrdb ({args.data_root})"
    elif args.dataset == "crowd":
        if not args.data_root:
            raise SystemExit("hst train --dataset crowd: pass --data-root, the folder `hst data synth` wrote")
        train_set, val_set = crowd_datasets(args.data_root, model_cfg, cfg)
        where = f"the synthetic crowd ({args.data_root})"
    else:
        # by default on the grid the weights were trained on: fine-tuning, or a run resumed
        grid = args.resample
        if grid is None and args.init_from:
            grid = spec_dt(args.init_from)
        elif grid is None and args.resume:
            grid = saved.get("dt")
        train_set, val_set = table_datasets(args.train_files, args.val_files or [], model_cfg, cfg, args.dt, grid,
                                            split_jumps=bool(args.split_jumps))
        where = f"{len(recording_files(args.train_files))} recording(s)"
        if args.val_files:
            where += f" ({len(recording_files(args.val_files))} to validate on)"
            both = sorted({f.resolve() for f in recording_files(args.train_files)}
                          & {f.resolve() for f in recording_files(args.val_files)})
            if both:
                logging.getLogger("hstorch.train").warning(
                    "%s: among both the training and the validation recordings: the best checkpoint would be "
                    "chosen on data it trained on; validate on other recordings", ", ".join(map(str, both)))
    if train_set.dt:  # what the windows span: the step decides it, and a log's own step may surprise
        span = model_cfg.num_hist * train_set.dt, model_cfg.num_future * train_set.dt
        where += (f", steps of {train_set.dt:.4g} s ({model_cfg.num_hist} observed -> {model_cfg.num_future} "
                  f"predicted: {span[0]:.3g} s -> {span[1]:.3g} s)")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    batch = f"batch {cfg.batch_size}" + (f" on each of {world} processes ({cfg.batch_size * world} a step)"
                                         if world > 1 else "")
    say(f"training HST on {where}: {len(train_set)} train windows, "
        f"{val_set.num_scored if val_set else 0} val agents; {count(cfg.max_steps, 'step')} of {batch}"
        + (f", at most {cfg.max_minutes} min" if cfg.max_minutes else "") + f" -> {out}")
    steps = model_cfg.num_hist + model_cfg.num_future
    if len(train_set) < cfg.batch_size * world:  # before the run's folder is made
        named = f" in {', '.join(map(str, args.train_files))}" if args.dataset == "table" else ""
        raise SystemExit(f"hst train: {len(train_set)} training windows of {steps} steps{named}, fewer than one "
                         f"batch ({cfg.batch_size * world}): the recordings are too short or their tracks too broken "
                         "(a window needs an agent seen in its history and at one future step)")
    if val_set is None or not val_set.num_scored:
        named = f" ({steps} steps) in {', '.join(map(str, args.val_files))}" if args.val_files else ""
        say(f"no validation windows{named}: the model will be the last checkpoint (validation recordings, "
            "--val-files for tables, choose the best one)")
    import torch

    if torch.cuda.is_available():
        say("note: hst train runs on the CPU; this machine's GPU is not used")
    if (args.dataset == "table" and train_set.dt and not args.resume and args.resample is None
            and (note := short_horizon(model_cfg.num_future, train_set.dt))):
        say(note)
    if args.dataset == "table" and not args.resume and hasattr(train_set, "indices"):
        carried = [name for name, has in (("keypoints", any(ix.rec.has_keypoints for ix in train_set.indices)),
                                          ("head_yaw", any(ix.rec.has_head_yaw for ix in train_set.indices)))
                   if has and name not in model_cfg.features]
        if carried:
            say(f"note: your recordings carry {' and '.join(carried)}, which this model does not read (its "
                f"features: {', '.join(model_cfg.features)}); --config jrdb reads keypoints, and --set "
                "'features=[\"position\",\"keypoints\",\"head_yaw\"]' all three (docs/pose.md)")
    if model_cfg.attn_dropout > 0 and not args.resume:
        whose = ", the authors' setting" if model_cfg.attention_dropout is None else ""
        say(f"note: attention-weight dropout ({model_cfg.attn_dropout:g}{whose}) keeps attention off "
            "PyTorch's fused kernels: about 4x slower steps on a CPU and far more memory "
            "(benchmarks/train_speed.py); the shipped models trained with --set attention_dropout=0"
            + (f"; --recipe {TABLE_RECIPE} trains your recordings the way they were trained (the motion prior, "
               "docs/training.md)" if args.dataset == "table" and rcp is None and not args.init_from else ""))
    _clear_run(out, doomed)
    summary = train(model_cfg, cfg, train_set, val_set, out, resume=args.resume,
                    info={"dataset": args.dataset, "scene": args.scene,
                          "config": str(args.config or args.init_from or
                                        (f"recipe:{args.recipe}" if args.recipe else "eth_ucy")),
                          "ablation": args.ablation, "dt": train_set.dt, "data": _run_data(args)})
    if main_rank:
        best = summary["best_val"]
        val = f"best val {cfg.val_metric} {best:.4f}" if math.isfinite(best) else "no validation"
        by = summary.get("stopped_by")
        cut = "" if summary["step"] >= cfg.max_steps else \
            f" of {cfg.max_steps} ({by}; `hst train --resume --out {out}` continues it)" if by else \
            f" of {cfg.max_steps} (the --max-minutes budget)"
        if args.resume and not summary.get("steps_run") and summary["step"] >= cfg.max_steps:
            print(f"{out} had finished already ({cfg.max_steps} steps); to train it further start a new run from "
                  f"its weights: hst train --init-from {out} --out NEW_RUN")
        print(f"{'stopped' if by else 'done'}: step {summary['step']}{cut}, {val}, {summary['elapsed_s'] / 60:.1f} "
              f"min; checkpoints in {out / 'checkpoints'}")
        from ..train.checkpoint import MODEL_FILE, recorded_info

        best_file = out / "checkpoints" / "best" / MODEL_FILE
        if cfg.init_from and best_file.is_file() and recorded_info(best_file).get("step") == 0:
            print(f"note: no step beat the starting weights ({cfg.init_from}) on validation, so the best "
                  "checkpoint holds them unchanged; a lower --lr, fewer steps or more data may help")
        if by:  # the shell's code for a process a signal stopped
            return 128 + int(getattr(signal, by))
        print(_next_steps(args, out))
    return 0


def _next_steps(args: argparse.Namespace, out: Path) -> str:
    """What to run on a finished run: calibrate on its validation data (calibrate reads them from the run),
    then evaluate on held-out data."""
    if args.dataset == "table":
        ev = "--dataset table --files TEST_FILES"
    elif args.dataset == "eth_ucy":
        ev = f"--scene {args.scene} --split test --data-root {args.data_root}"
    else:
        ev = f"--dataset {args.dataset} --split test --data-root {args.data_root}"
    cal = out / "calibrated.safetensors"
    if args.dataset == "table" and not args.val_files:  # nothing of the run's own to calibrate on
        calibrate = (f"next: hst calibrate --checkpoint {out} --files VAL_FILES --cov-per-step --write {cal}"
                     "   # on recordings it did not train on")
    else:
        calibrate = (f"next: hst calibrate --checkpoint {out} --cov-per-step --write {cal}"
                     "   # on the run's validation data")
    return f"{calibrate}\n      hst eval --checkpoint {cal} {ev}"


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    t = sub.add_parser("train", help="train an HST model")
    t.add_argument("--config", help="a preset (jrdb, jrdb_challenge, eth_ucy) or a JSON file (default: eth_ucy; "
                   f"with --train-files, --recipe {TABLE_RECIPE}; with --init-from the config of those weights)")
    t.add_argument("--ablation", help="scene_transformer, no_fsa or no_interaction")
    t.add_argument("--recipe", metavar="PRETRAINED",
                   help="repeat how a shipped model was trained (its model config, schedule, augmentation and seed; "
                        "its scene unless --scene), e.g. eth_ucy-zara1; --set and the flags change single fields")
    t.add_argument("--dataset", choices=["eth_ucy", "table", "jrdb", "crowd"],
                   help="eth_ucy (leave-one-out; the default) or table (your recordings: --train-files, "
                        "--val-files); --resume takes the run's own, as it does --scene, --data-root, the files "
                        "and --dt / --resample")
    t.add_argument("--scene", help="the held-out ETH/UCY scene")
    t.add_argument("--data-root")
    t.add_argument("--train-files", nargs="+", help="recordings to train on, files or folders (--dataset table)")
    t.add_argument("--val-files", nargs="+", help="recordings to validate on, files or folders (--dataset table)")
    t.add_argument("--dt", type=positive(float), help="seconds per step of the recordings (default: inferred)")
    split_jumps_flag(t)
    t.add_argument("--resample", type=positive(float), metavar="DT",
                   help="--dataset table: put the recordings on a grid of DT seconds, the model's step (default: "
                        "the --init-from model's step, else each file's own; logs with timestamps on no grid "
                        "are resampled to their own step)")
    t.add_argument("--out", required=True, help="run folder: checkpoints, logs, run.json")
    t.add_argument("--max-steps", type=positive(int), help="steps (also the length of the cosine schedule)")
    t.add_argument("--max-minutes", type=float, help="wall-clock budget")
    t.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    t.add_argument("--overwrite", action="store_true",
                   help="start a new run in an --out that holds one, deleting its checkpoints and logs first")
    t.add_argument("--init-from", metavar="WEIGHTS",
                   help="start from these weights (pretrained name, run folder or model file) with a fresh "
                        "optimiser and schedule, e.g. to fine-tune eth_ucy-zara1 on your recordings")
    t.add_argument("--batch-size", type=positive(int))
    t.add_argument("--lr", type=positive(float))
    t.add_argument("--seed", type=int)
    t.add_argument("--mode-selection", choices=["agent", "scene", "agent_ade"],
                   help="the mode the loss trains: per agent by NLL (the authors), per scene, or per agent by "
                   "the closest mean")
    t.add_argument("--num-workers", type=int)
    t.add_argument("--val-every", type=int)
    t.add_argument("--checkpoint-minutes", type=float)
    t.add_argument("--bf16", action="store_true", help="bf16 autocast for the forward pass")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a model or training field")
    t.set_defaults(func=cmd_train)
