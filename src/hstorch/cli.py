"""The ``hst`` command."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from . import create_model, list_models
from ._summary import count, did_you_mean
from .data import eth_ucy
from .data.dataset import WindowDataset, collate_scenes
from .data.readers import READERS, quiet_jump_warning, read_on_grid, read_recording, recording_files
from .data.schema import DataFormatError, split_at_jumps
from .data.synthetic import make_demo_recording
from .data.windows import WindowSpec
from .eval.metrics import COVERAGE_LEVELS
from .eval.runner import average_results, evaluate, evaluate_parts, model_spec

ETH_UCY_HORIZONS = (1.2, 2.4, 3.6, 4.8)
TABLE_KEYS = ("min_ade", "min_fde", "ml_ade", "ml_fde", "nll")


def _model_kwargs(args: argparse.Namespace) -> dict:
    kw: dict = {}
    if args.model == "constant-velocity-sampled":
        kw["num_modes"] = args.num_modes
        kw["seed"] = args.seed
    return kw


def _format_table(rows: dict[str, dict], keys: tuple[str, ...] = TABLE_KEYS) -> str:
    """The metrics table; where some scored agents are not seen at the last predicted step (tracks that
    end early under score=future), an "at end" column says how many the FDEs count, and a line says why."""
    final = any(r.get("num_agents_final", r["num_agents_scored"]) != r["num_agents_scored"] for r in rows.values())
    head = ["", "agents", *(["at end"] if final else []), *keys]
    lines = [head]
    for name, r in rows.items():
        lines.append([name, str(r["num_agents_scored"]),
                      *([str(r.get("num_agents_final", r["num_agents_scored"]))] if final else []),
                      *(f"{r[k]:.3f}" if isinstance(r.get(k), float) and math.isfinite(r[k]) else "-"
                        for k in keys)])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    table = "\n".join("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(
        zip(line, widths, strict=True))) for line in lines)
    if final:
        fdes = " and ".join(k for k in keys if k.endswith("_fde")) or "the FDEs"
        table += (f"\nat end: the scored agents seen at the last predicted step, the only ones {fdes} count"
                  "\n(score=future: a scored agent's missing future steps are left out of the ADEs and NLL)")
    return table


def _table_grid(args: argparse.Namespace, model_dt: float | None, command: str) -> float | None:
    """The step to put table recordings on: the model's own (``--resample`` may only repeat it), else
    ``--resample``, else each file's own."""
    want = getattr(args, "resample", None)
    if model_dt is None:
        return want
    if want is not None and not math.isclose(want, model_dt, rel_tol=1e-9):
        raise SystemExit(f"hst {command}: --resample {want:g}: the model predicts steps of {model_dt:g} s, and "
                         "its windows are cut on that grid; drop --resample (the recordings are resampled to "
                         f"{model_dt:g} s)")
    return float(model_dt)


def _count(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def _positive(kind: type) -> Callable[[str], int | float]:
    """An argparse type: a number of ``kind`` above zero."""
    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a{'n integer' if kind is int else ' number'}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be above zero, got {text}")
        return value
    parse.__name__ = f"positive {kind.__name__}"
    return parse


def _unique_names(recs: list, paths: list[Path]) -> list[str]:
    """A row label per recording: its name, or its path where two recordings share a name."""
    names = [r.name for r in recs]
    return [str(p) if names.count(n) > 1 else n for n, p in zip(names, paths, strict=True)]


def _same_step(command: str, model_dts: dict[str, float | None], data_dt: float | None, where: str) -> None:
    """Refuse models trained on another step than a benchmark's recordings: their windows would span other
    seconds than the model learnt, and its scores would mean nothing (a table is resampled instead)."""
    for name, dt in model_dts.items():
        if dt is not None and data_dt is not None and not math.isclose(dt, data_dt, rel_tol=1e-6):
            raise SystemExit(f"hst {command}: {name} predicts steps of {dt:g} s, and {where} has steps of "
                             f"{data_dt:g} s; evaluate it on recordings of its own step (--dataset table resamples "
                             "them), or train one on this step")


def _near_robot_split(command: str, args: argparse.Namespace, model: object, spec: WindowSpec,
                      model_dts: dict[str, float | None], time_scale: float = 1.0) -> WindowDataset:
    """A split of converted JRDB or of the synthetic crowd (``args.dataset``) under the JRDB protocol (the
    7 m rule; the authors' keypoint subset with ``args.keypoint_subset``), checked against the models' step."""
    from .data import crowd
    from .data import jrdb_protocol as jp
    from .data.resample import stretch_time

    if not args.data_root:
        made_by = "hst data convert --format jrdb" if args.dataset == "jrdb" else "hst data synth"
        raise SystemExit(f"hst {command} --dataset {args.dataset}: pass --data-root, the folder `{made_by}` wrote")
    load = jp.load_split if args.dataset == "jrdb" else crowd.load_split
    recs = [stretch_time(r, time_scale) for r in load(args.data_root, args.split)]
    ds = WindowDataset(recs, model_spec(model, spec),
                       transform=jp.eval_transform(getattr(args, "keypoint_subset", False)))
    _same_step(command, model_dts, ds.dt, f"{args.dataset}/{args.split}")
    return ds


def _same_scene(command: str, specs: dict[str, str], scene: str) -> None:
    """Refuse weights trained with another ETH/UCY scene held out: under leave-one-out, ``scene``'s
    recordings are among their training data, so no split of it is held out from them."""
    from .train.checkpoint import held_out_scene

    for name, spec in specs.items():
        held = held_out_scene(spec)
        if held is not None and held != scene:
            raise SystemExit(f"hst {command}: {name} was trained with {held} held out, so the recordings of "
                             f"eth_ucy/{scene} are among its training data (eth_ucy/{held}/train holds them): "
                             f"its figures there would not be held-out results. Pass --scene {held}, or a model "
                             f"trained with {scene} held out (--pretrained eth_ucy-{scene}; --pretrained eth_ucy "
                             "for each scene's own)")


def _weights_dt(spec: str | None) -> float | None:
    """Seconds per step of a shipped model (``eth_ucy``: the five of them) or of a checkpoint, as its training
    recorded (None: unknown, or no weights)."""
    from .train.checkpoint import weights_dt

    if spec is None:
        return None
    return weights_dt("eth_ucy-zara1" if spec == "eth_ucy" else spec)


def cmd_eval(args: argparse.Namespace) -> int:
    from .data.resample import stretch_time
    from .models.hst.pretrained import load_pretrained

    model = None
    per_scene_models: dict[str, object] = {}
    if args.pretrained and args.checkpoint:
        raise SystemExit("hst eval: pass --checkpoint or --pretrained, not both")
    args.dataset = args.dataset or ("table" if args.files else "eth_ucy")
    if args.pretrained == "eth_ucy" and args.dataset != "eth_ucy":
        raise SystemExit(f"hst eval: --pretrained eth_ucy is five models, one per held-out ETH/UCY scene; on "
                         f"--dataset {args.dataset} name one of them, e.g. --pretrained eth_ucy-zara1 (`hst models`)")
    if args.scene is None:  # one model's own held-out scene; every scene for baselines and the five shipped
        from .train.checkpoint import held_out_scene

        single = args.checkpoint or (args.pretrained if args.pretrained != "eth_ucy" else None)
        args.scene = (held_out_scene(single) if single and args.dataset == "eth_ucy" else None) or "all"
    if args.pretrained:
        if args.pretrained == "eth_ucy":  # one shipped model per held-out scene
            scenes_wanted = eth_ucy.SCENES if args.scene == "all" else (args.scene,)
            per_scene_models = {s: load_pretrained(f"eth_ucy-{s}") for s in scenes_wanted}
            model = next(iter(per_scene_models.values()))
        else:
            model = load_pretrained(args.pretrained)
        args.model = f"hst (pretrained {args.pretrained})"
    elif args.checkpoint:
        from .train.checkpoint import load_model, resolve_checkpoint

        model = load_model(args.checkpoint)
        args.model = f"hst ({resolve_checkpoint(args.checkpoint)})"
    else:
        if args.model == "hst":
            raise SystemExit("hst eval: --model hst alone is an untrained network; pass its weights with "
                             "--checkpoint RUN or --pretrained NAME")
        model = create_model(args.model, **_model_kwargs(args))
    if args.k and args.k > model.num_modes:
        print(f"hst eval: --k {args.k} is more than the model's {model.num_modes} modes; scoring the best of "
              f"all {model.num_modes} (the table says k={model.num_modes})", file=sys.stderr)
    coverage = COVERAGE_LEVELS if args.coverage or args.reliability_plot else ()
    if args.reliability_plot:  # a bad image path refused now, not after the evaluation
        args.reliability_plot = _image_out("eval --reliability-plot", args.reliability_plot)
    model_dt = _weights_dt(args.pretrained or args.checkpoint)  # seconds per step the weights were trained on
    results = {}
    if args.dataset == "table":
        if not args.files:
            raise SystemExit("hst eval: --dataset table needs --files")
        cfg = getattr(model, "cfg", None)
        spec = WindowSpec(cfg.num_hist if cfg else args.num_hist, cfg.num_future if cfg else args.num_future,
                          stride=1, score=args.score or "future")
        grid = _table_grid(args, model_dt, "eval")
        recs = read_on_grid(args.files, dt=args.dt, resample=grid, split_jumps=args.split_jumps)
        ds = WindowDataset(recs, model_spec(model, spec))  # checks that the recordings share one dt
        bench = [f for f in recording_files(args.files) if f.suffix == ".txt" and f.parent.name in eth_ucy.SPLITS
                 and f.parent.parent.name in eth_ucy.SCENES]
        if bench and spec.score != eth_ucy.PROTOCOL.score:  # a figure that is not the benchmark's
            scene, split = bench[0].parent.parent.name, bench[0].parent.name
            print(f"note: {bench[0]} is an ETH/UCY benchmark file, scored here as your own recording (score="
                  f"{spec.score}: every agent with a future step). The benchmark's protocol (score="
                  f"{eth_ucy.PROTOCOL.score}): hst eval --dataset eth_ucy --scene {scene} --split {split} "
                  f"--data-root {bench[0].parent.parent.parent}", file=sys.stderr)
        if ds.dt and model_dt is None and args.resample is None and (note := _short_horizon(spec.num_future,
                                                                                              ds.dt)):
            print(note, file=sys.stderr)  # a baseline, with no step of its own (a model's is its own)
        if len(ds) == 0:
            raise SystemExit(f"hst eval: no window of {spec.num_hist + spec.num_future} steps with an agent to score "
                             f"(score={spec.score}) in {', '.join(map(str, args.files))}: the recordings are too "
                             "short or their tracks too broken")
        dt = ds.indices[0].rec.dt
        horizons = [h * dt for h in (3, 6, 9, 12) if h <= spec.num_future]
        if len(recs) > 1:  # a row per recording, then all of them pooled
            from torch.utils.data import Subset

            names = _unique_names(recs, recording_files(args.files))
            per_file, results["table"] = evaluate_parts(
                model, {n: Subset(ds, ds.windows_of(r)) for r, n in enumerate(names)},
                horizons, k=args.k, batch_size=args.batch_size, coverage=coverage)
            if args.online_cov_scale:  # each recording a robot's own, then pooled over scored positions
                online = {n: _online(args, model, WindowDataset([rec], ds.spec), n)
                          for rec, n in zip(recs, names, strict=True) if n in per_file}
                for n, o in online.items():
                    per_file[n].update(o)
                results["table"].update(_pooled_online(list(online.values())))
            if len(per_file) < len(recs):
                print(f"no window to score in {len(recs) - len(per_file)} of the {len(recs)} recordings: "
                      + ", ".join(n for n in names if n not in per_file))
        else:
            per_file = {}
            results["table"] = evaluate(model, ds, horizons, k=args.k, batch_size=args.batch_size, desc="table",
                                        coverage=coverage)
            if args.online_cov_scale:
                results["table"].update(_online(args, model, ds, "table"))
        scenes: tuple[str, ...] = ("table",)
        protocol = f"{spec.num_hist} observed -> {spec.num_future} predicted steps, dt={dt:.4g} s, score={spec.score}"
    elif args.dataset in ("jrdb", "crowd"):
        from .data import jrdb_protocol as jp

        spec = replace(jp.PROTOCOL, score=args.score or jp.PROTOCOL.score)
        ds = _near_robot_split("eval", args, model, spec, {args.model: model_dt})
        name = f"{args.dataset}-keypoint-subset" if args.keypoint_subset else args.dataset
        results[name] = evaluate(model, ds, jp.HORIZONS_S, k=args.k, batch_size=args.batch_size, desc=name,
                                 coverage=coverage)
        if args.online_cov_scale:
            results[name].update(_online(args, model, ds, name))
        scenes = (name,)
        protocol = "7 observed -> 12 predicted steps, dt=1/3 s, agents within 7 m of the robot" + (
            f", score={spec.score}" if spec.score != jp.PROTOCOL.score else "")
    else:
        root = Path(args.data_root or "")
        if not args.data_root or not root.is_dir():
            what = "is not a folder" if args.data_root else "(the ETH/UCY files) is needed"
            raise SystemExit(f"hst eval: --data-root {args.data_root or 'DIR'} {what}. Get the data with "
                             "`hst data download eth_ucy --to DIR`, then pass --data-root DIR")
        if args.time_scale != 1.0 and args.split == "test":
            raise SystemExit("hst eval: --time-scale stretches the recordings, a change of the protocol at test "
                             "time; the test split is scored as released. Use it on --split val (or train)")
        scenes = eth_ucy.SCENES if args.scene == "all" else (args.scene,)
        if (args.checkpoint or (args.pretrained and not per_scene_models)) and len(scenes) > 1:
            raise SystemExit("hst eval: one model is trained for one held-out scene; pass --scene "
                             "(or --pretrained eth_ucy for all five)")
        if args.checkpoint or (args.pretrained and not per_scene_models):
            _same_scene("eval", {args.model: args.pretrained or args.checkpoint}, scenes[0])
        for scene in scenes:
            recs = [stretch_time(r, args.time_scale) for r in eth_ucy.load_split(root, scene, args.split)]
            spec = replace(eth_ucy.PROTOCOL, score=args.score or eth_ucy.PROTOCOL.score)
            ds = WindowDataset(recs, model_spec(per_scene_models.get(scene, model), spec))
            _same_step("eval", {args.model: model_dt}, ds.dt,
                       f"eth_ucy/{scene}/{args.split}")
            results[scene] = evaluate(per_scene_models.get(scene, model), ds, ETH_UCY_HORIZONS, k=args.k,
                                      batch_size=args.batch_size, desc=f"{scene}/{args.split}", coverage=coverage)
            if args.online_cov_scale:
                results[scene].update(_online(args, per_scene_models.get(scene, model), ds, f"{scene}/{args.split}"))
        protocol = (f"{eth_ucy.PROTOCOL.num_hist} observed -> {eth_ucy.PROTOCOL.num_future} predicted steps, "
                    "dt=0.4 s" + (f", stretched x{args.time_scale:g} in time" if args.time_scale != 1.0 else "")
                    + (f", score={args.score}" if args.score not in (None, eth_ucy.PROTOCOL.score) else ""))
    rows = dict(results)
    if len(scenes) > 1:
        rows["average"] = average_results(results)
    if args.dataset == "table" and per_file:
        rows = {**per_file, "all (pooled)": rows["table"]}
    k = next(iter(results.values()))["k"]
    where = "your recordings" if args.dataset == "table" else f"{args.dataset}/{args.split}"
    print(f"{args.model} on {where} (k={k}, {protocol})")
    print(_format_table(rows, TABLE_KEYS + (("coverage_50", "coverage_90") if coverage else ())
                        + (ONLINE_KEYS if args.online_cov_scale else ())
                        + (("coverage_50_online", "coverage_90_online") if coverage and args.online_cov_scale
                           else ())))
    if args.online_cov_scale:
        print("nll_online: the NLL with every mode's covariances at each future step scaled by the factor that\n"
              "fitted the model's own earlier forecasts of the recording at that step best (replayed in time\n"
              "order: each window gets what the futures over by its current step told; not the benchmark's\n"
              "protocol); cov_scale_online: those factors at the recording's end, their geometric mean (the\n"
              "JSON has each step's); Predictor(..., online_cov_scale=True) serves them on a robot")
    if args.reliability_plot:
        from .viz import plot_reliability

        plot_reliability(rows, args.reliability_plot, title=f"{args.model} on {where}")
        print(f"wrote {args.reliability_plot}")
    if args.output_json:
        out = results[scenes[0]] if len(scenes) == 1 else {"scenes": results, "average": rows["average"]}
        if args.dataset == "table" and per_file:
            out = {**out, "files": per_file}
        horizons_s = (list(ETH_UCY_HORIZONS) if args.dataset == "eth_ucy" else
                      [1.0, 2.0, 3.0, 4.0] if args.dataset in ("jrdb", "crowd") else None)
        where_from = ({"scene": args.scene, "split": args.split} if args.dataset == "eth_ucy" else
                      {"paths": [str(p) for p in recording_files(args.files)]} if args.dataset == "table" else
                      {"split": args.split})  # a table has neither scene nor split
        meta = {"model": args.model, "dataset": args.dataset, **where_from, "score": spec.score,
                "time_scale": args.time_scale, "horizons_s": horizons_s}
        path = Path(args.output_json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**meta, **out}, indent=2) + "\n")
        print(f"wrote {path}")
    return 0


ONLINE_KEYS = ("nll_online", "cov_scale_online")


def _online(args: argparse.Namespace, model: object, ds: WindowDataset, desc: str) -> dict[str, float]:
    """``hst eval --online-cov-scale``: the NLL with the online covariance scale (``hstorch.eval.online``)."""
    from .eval.online import online_nll

    coverage = COVERAGE_LEVELS if args.coverage or args.reliability_plot else ()
    res = online_nll(model, ds, batch_size=args.batch_size, desc=f"{desc} (online)", coverage=coverage)
    return {k: v for k, v in res.items() if k != "nll"}


def _pooled_online(parts: list[dict[str, float]]) -> dict[str, float]:
    """The online figures of several recordings pooled: the NLL over all their scored positions."""
    import numpy as np

    n = sum(p["num_positions"] for p in parts)
    steps = np.exp(np.mean([np.log(p["cov_scale_online_steps"]) for p in parts], 0))  # geometric means
    pooled = [k for k in parts[0] if k == "nll_online" or k.startswith("coverage_")]  # per scored position
    return {**{k: sum(p[k] * p["num_positions"] for p in parts) / n for k in pooled},
            "cov_scale_online": float(np.exp(np.mean(np.log(steps)))), "cov_scale_online_steps": steps.tolist(),
            "num_positions": n}


def _steps_range(scales: object) -> str:
    """Per-step scales as "a at the first step .. b at the last"."""
    sc = list(scales)
    return f"{sc[0]:.3g}" if len(sc) == 1 else f"{sc[0]:.3g} at the first step .. {sc[-1]:.3g} at the last"


def _versions() -> str:
    import platform

    import torch

    from . import __version__

    return f"hst (hstorch) {__version__}, torch {torch.__version__}, Python {platform.python_version()}"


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
"""What ``hst train --resume`` may set anew: the budget and how it runs, nothing that changes the weights."""

RUN_DATA_ARGS = ("dataset", "scene", "data_root", "train_files", "val_files", "dt", "resample", "split_jumps")
"""The ``hst train`` flags that choose the data, kept in ``run.json`` so that ``--resume`` trains on the same."""
RESUME_DATA_FIXED = ("dataset", "scene", "dt", "resample", "split_jumps")
"""Of those, what ``--resume`` refuses to change (the paths may move: another machine, a copied folder)."""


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
"""What a training run writes in its folder (besides its lock)."""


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
    from .train.trainer import lock_holder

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


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from .models.hst import load_config
    from .models.hst.config import from_dict
    from .train.data import crowd_datasets, eth_ucy_datasets, jrdb_datasets, table_datasets
    from .train.trainer import TrainConfig, train, train_config_from_dict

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
    from .models.hst.config import HSTConfig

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
    if args.recipe:  # a shipped model's configs, then the command line's changes
        from .train.recipe import recipe

        clash = [flag for flag, v in (("--config", args.config), ("--init-from", args.init_from),
                                      ("--ablation", args.ablation)) if v]
        if clash:
            raise SystemExit(f"hst train --recipe: the recipe sets the model and the schedule; drop {', '.join(clash)}"
                             " (change single fields with --set KEY=VALUE)")
        try:
            rcp = recipe(args.recipe, model_overrides, train_overrides)
        except ValueError as e:
            raise SystemExit(f"hst train --recipe: {e}") from None
        if args.dataset is None:
            args.dataset = rcp.dataset
        elif args.dataset != rcp.dataset:
            raise SystemExit(f"hst train --recipe {args.recipe}: it trains on {rcp.dataset}, not "
                             f"--dataset {args.dataset}")
        if args.scene is None:
            args.scene = rcp.scene
    args.dataset = args.dataset or ("table" if args.train_files else "eth_ucy")  # recordings named: a table
    if args.dataset == "eth_ucy" and args.scene not in eth_ucy.SCENES:
        raise SystemExit(f"hst train: --scene must be one of {', '.join(eth_ucy.SCENES)}")
    if args.dataset == "eth_ucy" and not args.data_root:
        raise SystemExit("hst train: --dataset eth_ucy needs --data-root DIR")
    if args.dataset == "table" and not args.train_files:
        raise SystemExit("hst train: --dataset table needs --train-files")
    if args.init_from:
        from .train.checkpoint import held_out_scene, read_model_config, resolve_weights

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
            from .models.hst.config import ABLATIONS, to_dict

            init_cfg = to_dict(read_model_config(init_file))
            if args.ablation:
                init_cfg.update(ABLATIONS[args.ablation])
    if rcp is not None:
        model_cfg, cfg = rcp.model, rcp.train
        say(f"the recipe of {args.recipe}: {cfg.max_steps} steps"
            + (f" or {cfg.max_minutes:g} min" if cfg.max_minutes else "") + f", seed {cfg.seed}; afterwards "
            f"`hst calibrate --checkpoint {out}` chooses the spread on validation, as for the shipped model")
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
            grid = _weights_dt(args.init_from)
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
            and (note := _short_horizon(model_cfg.num_future, train_set.dt))):
        say(note)
    if model_cfg.attn_dropout > 0 and not args.resume:
        whose = ", the authors' setting" if model_cfg.attention_dropout is None else ""
        say(f"note: attention-weight dropout ({model_cfg.attn_dropout:g}{whose}) keeps attention off "
            "PyTorch's fused kernels: about 4x slower steps on a CPU and far more memory "
            "(benchmarks/train_speed.py); the shipped models trained with --set attention_dropout=0")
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
        from .train.checkpoint import MODEL_FILE, recorded_info

        best_file = out / "checkpoints" / "best" / MODEL_FILE
        if cfg.init_from and best_file.is_file() and recorded_info(best_file).get("step") == 0:
            print(f"note: no step beat the starting weights ({cfg.init_from}) on validation, so the best "
                  "checkpoint holds them unchanged; a lower --lr, fewer steps or more data may help")
        if by:  # the shell's code for a process a signal stopped
            return 128 + int(getattr(signal, by))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .viz import plot_predictions

    out = Path(args.out)
    rec = make_demo_recording(seed=args.seed)
    spec = WindowSpec(num_hist=8, num_future=12, stride=1, score="full")
    ds = WindowDataset([rec], spec)
    models = {f"hst ({args.pretrained})": create_model("hst", pretrained=args.pretrained),
              "constant-velocity": create_model("constant-velocity"),
              "constant-velocity-sampled": create_model("constant-velocity-sampled", seed=args.seed)}
    results = {name: evaluate(m, ds, (1.2, 4.8), batch_size=64, progress=False) for name, m in models.items()}
    print(f"demo scene: {rec.tracks['agent_id'].nunique()} people, {len(ds)} windows, "
          f"{ds.num_scored} scored agent-windows (8 observed -> 12 predicted steps, dt={rec.dt} s)")
    print(_format_table(results))
    # plot the window with the most scored agents
    best = max(range(len(ds)), key=lambda i: int(ds.scene(i).score_mask.sum()))
    batch = collate_scenes([ds.scene(best)])
    png = plot_predictions(batch, {n: m.forecast(batch) for n, m in models.items()}, out / "demo.png",
                           title="hst demo: synthetic crossing scene (history solid, ground truth dashed black, "
                                 "modes thin, most likely mode thick)")
    rec.to_parquet(out / "demo_recording.parquet")
    (out / "demo_metrics.json").write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {png}, {out / 'demo_metrics.json'} and {out / 'demo_recording.parquet'}")
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    """The registered models, then each shipped HST with what it was trained for and its validation figures."""
    from safetensors import safe_open

    from .models.hst.pretrained import list_pretrained, pretrained_info, pretrained_path
    from .train.checkpoint import read_model_config

    print(f"models (hst eval --model NAME): {', '.join(list_models())}")
    rows = []
    for name in list_pretrained():
        info, path = pretrained_info(name), pretrained_path(name)
        cfg = read_model_config(path)
        with safe_open(str(path), framework="pt") as f:
            numbers = sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys())  # weights and buffers
        cal = info.get("calibration") or {}  # the shipped weights on the whole validation split
        val = {k: cal[k]["chosen"] for k in ("min_ade", "min_fde") if isinstance(cal.get(k), dict)} \
            or info.get("val") or {}
        rows.append((name, info.get("dataset", ""), info.get("scene") or "", f"{info.get('dt', 0):g}",
                     f"{cfg.num_hist}->{cfg.num_future}", str(cfg.num_modes), f"{numbers / 1e3:.0f}k",
                     f"{path.stat().st_size / 1e6:.1f}",
                     f"{val['min_ade']:.3f}/{val['min_fde']:.3f}" if "min_ade" in val else "",
                     f"{info['train_minutes']:g}" if "train_minutes" in info else ""))
    head = ("pretrained", "dataset", "held out", "dt s", "steps", "modes", "numbers", "MB", "val minADE/FDE",
            "train min")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    print("\nshipped weights (hst eval --pretrained NAME, Predictor.from_pretrained(NAME); test figures and "
          "how they were trained: docs/results.md):")
    for r in [head, *rows]:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return 0


def cmd_convert_jrdb(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .data.jrdb_convert import check_files, convert_scene, test_scenes, train_scenes

    if not (args.root or args.input):
        raise SystemExit("hst data convert --format jrdb: pass --root, the JRDB folder (train_dataset/, "
                         "test_dataset/; see docs/jrdb.md)")
    root, out = Path(args.root or args.input), Path(args.out)
    scenes = [(s, "train") for s in train_scenes(root)] + [(s, "test") for s in test_scenes(root)]
    if not scenes:
        raise SystemExit(f"hst data convert --format jrdb: {root} holds no train_dataset/labels/labels_3d/*.json "
                         "and no test_dataset/images/image_0/<scene>/ (see docs/jrdb.md for the layout)")
    for note in check_files(root, scenes, args.tracker, from_detections=not args.from_labels):
        print(f"note: {note}")
    for scene, split in tqdm(scenes, desc="jrdb", unit="scene"):
        for rec in convert_scene(root, scene, split, tracker=args.tracker, from_detections=not args.from_labels,
                                 max_distance=args.max_distance, pointclouds=args.pointclouds,
                                 pointcloud_every=args.pointcloud_every):
            rec.to_parquet(out / split / f"{rec.name}.parquet")
    print(f"{root} -> {out}: {sum(s == 'train' for _, s in scenes)} train and {sum(s == 'test' for _, s in scenes)} "
          "test scenes, 5 phase streams each at 3 Hz")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    if args.format == "jrdb":
        return cmd_convert_jrdb(args)
    if args.input is None:
        raise SystemExit("hst data convert: name the file or folder to convert")
    src, out = Path(args.input), Path(args.out)
    if out.is_file() and out.suffix != ".parquet":
        raise SystemExit(f"hst data convert: --out {out} is a file; name a folder, or a .parquet file for one input")
    if src.is_dir():
        if out.suffix == ".parquet":
            raise SystemExit(f"hst data convert: {src} is a folder; --out names the folder its Parquet files go to")
        try:
            files = recording_files([src], args.format)
        except FileNotFoundError as e:
            raise SystemExit(f"hst data convert: {e}") from None
        # an output folder inside the input folder: what an earlier run wrote there is no input
        files = [p for p in files if not p.resolve().is_relative_to(out.resolve())] or files
        targets = [(p, out / p.relative_to(src).with_suffix(".parquet")) for p in files]
    elif src.is_file():
        targets = [(src, out if out.suffix == ".parquet" else out / f"{src.stem}.parquet")]
    else:
        raise SystemExit(f"hst data convert: {src}: no such file or folder")
    sources: dict[Path, Path] = {}
    for path, dest in targets:  # before anything is written: no input overwritten, no output written twice
        if dest.resolve() == path.resolve():
            raise SystemExit(f"hst data convert: {path} would be written over itself; pass another --out")
        if dest.resolve() in sources:
            raise SystemExit(f"hst data convert: {sources[dest.resolve()]} and {path} would both be written to "
                             f"{dest}; convert them to separate --out folders")
        sources[dest.resolve()] = path
    failed: list[Path] = []
    for path, dest in targets:
        try:
            with quiet_jump_warning(args.split_jumps):  # the jumps are cut below and counted
                rec = read_recording(path, format=args.format, dt=args.dt, time_unit=args.time_unit)
            cuts = 0
            if args.split_jumps:  # before resampling, which would interpolate across a jump
                tracks, cuts = split_at_jumps(rec.tracks)
                rec = replace(rec, tracks=tracks)
            if args.resample is not None or (rec.num_rows and not rec.on_grid()):
                from .data.resample import to_grid

                grid = to_grid(rec, args.resample)  # irregular timestamps: onto the median gap within tracks
                if grid.tracks is not rec.tracks:  # resampled, not kept or relabelled
                    grid.meta["dt_source"] = f"resampled from {grid.meta['resampled_from_dt']:g} s"
                rec = grid
        except (DataFormatError, ValueError) as e:  # one bad log of a folder: the others are still converted
            if len(targets) == 1:
                raise
            print(f"hst data convert: error: {e}", file=sys.stderr)
            failed.append(path)
            continue
        rec.to_parquet(dest)
        print(f"{path} -> {dest}: {count(rec.num_rows, 'row')}, {count(rec.tracks['agent_id'].nunique(), 'agent')}, "
              f"dt={f'{rec.dt:.6g}' if rec.dt else 'unknown'} s ({rec.meta.get('dt_source', '')})"
              + (f"; cut {count(cuts, 'jump')} (a track's rows from its k-th jump on: id <id>~k)" if cuts else ""))
    if failed:
        raise SystemExit(f"hst data convert: converted {len(targets) - len(failed)} of {count(len(targets), 'file')}; "
                         f"{len(failed)} could not be read (the errors above), nothing written for them: "
                         + ", ".join(map(str, failed)))
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from .data.crowd import SPLITS, CrowdConfig, write_benchmark

    splits = dict(SPLITS)
    for name, n in (("train", args.train), ("val", args.val), ("test", args.test)):
        if n is not None:
            splits[name] = n
    if not sum(splits.values()):
        raise SystemExit("hst data synth: --train, --val and --test are all 0: nothing to write")
    cfg = CrowdConfig(duration_s=args.minutes * 60.0)
    written = write_benchmark(args.out, seed=args.seed, cfg=cfg, splits=splits)
    for split, files in written.items():
        print(f"{split}: {len(files)} recording(s) of {args.minutes:g} min in {Path(args.out) / split}")
    print(f"train on it with `hst train --config jrdb --dataset crowd --data-root {args.out} --out RUN "
          "--max-steps 1600 --max-minutes 40` (docs/crowd.md has the settings of its results)")
    return 0


def _model_specs(pairs: list[str]) -> dict[str, str]:
    """``NAME=MODEL`` pairs (or bare ``MODEL``, named by itself) as ``{name: model spec}``."""
    out = {}
    for pair in pairs:
        name, _, spec = pair.rpartition("=")
        out[name or spec] = spec
    return out


def _named_models(pairs: list[str]) -> dict[str, object]:
    from .eval.studies import load_forecaster

    return {name: load_forecaster(spec) for name, spec in _model_specs(pairs).items()}


def _study_data(args: argparse.Namespace, models: dict[str, object]
                ) -> tuple[list, WindowSpec, object, tuple[float, ...]]:
    """Recordings, window spec, base transform and scored horizons (s) of a study's dataset."""
    args.dataset = args.dataset or ("table" if args.files else "crowd")
    from .data import crowd
    from .data import jrdb_protocol as jp
    from .eval.studies import model_dt

    if args.dataset == "table":
        if not args.files:
            raise SystemExit("hst study --dataset table: pass --files, your recordings")
        hst = {name: m.cfg for name, m in models.items() if getattr(m, "cfg", None) is not None}
        steps = {(c.num_hist, c.num_future) for c in hst.values()}
        dts = {name: dt for name, dt in ((n, model_dt(spec)) for n, spec in _model_specs(args.model).items())
               if dt is not None}
        if len(steps) > 1 or len({round(d, 9) for d in dts.values()}) > 1:
            raise SystemExit("hst study: the HST models read different windows (" + ", ".join(
                f"{n}: {c.num_hist} + {c.num_future} steps of {dts.get(n, '?')} s" for n, c in hst.items())
                + "); compare models of one step and window on one table")
        H, F = steps.pop() if steps else (args.num_hist, args.num_future)
        grid = _table_grid(args, next(iter(dts.values()), None), "study")
        recs = read_on_grid(args.files, resample=grid, split_jumps=args.split_jumps)
        dt = float(recs[0].dt)
        return recs, WindowSpec(H, F, stride=1, score="future"), None, tuple(h * dt for h in (3, 6, 9, 12) if h <= F)
    if not args.data_root:
        made_by = {"jrdb": "hst data convert --format jrdb", "crowd": "hst data synth",
                   "eth_ucy": "hst data download eth_ucy"}[args.dataset]
        raise SystemExit(f"hst study --dataset {args.dataset}: pass --data-root, the folder `{made_by}` wrote")
    dts = {name: model_dt(spec) for name, spec in _model_specs(args.model).items()}
    if args.dataset == "eth_ucy":
        from .eval.studies import resolve_spec
        from .train.checkpoint import held_out_scene

        weights = {n: r[1] for n, r in ((n, resolve_spec(spec)) for n, spec in _model_specs(args.model).items())
                   if r[0] != "baseline"}
        held = {held_out_scene(w) for w in weights.values()} - {None}
        if not args.scene and len(held) == 1:  # the models' own held-out scene
            args.scene = held.pop()
        if not args.scene:
            raise SystemExit(f"hst study --dataset eth_ucy: pass --scene ({', '.join(eth_ucy.SCENES)}), the "
                             "held-out scene whose split to study")
        _same_scene("study", weights, args.scene)
        recs = eth_ucy.load_split(args.data_root, args.scene, args.split)
        _same_step("study", dts, recs[0].dt if recs else None, f"eth_ucy/{args.scene}/{args.split}")
        return recs, eth_ucy.PROTOCOL, None, ETH_UCY_HORIZONS
    load = jp.load_split if args.dataset == "jrdb" else crowd.load_split
    recs = load(args.data_root, args.split)
    _same_step("study", dts, next((float(r.dt) for r in recs if len(r.tracks)), None), f"{args.dataset}/{args.split}")
    return recs, jp.PROTOCOL, jp.eval_transform(args.keypoint_subset), jp.HORIZONS_S


def cmd_study_history(args: argparse.Namespace) -> int:
    from .eval.studies import history_study, study_table, write_history_study

    models = _named_models(args.model)
    recs, spec, base, horizons = _study_data(args, models)
    results = history_study(models, recs, spec, base, horizons_s=horizons, batch_size=args.batch_size,
                            every=args.every)
    paths = write_history_study(results, args.out, dt=float(recs[0].dt), meta={
        "dataset": args.dataset, "models": args.model, "every": args.every,
        **({"files": [str(f) for f in args.files]} if args.dataset == "table" else
           {"split": args.split, "data_root": str(args.data_root)}),
        **({"scene": args.scene} if args.dataset == "eth_ucy" else {})})
    print(study_table(results))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def cmd_study_modes(args: argparse.Namespace) -> int:
    import torch

    from .data.transforms import Compose, ObservedSteps
    from .eval.studies import plot_modes

    out = _image_out("study modes --out", args.out)
    models = _named_models(args.model)
    recs, spec, base, _ = _study_data(args, models)
    if args.observed is not None and args.observed > spec.num_hist:
        raise SystemExit(f"hst study modes: --observed {args.observed}: the windows observe {spec.num_hist} steps")
    ts = Compose([t for t in (base, ObservedSteps(args.observed) if args.observed else None) if t is not None])
    ds = WindowDataset(recs, spec, transform=ts)
    with torch.no_grad():
        path = plot_modes(models, ds, out, index=args.window,
                          title=(", ".join(Path(f).name for f in args.files) if args.dataset == "table" else
                                 f"{args.dataset}/{args.scene + '/' if args.dataset == 'eth_ucy' else ''}{args.split}")
                          + (f", {args.observed} observed step(s)" if args.observed else ""))
    print(f"wrote {path}")
    return 0


def _image_out(what: str, path: str | Path) -> Path:
    """An image file to write (:func:`hstorch.viz.image_path`), or the command's refusal."""
    from .viz import image_path

    try:
        return image_path(path)
    except ValueError as e:
        raise SystemExit(f"hst {what}: {e}") from None


def _not_over_input(cmd: str, source: str | Path, out: str | Path) -> None:
    """Refuse an output path that is the command's input file (it would be lost)."""
    if Path(out).resolve() == Path(source).resolve():
        raise SystemExit(f"hst {cmd}: --out {out} is the input file itself, which would be lost; name another file")


def cmd_pose(args: argparse.Namespace) -> int:
    _not_over_input("pose", args.tracks, args.out)
    from .pose.extract import PoseUnavailableError

    partial = Path(f"{args.out}.partial.npz")  # what a run stopped part way estimated: the next one goes on
    try:
        from .pose.tracks import add_keypoints

        rec = add_keypoints(args.tracks, args.images, camera=args.camera, min_confidence=args.min_confidence,
                            dt=args.dt, resume=partial, box_margin=args.box_margin)
    except PoseUnavailableError as e:
        raise SystemExit(f"hst pose: {e}") from None
    except KeyboardInterrupt:
        if partial.is_file():
            print(f"\nhst pose: stopped; the crops estimated so far are kept in {partial}: the same command "
                  "goes on from there", file=sys.stderr)
        return 130
    out = rec.to_parquet(args.out)
    partial.unlink(missing_ok=True)
    info = rec.meta["pose"]
    n = info["kept"]
    kept = f"; the table's own keypoints or head yaw kept at {n} other row{'s' * (n != 1)}" if n else ""
    print(f"{args.tracks}: keypoints for {info['found']} of {info['estimated']} crops "
          f"({rec.num_rows} rows{kept}) -> {out}")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    try:
        dest = eth_ucy.download(args.to, base_url=args.base_url)
    except ConnectionError as e:
        print(f"hst data download: {e}", file=sys.stderr)
        return 1
    print(f"ETH/UCY files are in {dest}; use --data-root {dest}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .deploy.export import export_aoti, export_onnx, export_torchscript
    from .models.hst.pretrained import load_pretrained, pretrained_dt
    from .train.checkpoint import load_model, recorded_dt, resolve_checkpoint

    if bool(args.pretrained) == bool(args.checkpoint):
        raise SystemExit("hst export: pass exactly one of --checkpoint or --pretrained")
    if args.checkpoint:
        _not_over_input("export", resolve_checkpoint(args.checkpoint), args.out)
    model = load_pretrained(args.pretrained) if args.pretrained else load_model(resolve_checkpoint(args.checkpoint))
    suffix = Path(args.out).suffix
    fmt = args.format or {".onnx": "onnx", ".pt2": "aoti"}.get(suffix, "torchscript")
    if args.bf16:
        if fmt == "onnx":
            raise SystemExit("hst export: --bf16 is for --format torchscript or aoti; the ONNX export "
                             "stays float32")
        model.to_bfloat16()
    dt = pretrained_dt(args.pretrained) if args.pretrained else recorded_dt(resolve_checkpoint(args.checkpoint))
    if fmt == "aoti":
        print(f"compiling with AOTInductor (a minute or two) -> {args.out}", file=sys.stderr)
        path = export_aoti(model, args.out, dt=dt)
    else:
        path = export_onnx(model, args.out, dt=dt) if fmt == "onnx" else export_torchscript(model, args.out, dt=dt)
    inputs = ", ".join(["history [B, A, H, 2]"] + [f for f in ("keypoints", "head_yaw") if f in model.cfg.features])
    steps = f"H = {model.cfg.num_hist} steps" + (f" of {dt:g} s" if dt else " (the model's step is not recorded)")
    print(f"{fmt}: {path} ({path.stat().st_size / 1e6:.1f} MB); inputs {inputs} ({steps}, the last one now, NaN "
          f"= missing); outputs means, scale_tril, logits of {model.cfg.num_future} steps (docs/deploy.md)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .deploy.predictor import Predictor
    from .deploy.replay import replay

    if sum(map(bool, (args.pretrained, args.checkpoint, args.aoti))) != 1:
        raise SystemExit("hst replay: pass exactly one of --checkpoint, --pretrained or --aoti")
    if args.period is not None and args.every != 1:  # before loading anything
        raise SystemExit("hst replay: pass --every or --period, not both")
    kw = {"max_agents": args.max_agents, "max_gap": args.max_gap, "online_cov_scale": args.online_cov_scale}
    if args.aoti:  # what the robot runs: the compiled package
        try:
            predictor = Predictor.from_aoti(args.aoti, dt=args.model_dt, **kw)
        except (FileNotFoundError, ValueError, RuntimeError) as e:
            raise SystemExit(f"hst replay --aoti: {e}") from None
    elif args.pretrained:
        predictor = Predictor.from_pretrained(args.pretrained, **kw)
    else:
        predictor = Predictor.from_checkpoint(args.checkpoint, dt=args.model_dt, **kw)
    rec = read_recording(args.recording, dt=args.dt)
    res = replay(rec, predictor, args.out, every=args.every, gif_frames=args.gif_frames, occupancy=args.occupancy,
                 period=args.period, modes=args.modes,
                 model_name=str(args.pretrained or args.checkpoint or args.aoti))
    import numpy as np

    ms = res.predict_ms
    step = f"{rec.dt:.4g} s" if rec.dt else "unknown: a single frame"
    print(f"replayed {res.frames} frames of {rec.name} (dt {step}; model dt {predictor.dt:g} s); "
          f"{len(ms)} predictions, predict() median {np.median(ms):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms"
          + (f"; {count(predictor.jumps, 'track')} jumped (id switches?) and started a new history there"
             if predictor.jumps else "")
          + (f"; online covariance scale at the end {_steps_range(predictor.calibration.scale)} (from "
             f"{predictor.calibration.points.sum():.0f} scored positions)" if predictor.calibration else ""))
    print(f"wrote {res.predictions}, {res.summary}" + (f", {res.animation}" if res.animation else "")
          + (f", {res.cov_scales}, {res.cov_scale_plot}" if res.cov_scales else ""))
    return 0


def _run_data_defaults(args: argparse.Namespace, record: dict) -> None:
    """``hst calibrate`` on a run of ``hst train``: the dataset, data folder and validation (or, with
    ``--split train``, training) recordings it trained on, where the command line names none."""
    data, trained_on = record.get("data") or {}, record.get("dataset")
    if args.dataset is None and args.files:
        args.dataset = "table"
    if args.dataset is None:
        args.dataset = trained_on or "eth_ucy"
    if args.dataset == trained_on == "table" and not args.files:
        files = data.get("val_files" if args.split == "val" else "train_files")
        if files:
            print(f"on the run's {'validation' if args.split == 'val' else 'training'} recordings: "
                  f"{', '.join(Path(f).name for f in files)}")
            args.files = files
    if args.dataset == trained_on and args.dt is None:
        args.dt = data.get("dt")
    if args.dataset == trained_on and args.dataset in ("eth_ucy", "jrdb", "crowd") and not args.data_root:
        args.data_root = data.get("data_root")


def cmd_calibrate(args: argparse.Namespace) -> int:
    from torch.utils.data import Subset

    from .data.resample import stretch_time
    from .eval.calibrate import DEFAULT_GRID, choose_spread, cov_scan, spread_scan, widen_scan
    from .models.hst.config import cov_level, cov_scales
    from .models.hst.pretrained import pretrained_info, pretrained_path
    from .train.checkpoint import CONFIG_FILE, load_model, resolve_checkpoint, write_with_config

    if bool(args.pretrained) == bool(args.checkpoint):
        raise SystemExit("hst calibrate: pass --checkpoint or --pretrained (one of them)")
    if args.pretrained:  # how it was trained: the package's index, or the run's config.json
        src, record = pretrained_path(args.pretrained), pretrained_info(args.pretrained)
    else:
        src = resolve_checkpoint(args.checkpoint)
        info = src.parent / CONFIG_FILE
        record = json.loads(info.read_text()) if info.is_file() else {}
    train_cfg = record.get("train") or {}
    if args.from_online:
        return _bake_online_scales(args, src, record)
    _run_data_defaults(args, record)
    model = load_model(src)
    model_dt = _weights_dt(args.pretrained or args.checkpoint)
    if args.dataset == "table":
        if not args.files:
            raise SystemExit("hst calibrate --dataset table: pass --files, your validation recordings")
        spec = WindowSpec(model.cfg.num_hist, model.cfg.num_future, stride=1, score="future")
        grid = _table_grid(args, model_dt, "calibrate")
        ds = WindowDataset(read_on_grid(args.files, dt=args.dt, resample=grid, split_jumps=args.split_jumps),
                           model_spec(model, spec))
        where = f"{len(recording_files(args.files))} recording(s)"
    elif args.dataset in ("jrdb", "crowd"):
        from .data import jrdb_protocol as jp

        ts = args.time_scale if args.time_scale is not None else float(train_cfg.get("val_time_scale", 1.0))
        ds = _near_robot_split("calibrate", args, model, jp.PROTOCOL,
                               {str(args.pretrained or args.checkpoint): model_dt}, ts)
        where = f"{args.dataset}/{args.split}" + (f", stretched x{ts:g} in time" if ts != 1.0 else "")
    else:
        root = Path(args.data_root or "")
        if not args.data_root or not root.is_dir():
            what = "is not" if args.data_root else "is needed:"
            raise SystemExit(f"hst calibrate: --data-root {args.data_root or 'DIR'} {what} a folder with "
                             "<scene>/<train|val|test>/*.txt")
        scene = args.scene or record.get("scene")
        if scene is None:
            raise SystemExit("hst calibrate: pass --scene, the held-out scene the model was trained for")
        _same_scene("calibrate", {str(args.pretrained or args.checkpoint): args.pretrained or args.checkpoint},
                    scene)
        ts = args.time_scale if args.time_scale is not None else float(train_cfg.get("val_time_scale", 1.0))
        ds = WindowDataset([stretch_time(r, ts) for r in eth_ucy.load_split(root, scene, args.split)],
                           model_spec(model, eth_ucy.PROTOCOL))
        _same_step("calibrate", {str(args.pretrained or args.checkpoint): model_dt}, ds.dt,
                   f"eth_ucy/{scene}/{args.split}")
        where = f"eth_ucy/{scene}/{args.split}" + (f", stretched x{ts:g} in time" if ts != 1.0 else "")
    if args.every > 1:
        ds = Subset(ds, range(0, len(ds), args.every))
        where += f", one window in {args.every}"
    def calibrate(scan_fn, user_grid, keep, tolerance, key, what, label, columns):  # noqa: ANN001, ANN202
        """Scan (the caller's grid, or the default one widened at an edge), choose, print the table."""
        grid = sorted({float(s) for s in (user_grid or DEFAULT_GRID)} | {keep})
        scan, widened = (scan_fn(grid), False) if user_grid else widen_scan(scan_fn, grid, key=key)
        best = choose_spread(scan, keep=keep, tolerance=tolerance, key=key)
        print(what(next(iter(scan.values()))))
        if widened:
            print(f"(the best of {DEFAULT_GRID[0]:g} to {DEFAULT_GRID[-1]:g} was at the range's edge: scanned "
                  f"{min(scan):g} to {max(scan):g})")
        print("  ".join(f"{c:>7}" for c in (label, *columns)))
        for s, r in scan.items():
            mark = "  <- chosen" if s == best else ("  (the model's)" if s == keep else "")
            print(f"{s:7.3g}  " + "  ".join(f"{r[k]:7.4f}" for k in columns.values()) + mark)
        return scan, best

    if len(ds) == 0:
        raise SystemExit(f"hst calibrate: no window of {model.cfg.num_hist + model.cfg.num_future} steps to "
                         f"calibrate on in {where}{': ' + ', '.join(map(str, args.files)) if args.files else ''}")
    if args.cov_keep_level and not args.cov_per_step:
        raise SystemExit("hst calibrate: --cov-keep-level keeps the covariances' level and changes their shape "
                         "per future step: it needs --cov-per-step")
    keep, keep_cov = model.cfg.mode_spread, cov_level(model.cfg)  # a scale per step: their geometric mean
    if model.cfg.anchor == "origin":  # its means are no offsets from an anchor: nothing for a spread to scale
        if args.grid:
            raise SystemExit("hst calibrate: --grid scans the mode spread, which scales the modes' offsets from "
                             "an anchor; this model has anchor='origin' (no anchor). Leave --grid out")
        print(f"{src}: anchor='origin', so there is no mode spread to choose (it stays {keep:g}); the "
              "covariance scale only")
        scan, best = {}, keep
    else:
        scan, best = calibrate(
            lambda g: spread_scan(model, ds, g, batch_size=args.batch_size), args.grid, keep, args.tolerance,
            "min_ade", lambda r: f"mode spread of {src} on {where} ({r['num_agents_scored']} agents scored; the "
                                 f"model's own spread: {keep:g})", "spread", {"minADE": "min_ade", "minFDE": "min_fde"})
    # then the covariances, by the NLL, with the means at the chosen spread: their level (one scale for all
    # steps; a model with one per step keeps their ratios), then with --cov-per-step each step's
    stepped = isinstance(model.cfg.cov_scale, tuple)
    own_scales = cov_scales(model.cfg)
    if args.cov_keep_level:
        cscan, cbest = {}, keep_cov
        print(f"covariance level kept: {keep_cov:g} (--cov-keep-level)")
    else:
        cscan, cbest = calibrate(
            lambda g: cov_scan(model, ds, g, spread=best, batch_size=args.batch_size), args.cov_grid, keep_cov,
            args.cov_tolerance, "nll",
            lambda r: f"covariance {'level' if stepped else 'scale'} at spread {best:g} ({r['num_steps_scored']} "
                      f"agent-steps scored; the model's own: {keep_cov:g}"
                      + (", the geometric mean of its scales per step" if stepped else "") + ")",
            "level" if stepped else "scale", {"NLL": "nll"})
    chosen_cov: float | tuple[float, ...] = (
        tuple(cbest * s / keep_cov for s in own_scales) if stepped else cbest)
    steps_json = None
    if args.cov_per_step:
        chosen_cov, steps_json = _calibrate_per_step(model, ds, best, cbest, own_scales, args.batch_size)
    if args.output_json:
        Path(args.output_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output_json).write_text(json.dumps(
            {"model": str(src), "data": where, "own": keep, "chosen": best,
             "scan": {str(s): r for s, r in scan.items()},
             "cov_own": keep_cov, "cov_chosen": cbest, "cov_scan": {str(s): r for s, r in cscan.items()},
             **({"cov_steps": steps_json} if steps_json else {})},
            indent=2) + "\n")
    said = f"mode_spread {best:g}, cov_scale {_cov_text(chosen_cov)}"
    if args.write:
        kept = {k: record[k] for k in ("dt", "dataset", "scene") if record.get(k) is not None}  # stands alone
        out = write_with_config(src, Path(args.write), model.cfg.replace(mode_spread=best, cov_scale=chosen_cov),
                                {**kept, "calibrated_on": where})
        print(f"wrote {out} ({said})")
    else:  # the scan alone changes nothing: say how to use what it chose
        print(f"chosen: {said}. Nothing was written: pass --write FILE for a "
              "model file with them (for hst eval --checkpoint FILE, hst export and the Predictor)")
    return 0


def _bake_online_scales(args: argparse.Namespace, src: Path, record: dict) -> int:
    """``hst calibrate --from-online FILE``: the model's covariance scales times the factors a Predictor
    learnt online (``hst replay --online-cov-scale``'s summary.json, or an ``OnlineCovScale.state_dict()``
    saved as JSON), written with ``--write``: an export of it (ONNX, AOTInductor) carries the place's scales."""
    import numpy as np

    from .eval.online import OnlineCovScale
    from .models.hst.config import cov_scales
    from .train.checkpoint import read_model_config, write_with_config

    chosen = [a for a in ("dataset", "scene", "files", "data_root", "time_scale", "dt", "resample", "grid",
                          "cov_grid", "split_jumps", "output_json") if getattr(args, a, None)]
    chosen += [f for f in ("cov_per_step", "cov_keep_level") if getattr(args, f)]
    if chosen:
        raise SystemExit(f"hst calibrate --from-online takes the factors from the file and scores no data: drop "
                         f"{', '.join('--' + c.replace('_', '-') for c in chosen)}")
    if not args.write:
        raise SystemExit("hst calibrate --from-online: pass --write FILE, the model file to write")
    path = Path(args.from_online)
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"hst calibrate --from-online: cannot read {path}: {e}") from None
    cfg = read_model_config(src)
    F = cfg.num_future
    if isinstance(saved, dict) and "cov_scale_online" in saved:  # hst replay's summary.json
        if saved["cov_scale_online"] is None:
            raise SystemExit(f"hst calibrate --from-online: {path} is a replay's summary without online scales: "
                             "replay with --online-cov-scale")
        given = str(args.pretrained or args.checkpoint)
        if saved.get("model") and saved["model"] != given:  # an export of the same model is fine; say it
            print(f"note: the replay ran {saved['model']}, and its factors go onto {given}: they fit the model "
                  "they were learnt on")
        state = saved.get("cov_scale_online_state")  # replays before 2026-12-23 kept the factors alone
        factors, seen = np.asarray(saved["cov_scale_online"], dtype=float), None
    else:
        state = saved
    if isinstance(state, dict) and "log_likelihood" in state:  # OnlineCovScale.state_dict()
        try:
            learnt = OnlineCovScale(int(state["steps"]), state["scales"])
            learnt.load_state_dict(state)
        except (KeyError, TypeError, ValueError) as e:
            raise SystemExit(f"hst calibrate --from-online: {path}: not an OnlineCovScale state ({e})") from None
        factors, seen = learnt.scale, float(learnt.points.sum())
    elif state is saved:
        raise SystemExit(f"hst calibrate --from-online: {path} holds neither a replay's summary.json (with "
                         "'cov_scale_online') nor an OnlineCovScale.state_dict()")
    factors = np.broadcast_to(factors, (F,)) if factors.size == 1 else factors
    if factors.shape != (F,) or not (np.isfinite(factors).all() and (factors > 0).all()):
        raise SystemExit(f"hst calibrate --from-online: {path} gives {factors.size} factors "
                         f"({', '.join(f'{x:g}' for x in factors.ravel()[:12])}); this model predicts {F} steps and "
                         "needs one positive factor per step (or one for all)")
    scales = tuple(float(round(s * f, 6)) for s, f in zip(cov_scales(cfg), factors, strict=True))
    kept = {k: record[k] for k in ("dt", "dataset", "scene") if record.get(k) is not None}
    out = write_with_config(src, Path(args.write), cfg.replace(cov_scale=scales),
                            {**kept, "calibrated_on": f"online factors from {path}"})
    print("the model's covariance scales times the factors learnt online"
          + (f" (from {seen:.0f} scored positions)" if seen is not None else "") + ":")
    print(f"{'step':>5}  {'own':>6}  {'factor':>6}  {'scale':>6}")
    for f, (own, x, s) in enumerate(zip(cov_scales(cfg), factors, scales, strict=True)):
        print(f"{f + 1:5d}  {own:6.3g}  {x:6.3g}  {s:6.3g}")
    print(f"wrote {out} (cov_scale {_cov_text(scales)})")
    return 0


def _short_horizon(num_future: int, dt: float) -> str | None:
    """A note when a log's own step looks under 2 s ahead (a 15 Hz log's 12 steps: 0.8 s), naming the
    resampling that looks as far as the ETH/UCY protocol; None otherwise."""
    if num_future * dt >= 2.0:
        return None
    return (f"note: {num_future} future steps of {dt:.4g} s look {num_future * dt:.3g} s ahead; --resample 0.4 "
            f"looks {num_future * 0.4:.3g} s ahead, as the ETH/UCY protocol and the shipped models do")


def _cov_text(cov: float | tuple[float, ...]) -> str:
    """A covariance scale as the command prints it: the number, or the per-step numbers."""
    return f"{cov:g}" if not isinstance(cov, tuple) else "per step " + " ".join(f"{s:.3g}" for s in cov)


def _calibrate_per_step(model, ds, spread: float, level: float, own: tuple[float, ...],  # noqa: ANN001
                        batch_size: int) -> tuple[tuple[float, ...], dict]:
    """``hst calibrate --cov-per-step``: each future step's covariance scale by the NLL at that step, at the
    covariance level ``level``; prints each step's, with the NLL before and after (a second pass at the
    chosen scales, exact). Returns the scales and the JSON record."""
    import copy

    import numpy as np

    from .eval.calibrate import cov_step_scan, held_out_step_gain, per_step_scales, recording_halves
    from .eval.online import MIN_POINTS, SCALES

    halves = recording_halves(ds)  # scanned apart, for a held-out check of the steps' ratios at no extra cost
    parts = [cov_step_scan(model, h, SCALES, spread=spread, batch_size=batch_size) for h in (halves or [ds])]
    sums, counts = sum(p[0] for p in parts), sum(p[1] for p in parts)
    gain = held_out_step_gain(parts) if len(parts) == 2 and all(p[1].sum() for p in parts) else None
    scales, b, c = per_step_scales(sums, own, level, SCALES, counts)
    k1 = int(np.argmin(np.abs(np.log(SCALES))))
    nll_own = -sums[:, k1] / np.maximum(counts, 1)
    tuned = copy.deepcopy(model)  # the same model at the new scales
    tuned.cfg = model.cfg.replace(cov_scale=scales)
    after, _ = cov_step_scan(tuned, ds, (1.0,), spread=spread, batch_size=batch_size)
    nll_new = -after[:, 0] / np.maximum(counts, 1)
    print(f"covariance scale per future step at spread {spread:g}: {level:g} times the step's factor of least NLL "
          f"over the one factor of least NLL for all steps ({SCALES[int(c)]:.3g}), on the model's own scales")
    print(f"{'step':>5}  {'positions':>9}  {'own':>6}  {'chosen':>6}  {'NLL own':>8}  {'NLL':>8}")
    for f in range(len(scales)):
        few = f"  (fewer than {MIN_POINTS} positions: the factor for all steps)" if counts[f] < MIN_POINTS else ""
        nlls = f"{nll_own[f]:8.4f}  {nll_new[f]:8.4f}" if counts[f] else f"{'-':>8}  {'-':>8}"
        print(f"{f + 1:5d}  {int(counts[f]):9d}  {own[f]:6.3g}  {scales[f]:6.3g}  {nlls}{few}")
    n = max(int(counts.sum()), 1)
    total_own, total = float(-sums[:, k1].sum() / n), float(-after[:, 0].sum() / n)
    print(f"{'all':>5}  {int(counts.sum()):9d}  {'':>6}  {'':>6}  {total_own:8.4f}  {total:8.4f}")
    if gain is None:
        print("held out: one recording (or one with scored agents), so no check on recordings the ratios were "
              "not chosen on")
    else:
        print(f"held out: the ratios chosen on half the recordings (even, odd) gain {gain:+.4f} nats per position "
              "over one factor for all steps on the other half, both ways"
              + ("" if gain > 0 else ": they do not carry between your recordings; one scale may serve better"))
    return scales, {"scales": list(scales), "own": list(own), "positions": counts.tolist(),
                    "nll_own": nll_own.tolist(), "nll": nll_new.tolist(), "nll_all_own": total_own, "nll_all": total,
                    "held_out_gain": gain}


SPLIT_JUMPS_HELP = ("--dataset table: cut a track where it jumps (over 1.5 m at over 10 m/s between two observations: "
                    "a tracker's id switch), as `hst data convert --split-jumps` does")


def _split_jumps_flag(parser: argparse.ArgumentParser) -> None:
    """``--split-jumps`` (None when not given: a resumed run takes its own)."""
    parser.add_argument("--split-jumps", action="store_true", default=None, help=SPLIT_JUMPS_HELP)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hst", description="Human Scene Transformer toolkit")
    p.add_argument("-v", "--verbose", action="store_true", help="log what readers infer (dt, ...)")
    p.add_argument("--version", action="version", version=_versions())
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run a shipped HST model and the baselines on a synthetic scene, and plot them")
    d.add_argument("--out", default="hst-demo", help="output folder (default: hst-demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--pretrained", default="eth_ucy-zara1", help="the shipped HST model to run")
    d.set_defaults(func=cmd_demo)

    m = sub.add_parser("models", help="list the models and the trained weights shipped in the package")
    m.set_defaults(func=cmd_models)

    e = sub.add_parser("eval", help="evaluate a model with a benchmark protocol")
    e.add_argument("--model", default="constant-velocity", choices=list_models())
    e.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    e.add_argument("--pretrained", help="a shipped model: eth_ucy-<scene>, or eth_ucy for one per scene")
    e.add_argument("--dataset", choices=["eth_ucy", "table", "jrdb", "crowd"],
                   help="default: table with --files, else eth_ucy")
    e.add_argument("--keypoint-subset", action="store_true",
                   help="--dataset jrdb: score only agents with > 5 keypoint frames that moved > 0.5 m")
    e.add_argument("--scene", choices=[*eth_ucy.SCENES, "all"],
                   help="default: the scene a single model was trained without, else all")
    e.add_argument("--split", default="test", choices=eth_ucy.SPLITS)
    e.add_argument("--data-root", help="folder with <scene>/<train|val|test>/*.txt")
    e.add_argument("--time-scale", type=_positive(float), default=1.0,
                   help="eth_ucy, --split val or train: resample the split to steps of S x 0.4 s, still labelled "
                        "0.4 s (biwi_eth is about 1.67); default 1")
    e.add_argument("--files", nargs="+", help="recordings to evaluate on, files or folders (--dataset table)")
    e.add_argument("--dt", type=_positive(float), help="seconds per step of the recordings (default: inferred)")
    _split_jumps_flag(e)
    e.add_argument("--resample", type=_positive(float), metavar="DT",
                   help="--dataset table: put the recordings on a grid of DT seconds (default: an HST model's "
                        "own step, else each file's; logs with timestamps on no grid are always resampled)")
    e.add_argument("--num-hist", type=_positive(int), default=8,
                   help="observed steps for baselines (--dataset table)")
    e.add_argument("--num-future", type=_positive(int), default=12,
                   help="predicted steps for baselines (--dataset table)")
    e.add_argument("--score", choices=["full", "future", "short"],
                   help="which agents are scored: full (present at every step; eth_ucy's protocol), future (seen "
                        "in the history and in the future; the default for table, jrdb and crowd) or short (a "
                        "whole future after a history seen at some steps only: people just come into view)")
    e.add_argument("--output-json", help="write the metrics to this JSON file")
    e.add_argument("--online-cov-scale", action="store_true",
                   help="also report the NLL with the online covariance scales a Predictor(online_cov_scale=True) "
                        "would serve: each recording replayed in time order, every window's covariances at each "
                        "future step scaled by the factor that fitted that step of the model's forecasts whose "
                        "futures were over by then (nll_online; cov_scale_online: the factors at the end, their "
                        "geometric mean; not the benchmark's protocol)")
    e.add_argument("--coverage", action="store_true",
                   help="also report how often the truth lies inside the mixture's 5%%..95%% highest-density "
                        "regions (coverage_5 .. coverage_95; calibrated: coverage_P = P%%)")
    e.add_argument("--reliability-plot", metavar="PNG",
                   help="plot that coverage against the regions' mass, one line per scene (implies --coverage)")
    e.add_argument("--k", type=_positive(int), help="best-of-k over the k most likely modes (default: all modes)")
    e.add_argument("--num-modes", type=_positive(int), default=20, help="modes of constant-velocity-sampled")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--batch-size", type=_positive(int), default=64)
    e.set_defaults(func=cmd_eval)

    cal = sub.add_parser("calibrate", help="choose an HST's mode spread (by minADE) and covariance scale (by NLL) "
                                           "on a validation split")
    cal.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    cal.add_argument("--pretrained", help="a shipped model, eth_ucy-<scene>")
    cal.add_argument("--dataset", choices=["eth_ucy", "table", "jrdb", "crowd"],
                     help="default: the run's (a run of hst train also gives its --data-root, or its validation "
                          "files for --files), else eth_ucy; jrdb and crowd under the JRDB protocol")
    cal.add_argument("--scene", choices=eth_ucy.SCENES, help="the held-out scene (default: the one trained for)")
    cal.add_argument("--split", default="val", choices=["val", "train"],
                     help="never test: a setting chosen on a test split is not a result (default: val)")
    cal.add_argument("--data-root", help="folder with <scene>/<train|val|test>/*.txt (eth_ucy), or the folder "
                                         "hst data convert --format jrdb or hst data synth wrote")
    cal.add_argument("--time-scale", type=_positive(float),
                     help="stretch the recordings in time (default: the run's val_time_scale, else 1)")
    cal.add_argument("--files", nargs="+", help="validation recordings, files or folders (--dataset table; "
                                                "default: the run's --val-files)")
    cal.add_argument("--dt", type=_positive(float), help="seconds per step of the recordings (default: inferred)")
    _split_jumps_flag(cal)
    cal.add_argument("--resample", type=_positive(float), metavar="DT",
                     help="--dataset table: the model's step (the default; the recordings are resampled to it)")
    cal.add_argument("--grid", type=float, nargs="+",
                     help="spreads to try (default: 0.5 to 1.5 by 0.05, widened while the best is at an edge)")
    cal.add_argument("--tolerance", type=float, default=1e-3,
                     help="keep the model's spread unless another is this much better in minADE (m)")
    cal.add_argument("--cov-grid", type=float, nargs="+",
                     help="covariance scales to try, by the NLL at the chosen spread (default: 0.5 to 1.5 by 0.05, "
                          "widened while the best is at an edge; the model's own scale alone keeps it)")
    cal.add_argument("--cov-tolerance", type=float, default=1e-2,
                     help="keep the model's covariance scale unless another is this much better in NLL (nats)")
    cal.add_argument("--cov-per-step", action="store_true",
                     help="then give each future step a covariance scale of its own, by the NLL at that step "
                          "(the ratios between steps; their level the one chosen above)")
    cal.add_argument("--cov-keep-level", action="store_true",
                     help="with --cov-per-step: the ratios between steps apply to the model's own covariance "
                          "level (its scale, or the geometric mean of its scales per step), not to the one chosen")
    cal.add_argument("--from-online", metavar="FILE",
                     help="no scan: multiply the model's covariance scales by the factors a Predictor learnt "
                          "online (hst replay --online-cov-scale's summary.json, or OnlineCovScale.state_dict() "
                          "as JSON) and --write the result, for an export that carries them")
    cal.add_argument("--write", help="write the model file with the chosen spread and covariance scale here")
    cal.add_argument("--output-json", help="write the scan to this JSON file")
    cal.add_argument("--every", type=_positive(int), default=1,
                     help="use every n-th window only (a quicker, rougher scan)")
    cal.add_argument("--batch-size", type=_positive(int), default=64)
    cal.set_defaults(func=cmd_calibrate)

    t = sub.add_parser("train", help="train an HST model")
    t.add_argument("--config", help="a preset (jrdb, jrdb_challenge, eth_ucy) or a JSON file (default: eth_ucy, "
                   "or with --init-from the config of those weights)")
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
    t.add_argument("--dt", type=_positive(float), help="seconds per step of the recordings (default: inferred)")
    _split_jumps_flag(t)
    t.add_argument("--resample", type=_positive(float), metavar="DT",
                   help="--dataset table: put the recordings on a grid of DT seconds, the model's step (default: "
                        "the --init-from model's step, else each file's own; logs with timestamps on no grid "
                        "are resampled to their median gap within tracks)")
    t.add_argument("--out", required=True, help="run folder: checkpoints, logs, run.json")
    t.add_argument("--max-steps", type=_positive(int), help="steps (also the length of the cosine schedule)")
    t.add_argument("--max-minutes", type=float, help="wall-clock budget")
    t.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    t.add_argument("--overwrite", action="store_true",
                   help="start a new run in an --out that holds one, deleting its checkpoints and logs first")
    t.add_argument("--init-from", metavar="WEIGHTS",
                   help="start from these weights (pretrained name, run folder or model file) with a fresh "
                        "optimiser and schedule, e.g. to fine-tune eth_ucy-zara1 on your recordings")
    t.add_argument("--batch-size", type=_positive(int))
    t.add_argument("--lr", type=_positive(float))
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

    x = sub.add_parser("export", help="export an HST to TorchScript, ONNX or a natively compiled .pt2 package "
                                      "(AOTInductor; any number of agents)")
    x.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    x.add_argument("--pretrained", help="a shipped model, e.g. eth_ucy-zara1")
    x.add_argument("--out", required=True, help="output file (.onnx: ONNX, .pt2: AOTInductor, else TorchScript)")
    x.add_argument("--format", choices=["torchscript", "onnx", "aoti"], help="default: from the --out suffix")
    x.add_argument("--bf16", action="store_true",
                   help="bf16 weights (the head stays float32): faster from about ten people on, on CPUs with "
                        "bf16 matrix units (docs/performance.md)")
    x.set_defaults(func=cmd_export)

    r = sub.add_parser("replay", help="stream a recording frame by frame through the online Predictor")
    r.add_argument("--recording", required=True, help="a recording in any supported format")
    r.add_argument("--pretrained", help="a shipped model, e.g. eth_ucy-zara1")
    r.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    r.add_argument("--aoti", metavar="PKG", help="a compiled package (`hst export --out hst.pt2`): replay what the "
                   "robot runs, with its latency")
    r.add_argument("--model-dt", type=_positive(float),
                   help="the checkpoint's or package's seconds per step (default: what it recorded)")
    r.add_argument("--dt", type=_positive(float), help="seconds per step of the recording (default: inferred)")
    r.add_argument("--out", required=True, help="output folder: predictions.parquet, summary.json, replay.gif")
    r.add_argument("--every", type=_positive(int), default=1, help="predict every N frames (default 1)")
    r.add_argument("--period", type=float, metavar="S",
                   help="predict at most every S seconds instead (a robot's planning cycle; for logs stamped "
                        "detection by detection, where every distinct timestamp is a frame)")
    r.add_argument("--gif-frames", type=_count, default=60, help="frames in the GIF (0: none)")
    r.add_argument("--occupancy", type=float, metavar="CELL_M",
                   help="draw the predicted people per square metre (a planner's cost map) beneath the tracks, "
                        "on cells of this size in metres (0.25, say)")
    r.add_argument("--max-agents", type=_positive(int), default=64, help="tracks per prediction, the closest first")
    r.add_argument("--modes", type=_positive(int), metavar="K",
                   help="predictions.parquet keeps each prediction's K most likely modes only (default: all; "
                        "20 modes are 240 rows per track and prediction)")
    r.add_argument("--online-cov-scale", action="store_true",
                   help="scale the covariances at each future step by the factor that fitted that step of the "
                        "replay's own earlier forecasts best (Predictor(online_cov_scale=True)); summary.json "
                        "records the factors at the end, cov_scales.csv and cov_scales.png each prediction's")
    r.add_argument("--max-gap", type=_positive(float), metavar="S",
                   help="interpolate a track's positions across gaps of at most S seconds (default: 2 model steps)")
    r.set_defaults(func=cmd_replay)

    data = sub.add_parser("data", help="convert or download data").add_subparsers(dest="data_command",
                                                                                  required=True)
    c = data.add_parser("convert", help="convert a supported format into canonical Parquet")
    c.add_argument("input", nargs="?", help="a file, or a folder converted recursively")
    c.add_argument("--out", required=True, help="output folder (or a .parquet file for one input file)")
    c.add_argument("--format", default="auto", choices=["auto", *sorted(READERS), "jrdb"])
    c.add_argument("--root", help="--format jrdb: the JRDB folder (train_dataset/, test_dataset/, processed/)")
    c.add_argument("--tracker", default="ss3d_mot", help="--format jrdb: the tracker folder for the test scenes")
    c.add_argument("--from-labels", action="store_true",
                   help="--format jrdb: train tracks from the hand labels, not from matched detections")
    c.add_argument("--max-distance", type=_positive(float), default=15.0, help="--format jrdb: metres from the robot")
    c.add_argument("--pointclouds", action="store_true",
                   help="--format jrdb: also read pointclouds/lower_velodyne/ into each scene's static points "
                        "(meta scene_points; needs the jrdb extra)")
    c.add_argument("--pointcloud-every", type=_positive(int), default=15,
                   help="--format jrdb --pointclouds: read every n-th scan (default 15, one per second)")
    c.add_argument("--dt", type=_positive(float), help="seconds per step (default: inferred and reported)")
    c.add_argument("--time-unit", default="s", choices=["s", "ms", "us", "ns"],
                   help="the unit of a table's timestamps (written as seconds)")
    c.add_argument("--resample", type=_positive(float), metavar="DT",
                   help="write the recordings on a grid of DT seconds (positions interpolated within tracks; "
                        "files whose timestamps lie on no grid are resampled to their median gap by default)")
    c.add_argument("--split-jumps", action="store_true",
                   help="cut a track where it jumps (over 1.5 m at over 10 m/s between two observations: a "
                        "tracker's id switch); the rows after the k-th jump get the id <id>~k")
    c.set_defaults(func=cmd_convert)

    sy = data.add_parser("synth", help="write the synthetic crowd benchmark with pose cues")
    sy.add_argument("--out", required=True, help="output folder: train/, val/, test/ recordings")
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--minutes", type=_positive(float), default=3.0, help="length of each recording (default 3)")
    sy.add_argument("--train", type=_count, help="training recordings (default 10)")
    sy.add_argument("--val", type=_count, help="validation recordings (default 3)")
    sy.add_argument("--test", type=_count, help="test recordings (default 3)")
    sy.set_defaults(func=cmd_synth)

    dl = data.add_parser("download", help="fetch a public benchmark")
    dl.add_argument("dataset", choices=["eth_ucy"])
    dl.add_argument("--to", required=True, help="destination folder")
    dl.add_argument("--base-url", default=eth_ucy.SOURCE_URL, help=argparse.SUPPRESS)
    dl.set_defaults(func=cmd_download)
    po = sub.add_parser("pose", help="add 3-D keypoints and head yaw to a track table from images (pose extra)")
    po.add_argument("--images", required=True, help="folder the table's 'image' column is relative to")
    po.add_argument("--tracks", required=True, help="track table (.csv/.parquet) with image and box columns")
    po.add_argument("--out", required=True, help="the canonical recording to write (.parquet)")
    po.add_argument("--camera", help="JSON with intrinsics and camera_to_world (3 x 3 each)")
    po.add_argument("--min-confidence", type=float, default=0.5, help="below this a pose becomes NaN")
    po.add_argument("--box-margin", type=float, default=0.0,
                    help="widen each box by this fraction of its size on each side before cropping (default 0)")
    po.add_argument("--dt", type=_positive(float), help="seconds per step (default: inferred)")
    po.set_defaults(func=cmd_pose)

    st = sub.add_parser("study", help="the paper's studies: error vs observed history, predicted modes").add_subparsers(
        dest="study_command", required=True)
    for name, fn, helptext in (("history", cmd_study_history,
                                "error against the number of observed steps (Figure 7) and the feature table"),
                               ("modes", cmd_study_modes, "plot the predicted modes of one window")):
        q = st.add_parser(name, help=helptext)
        q.add_argument("--model", action="append", required=True, metavar="NAME=MODEL",
                       help="a named model: a run folder, a shipped model (pretrained:NAME or NAME) or a "
                            "baseline (repeat)")
        q.add_argument("--dataset", choices=["crowd", "jrdb", "eth_ucy", "table"],
                       help="default: table with --files, else crowd")
        q.add_argument("--data-root", help="the folder `hst data synth`, `hst data convert --format jrdb` or "
                       "`hst data download eth_ucy` wrote")
        q.add_argument("--split", default="test", choices=["train", "val", "test"])
        q.add_argument("--scene", choices=eth_ucy.SCENES,
                       help="--dataset eth_ucy: the held-out scene (default: the one the HST models were trained "
                            "without)")
        q.add_argument("--files", nargs="+", help="--dataset table: your recordings (CSV or Parquet files, or folders)")
        _split_jumps_flag(q)
        q.add_argument("--resample", type=_positive(float), metavar="DT",
                       help="--dataset table: put the recordings on a grid of DT seconds (default: an HST model's "
                       "own step; with baselines only, each file's own)")
        q.add_argument("--num-hist", type=_positive(int), default=8,
                       help="--dataset table, baselines only: observed steps")
        q.add_argument("--num-future", type=_positive(int), default=12,
                       help="--dataset table, baselines only: predicted steps")
        q.add_argument("--keypoint-subset", action="store_true", help="score the authors' keypoint subset only")
        q.add_argument("--batch-size", type=_positive(int), default=64)
        q.set_defaults(func=fn)
    st.choices["history"].add_argument("--out", required=True, help="folder for history.{png,json,md}")
    st.choices["history"].add_argument("--every", type=_positive(int), default=1,
                                       help="evaluate every n-th window only")
    st.choices["modes"].add_argument("--out", required=True, help="the PNG to write")
    st.choices["modes"].add_argument("--window", type=int, help="window index (default: the most agents)")
    st.choices["modes"].add_argument("--observed", type=_positive(int),
                                     help="show only this many observed steps (1 .. the history's)")
    return p


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  line: str | None = None) -> str:
    """A warning as the CLI prints it: its message (no source file, no code line)."""
    return f"warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    shown, warnings.formatwarning = warnings.formatwarning, _warning_line
    try:
        return args.func(args)
    except (DataFormatError, OSError, ValueError) as e:  # OSError: a file or folder that is missing or unwritable
        print(f"hst {args.command}: error: {e}", file=sys.stderr)
        return 2
    finally:
        warnings.formatwarning = shown  # main() called from Python (tests, notebooks) leaves it as it was


if __name__ == "__main__":
    sys.exit(main())
