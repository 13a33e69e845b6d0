"""``hst eval``: a model scored with a benchmark protocol."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from .. import create_model, list_models
from ..data import eth_ucy
from ..data.dataset import WindowDataset
from ..data.readers import read_on_grid, recording_files
from ..data.windows import WindowSpec
from ..eval.collision import COMPANION_DISTANCE
from ..eval.metrics import COVERAGE_LEVELS
from ..eval.online import evaluate_online
from ..eval.runner import average_results, evaluate, evaluate_parts, model_spec
from ._common import (
    ETH_UCY_HORIZONS,
    TABLE_KEYS,
    eth_ucy_root,
    format_table,
    image_out,
    model_kwargs,
    near_robot_split,
    positive,
    same_scene,
    same_step,
    short_horizon,
    spec_dt,
    split_jumps_flag,
    table_grid,
    unique_names,
)

ONLINE_KEYS = ("nll_online", "cov_scale_online")
COLLISION_KEYS = ("collision_predicted", "collision_observed", "collision_skill", "collision_anyone_predicted",
                  "collision_anyone_observed", "collision_anyone_skill")
STRANGER_KEYS = tuple(f"collision_strangers_{kind}{key}" for kind in ("", "anyone_")
                      for key in ("predicted", "observed", "skill"))

def cmd_eval(args: argparse.Namespace) -> int:
    from ..data.resample import stretch_time
    from ..models.hst.pretrained import load_pretrained

    model = None
    per_scene_models: dict[str, object] = {}
    if args.pretrained and args.checkpoint:
        raise SystemExit("hst eval: pass --checkpoint or --pretrained, not both")
    from ..train.checkpoint import held_out_scene, trained_dataset

    single = args.checkpoint or (args.pretrained if args.pretrained != "eth_ucy" else None)  # one model's weights
    if args.dataset is None:  # recordings named: a table; else the benchmark one model was trained on
        trained_on = trained_dataset(single) if single else None
        args.dataset = "table" if args.files else trained_on if trained_on in ("crowd", "jrdb") else "eth_ucy"
    if args.pretrained == "eth_ucy" and args.dataset != "eth_ucy":
        raise SystemExit(f"hst eval: --pretrained eth_ucy is five models, one per held-out ETH/UCY scene; on "
                         f"--dataset {args.dataset} name one of them, e.g. --pretrained eth_ucy-zara1 (`hst models`)")
    if args.scene is None:  # one model's own held-out scene; every scene for baselines and the five shipped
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
        from ..train.checkpoint import load_model, resolve_checkpoint

        model = load_model(args.checkpoint)
        args.model = f"hst ({resolve_checkpoint(args.checkpoint)})"
    else:
        if args.model == "hst":
            raise SystemExit("hst eval: --model hst alone is an untrained network; pass its weights with "
                             "--checkpoint RUN or --pretrained NAME")
        model = create_model(args.model, **model_kwargs(args))
    if args.k and args.k > model.num_modes:
        print(f"hst eval: --k {args.k} is more than the model's {model.num_modes} modes; scoring the best of "
              f"all {model.num_modes} (the table says k={model.num_modes})", file=sys.stderr)
    coverage = COVERAGE_LEVELS if args.coverage or args.reliability_plot else ()
    if args.reliability_plot:  # a bad image path refused now, not after the evaluation
        args.reliability_plot = image_out("eval --reliability-plot", args.reliability_plot)
    if args.collision_plot:
        if not args.collision_radius:
            raise SystemExit("hst eval: --collision-plot plots the chance of a collision within --collision-radius "
                             "M metres: pass that too (0.5, say)")
        args.collision_plot = image_out("eval --collision-plot", args.collision_plot)
    cmap = None
    if args.collision_map:
        from ..eval.collision import CollisionMap, model_note

        if not args.collision_radius:
            raise SystemExit("hst eval: --collision-map maps the chance of a collision within --collision-radius M "
                             "metres: pass that too")
        if len(per_scene_models) > 1:
            raise SystemExit("hst eval: a collision map is fitted for one model; --pretrained eth_ucy is five: name "
                             "one, e.g. --pretrained eth_ucy-zara1 --scene zara1")
        try:
            cmap = CollisionMap.load(args.collision_map)
            cmap.coefficients(args.collision_radius)
        except (OSError, ValueError) as e:
            raise SystemExit(f"hst eval --collision-map: {e}") from None
        if note := model_note(cmap, args.collision_map, str(args.pretrained or args.checkpoint or args.model)):
            print(f"hst eval: {note}", file=sys.stderr)
    model_dt = spec_dt(args.pretrained or args.checkpoint)  # seconds per step the weights were trained on
    results = {}
    per_agent: dict[str, list] = {}  # --per-agent: each scene's tables of scored agents

    def rows_of(scene: str) -> list | None:
        return per_agent.setdefault(scene, []) if args.per_agent else None

    def scored(forecaster, ds, horizons, desc: str, rows: str) -> dict:  # noqa: ANN001
        """evaluate(); with --online-cov-scale the online figures too, from the same forward passes."""
        if not args.online_cov_scale:
            return evaluate(forecaster, ds, horizons, k=args.k, batch_size=args.batch_size, desc=desc,
                            coverage=coverage, per_agent=rows_of(rows), collision_radius=args.collision_radius,
                            collision_map=cmap)
        res, online = evaluate_online(forecaster, ds, horizons, k=args.k, batch_size=args.batch_size, desc=desc,
                                      coverage=coverage, per_agent=rows_of(rows),
                                      collision_radius=args.collision_radius, collision_map=cmap)
        return {**res, **_online_figures(online)}
    if args.dataset == "table":
        if not args.files:
            raise SystemExit("hst eval: --dataset table needs --files")
        cfg = getattr(model, "cfg", None)
        spec = WindowSpec(cfg.num_hist if cfg else args.num_hist, cfg.num_future if cfg else args.num_future,
                          stride=1, score=args.score or "future")
        grid = table_grid(args, model_dt, "eval")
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
        if ds.dt and model_dt is None and args.resample is None and (note := short_horizon(spec.num_future,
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

            names = unique_names(recs, recording_files(args.files))
            if args.online_cov_scale:  # each recording a robot's own, then pooled over scored positions
                per_file, results["table"] = _online_parts(args, model, recs, names, ds.spec, horizons, coverage,
                                                           rows_of("table"), cmap)
            else:
                per_file, results["table"] = evaluate_parts(
                    model, {n: Subset(ds, ds.windows_of(r)) for r, n in enumerate(names)},
                    horizons, k=args.k, batch_size=args.batch_size, coverage=coverage, per_agent=rows_of("table"),
                    collision_radius=args.collision_radius, collision_map=cmap)
            if len(per_file) < len(recs):
                print(f"no window to score in {len(recs) - len(per_file)} of the {len(recs)} recordings: "
                      + ", ".join(n for n in names if n not in per_file))
        else:
            per_file = {}
            results["table"] = scored(model, ds, horizons, "table", "table")
        scenes: tuple[str, ...] = ("table",)
        protocol = f"{spec.num_hist} observed -> {spec.num_future} predicted steps, dt={dt:.4g} s, score={spec.score}"
    elif args.dataset in ("jrdb", "crowd"):
        from ..data import jrdb_protocol as jp

        spec = replace(jp.PROTOCOL, score=args.score or jp.PROTOCOL.score)
        ds = near_robot_split("eval", args, model, spec, {args.model: model_dt})
        name = f"{args.dataset}-keypoint-subset" if args.keypoint_subset else args.dataset
        results[name] = scored(model, ds, jp.HORIZONS_S, name, name)
        scenes = (name,)
        protocol = "7 observed -> 12 predicted steps, dt=1/3 s, agents within 7 m of the robot" + (
            f", score={spec.score}" if spec.score != jp.PROTOCOL.score else "")
    else:
        root = eth_ucy_root(args.data_root, "eval")
        if args.time_scale != 1.0 and args.split == "test":
            raise SystemExit("hst eval: --time-scale stretches the recordings, a change of the protocol at test "
                             "time; the test split is scored as released. Use it on --split val (or train)")
        scenes = eth_ucy.SCENES if args.scene == "all" else (args.scene,)
        if (args.checkpoint or (args.pretrained and not per_scene_models)) and len(scenes) > 1:
            raise SystemExit("hst eval: one model is trained for one held-out scene; pass --scene "
                             "(or --pretrained eth_ucy for all five)")
        if args.checkpoint or (args.pretrained and not per_scene_models):
            same_scene("eval", {args.model: args.pretrained or args.checkpoint}, scenes[0])
        for scene in scenes:
            recs = [stretch_time(r, args.time_scale) for r in eth_ucy.load_split(root, scene, args.split)]
            spec = replace(eth_ucy.PROTOCOL, score=args.score or eth_ucy.PROTOCOL.score)
            ds = WindowDataset(recs, model_spec(per_scene_models.get(scene, model), spec))
            same_step("eval", {args.model: model_dt}, ds.dt,
                       f"eth_ucy/{scene}/{args.split}")
            results[scene] = scored(per_scene_models.get(scene, model), ds, ETH_UCY_HORIZONS, f"{scene}/{args.split}",
                                    scene)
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
    print(format_table(rows, TABLE_KEYS + (("coverage_50", "coverage_90") if coverage else ())
                        + (ONLINE_KEYS if args.online_cov_scale else ())
                        + (("coverage_50_online", "coverage_90_online") if coverage and args.online_cov_scale
                           else ())))
    if args.online_cov_scale:
        print("nll_online: the NLL with every mode's covariances at each future step scaled by the factor that\n"
              "fitted the model's own earlier forecasts of the recording at that step best (replayed in time\n"
              "order: each window gets what the futures over by its current step told; not the benchmark's\n"
              "protocol); cov_scale_online: those factors at the recording's end, their geometric mean (the\n"
              "JSON has each step's); Predictor(..., online_cov_scale=True) serves them on a robot")
    if args.collision_radius:
        print(f"\nthe chance of a collision within {args.collision_radius:g} m of each scored agent with a whole "
              "future, taken\nfor a robot on its true path (per other agent and step where both are known, and of "
              "anyone)" + (f", mapped through {args.collision_map}:" if cmap else ":"))
        print(format_table(rows, COLLISION_KEYS, digits=4))
        print("predicted: the mean chance; observed: how often it happened; skill: the Brier score's gain over "
              "always\npredicting the rate observed (1 perfect, 0 none)")
        print("\nthe same for the pairs of strangers only (a robot walks with nobody; anyone: any stranger):")
        print(format_table(rows, STRANGER_KEYS, strip="collision_strangers_", digits=4))
        print(f"and for the companions (within {COMPANION_DISTANCE:g} m of the one taken for the robot at every "
              "step of the history\nwhere both were seen, two or more, the current one among them):")
        print(format_table(rows, tuple(f"collision_companions_{k}" for k in ("predicted", "observed", "skill")),
                           strip="collision_companions_", digits=4))
        if args.online_cov_scale:
            print("\nthe same at the covariance scales learnt online (each recording's own, as served):")
            print(format_table(rows, tuple(f"{k}_online" for k in COLLISION_KEYS if "observed" not in k), digits=4))
        if args.collision_plot:
            from ..viz import plot_collision_reliability

            plot_collision_reliability(rows, args.collision_plot, title=f"{args.model} on {where}, "
                                       f"within {args.collision_radius:g} m")
            print(f"wrote {args.collision_plot}")
    if args.reliability_plot:
        from ..viz import plot_reliability

        plot_reliability(rows, args.reliability_plot, title=f"{args.model} on {where}")
        print(f"wrote {args.reliability_plot}")
    if args.per_agent:
        _write_per_agent(args.per_agent, per_agent)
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
                "time_scale": args.time_scale, "horizons_s": horizons_s,
                **({"collision_radius": args.collision_radius} if args.collision_radius else {}),
                **({"collision_map": str(args.collision_map)} if cmap else {})}
        path = Path(args.output_json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**meta, **out}, indent=2) + "\n")
        print(f"wrote {path}")
    return 0


def _write_per_agent(path: str, parts: dict[str, list]) -> None:
    """``hst eval --per-agent``: every scored agent's row (``hstorch.eval.runner.agent_rows``), a ``scene``
    column first; Parquet for a ``.parquet`` name, else CSV."""
    import pandas as pd

    table = pd.concat([pd.concat(rows, ignore_index=True).assign(scene=scene) for scene, rows in parts.items()
                       if rows], ignore_index=True)
    table = table[["scene", *(c for c in table.columns if c != "scene")]]
    if table["agent_id"].map(type).nunique() > 1:  # ids of several kinds (numbers in one file, names in another)
        table["agent_id"] = table["agent_id"].astype(str)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".parquet":
        table.to_parquet(out, index=False)
    else:
        table.to_csv(out, index=False)
    print(f"wrote {out} ({len(table)} rows, one per scored agent and window)")


def _online_figures(res: dict) -> dict:
    """``online_nll``'s figures for the table (its ``nll`` is ``evaluate``'s)."""
    return {k: v for k, v in res.items() if k != "nll"}


def _online_parts(args: argparse.Namespace, model: object, recs: list, names: list[str], spec: object,
                  horizons: list[float], coverage: tuple, rows: list | None, cmap: object = None
                  ) -> tuple[dict, dict]:
    """``hst eval --files A B ... --online-cov-scale``: each recording's figures and online figures (each a
    robot's own log), and all of them pooled: the metrics over every scored agent, the online NLL over every
    scored position; one forward pass per window."""
    from ..eval.runner import MetricAccumulator, metrics_result

    per_file, online, total, agents, windows = {}, {}, MetricAccumulator(), 0, 0
    for rec, name in zip(recs, names, strict=True):
        part = WindowDataset([rec], spec)
        if not len(part):
            continue
        acc = MetricAccumulator()
        res, online[name] = evaluate_online(model, part, horizons, k=args.k, batch_size=args.batch_size, desc=name,
                                            coverage=coverage, per_agent=rows, acc=acc,
                                            collision_radius=args.collision_radius, collision_map=cmap)
        per_file[name] = {**res, **_online_figures(online[name])}
        total.merge(acc)
        agents, windows = agents + res["num_agents_scored"], windows + len(part)
    if not per_file:
        raise ValueError("the dataset has no windows to evaluate")
    return per_file, {**metrics_result(total, agents, windows, model, args.k), **_pooled_online(list(online.values()))}


def _pooled_online(parts: list[dict[str, float]]) -> dict[str, float]:
    """The online figures of several recordings pooled: the NLL over all their scored positions."""
    import numpy as np

    n = sum(p["num_positions"] for p in parts)
    steps = np.exp(np.mean([np.log(p["cov_scale_online_steps"]) for p in parts], 0))  # geometric means
    pooled = [k for k in parts[0] if k == "nll_online" or k.startswith("coverage_")]  # per scored position
    return {**{k: sum(p[k] * p["num_positions"] for p in parts) / n for k in pooled},
            "cov_scale_online": float(np.exp(np.mean(np.log(steps)))), "cov_scale_online_steps": steps.tolist(),
            "num_positions": n}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    e = sub.add_parser("eval", help="evaluate a model with a benchmark protocol")
    e.add_argument("--model", default="constant-velocity", choices=list_models())
    e.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    e.add_argument("--pretrained", help="a shipped model (`hst models`): eth_ucy-<scene>, or eth_ucy for one per "
                        "scene; crowd-<inputs> for the synthetic crowd")
    e.add_argument("--dataset", choices=["eth_ucy", "table", "jrdb", "crowd"],
                   help="default: table with --files, else the benchmark the model was trained on (crowd, "
                        "jrdb), else eth_ucy")
    e.add_argument("--keypoint-subset", action="store_true",
                   help="--dataset jrdb: score only agents with > 5 keypoint frames that moved > 0.5 m")
    e.add_argument("--scene", choices=[*eth_ucy.SCENES, "all"],
                   help="default: the scene a single model was trained without, else all")
    e.add_argument("--split", default="test", choices=eth_ucy.SPLITS)
    e.add_argument("--data-root", help="folder with <scene>/<train|val|test>/*.txt")
    e.add_argument("--time-scale", type=positive(float), default=1.0,
                   help="eth_ucy, --split val or train: resample the split to steps of S x 0.4 s, still labelled "
                        "0.4 s (biwi_eth is about 1.67); default 1")
    e.add_argument("--files", nargs="+", help="recordings to evaluate on, files or folders (--dataset table)")
    e.add_argument("--dt", type=positive(float), help="seconds per step of the recordings (default: inferred)")
    split_jumps_flag(e)
    e.add_argument("--resample", type=positive(float), metavar="DT",
                   help="--dataset table: put the recordings on a grid of DT seconds (default: an HST model's "
                        "own step, else each file's; logs with timestamps on no grid are always resampled)")
    e.add_argument("--num-hist", type=positive(int), default=8,
                   help="observed steps for baselines (--dataset table)")
    e.add_argument("--num-future", type=positive(int), default=12,
                   help="predicted steps for baselines (--dataset table)")
    e.add_argument("--score", choices=["full", "future", "short"],
                   help="which agents are scored: full (present at every step; eth_ucy's protocol), future (seen "
                        "in the history and in the future; the default for table, jrdb and crowd) or short (a "
                        "whole future after a history seen at some steps only: people just come into view)")
    e.add_argument("--output-json", help="write the metrics to this JSON file")
    e.add_argument("--per-agent", metavar="FILE",
                   help="write a row per scored agent and window (.parquet, else CSV): scene, recording, "
                        "timestamp, agent_id, observed and future steps, its minADE/minFDE, ML-ADE/FDE, joint "
                        "figures and NLL; two models' files pair up on scene, recording, timestamp, agent_id")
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
    e.add_argument("--collision-radius", type=positive(float), metavar="M",
                   help="also score the chance of a collision (Forecast.collision_probability): each scored agent "
                        "with a whole future stands in for a robot on its true path; the chance that each other "
                        "agent, and anyone, is within M metres of it at each step against what happened "
                        "(collision_predicted / _observed / _brier / _skill, and collision_anyone_*)")
    e.add_argument("--collision-map", metavar="JSON",
                   help="score the chances of --collision-radius mapped through this map (hst calibrate "
                        "--collision-map): to check one on recordings it was not fitted on")
    e.add_argument("--collision-plot", metavar="PNG",
                   help="plot that chance against how often it happened, the pairs by predicted chance, one line "
                        "per scene (needs --collision-radius)")
    e.add_argument("--k", type=positive(int), help="best-of-k over the k most likely modes (default: all modes)")
    e.add_argument("--num-modes", type=positive(int), default=20, help="modes of constant-velocity-sampled")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--batch-size", type=positive(int), default=64)
    e.set_defaults(func=cmd_eval)
