"""``hst study``: the paper's studies (error against observed history, predicted modes)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..data import eth_ucy
from ..data.dataset import WindowDataset
from ..data.readers import read_on_grid
from ..data.windows import WindowSpec
from ._common import ETH_UCY_HORIZONS, image_out, positive, same_scene, same_step, split_jumps_flag, table_grid


def _model_specs(pairs: list[str]) -> dict[str, str]:
    """``NAME=MODEL`` pairs (or bare ``MODEL``, named by itself) as ``{name: model spec}``."""
    out = {}
    for pair in pairs:
        name, _, spec = pair.rpartition("=")
        out[name or spec] = spec
    return out


def _named_models(pairs: list[str]) -> dict[str, object]:
    from ..eval.studies import load_forecaster

    return {name: load_forecaster(spec) for name, spec in _model_specs(pairs).items()}


def _study_data(args: argparse.Namespace, models: dict[str, object]
                ) -> tuple[list, WindowSpec, object, tuple[float, ...]]:
    """Recordings, window spec, base transform and scored horizons (s) of a study's dataset."""
    args.dataset = args.dataset or ("table" if args.files else "crowd")
    from ..data import crowd
    from ..data import jrdb_protocol as jp
    from ..eval.studies import model_dt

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
        grid = table_grid(args, next(iter(dts.values()), None), "study")
        recs = read_on_grid(args.files, resample=grid, split_jumps=args.split_jumps)
        dt = float(recs[0].dt)
        return recs, WindowSpec(H, F, stride=1, score="future"), None, tuple(h * dt for h in (3, 6, 9, 12) if h <= F)
    if not args.data_root:
        made_by = {"jrdb": "hst data convert --format jrdb", "crowd": "hst data synth",
                   "eth_ucy": "hst data download eth_ucy"}[args.dataset]
        raise SystemExit(f"hst study --dataset {args.dataset}: pass --data-root, the folder `{made_by}` wrote")
    dts = {name: model_dt(spec) for name, spec in _model_specs(args.model).items()}
    if args.dataset == "eth_ucy":
        from ..eval.studies import resolve_spec
        from ..train.checkpoint import held_out_scene

        weights = {n: r[1] for n, r in ((n, resolve_spec(spec)) for n, spec in _model_specs(args.model).items())
                   if r[0] != "baseline"}
        held = {held_out_scene(w) for w in weights.values()} - {None}
        if not args.scene and len(held) == 1:  # the models' own held-out scene
            args.scene = held.pop()
        if not args.scene:
            raise SystemExit(f"hst study --dataset eth_ucy: pass --scene ({', '.join(eth_ucy.SCENES)}), the "
                             "held-out scene whose split to study")
        same_scene("study", weights, args.scene)
        recs = eth_ucy.load_split(args.data_root, args.scene, args.split)
        same_step("study", dts, recs[0].dt if recs else None, f"eth_ucy/{args.scene}/{args.split}")
        return recs, eth_ucy.PROTOCOL, None, ETH_UCY_HORIZONS
    load = jp.load_split if args.dataset == "jrdb" else crowd.load_split
    recs = load(args.data_root, args.split)
    same_step("study", dts, next((float(r.dt) for r in recs if len(r.tracks)), None), f"{args.dataset}/{args.split}")
    return recs, jp.PROTOCOL, jp.eval_transform(args.keypoint_subset), jp.HORIZONS_S


def cmd_study_history(args: argparse.Namespace) -> int:
    from ..eval.studies import history_study, study_table, write_history_study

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

    from ..data.transforms import Compose, ObservedSteps
    from ..eval.studies import plot_modes

    out = image_out("study modes --out", args.out)
    models = _named_models(args.model)
    recs, spec, base, _ = _study_data(args, models)
    if args.observed is not None and args.observed > spec.num_hist:
        raise SystemExit(f"hst study modes: --observed {args.observed}: the windows observe {spec.num_hist} steps")
    ts = Compose([t for t in (base, ObservedSteps(args.observed) if args.observed else None) if t is not None])
    ds = WindowDataset(recs, spec, transform=ts)
    index = args.window
    if args.agent is not None and args.window is None and args.timestamp is None:  # the agent's first window
        index = _first_window_of(ds, args.agent, args.recording)
        s = ds[index]
        print(f"agent {args.agent}: its first scored window, {s.recording} at {s.timestamp:g} s (--timestamp for "
              "another)")
    elif args.recording is not None or args.timestamp is not None:  # the window a --per-agent row names
        if args.window is not None:
            raise SystemExit("hst study modes: pass --window or --recording and --timestamp, not both")
        if args.timestamp is None:
            raise SystemExit("hst study modes: --recording needs --timestamp, the window's current step (s), or "
                             "--agent")
        if args.recording is None and len(ds.indices) != 1:
            raise SystemExit(f"hst study modes: --timestamp needs --recording here ({len(ds.indices)} recordings: "
                             + ", ".join(ix.rec.name for ix in ds.indices[:8]) + ")")
        name = args.recording if args.recording is not None else ds.indices[0].rec.name
        try:
            index = ds.find(name, args.timestamp)
        except KeyError as e:
            raise SystemExit(f"hst study modes: {e.args[0]}") from None
    where = (", ".join(Path(f).name for f in args.files) if args.dataset == "table" else
             f"{args.dataset}/{args.scene + '/' if args.dataset == 'eth_ucy' else ''}{args.split}")
    if index is not None and 0 <= index < len(ds):
        s = ds.scene(index)
        where += f": {s.recording} at {s.timestamp:g} s"
    if args.agent is not None:
        where += f", agent {args.agent}"
    try:
        with torch.no_grad():
            path = plot_modes(models, ds, out, index=index, agent_id=args.agent,
                              title=where + (f", {args.observed} observed step(s)" if args.observed else ""))
    except ValueError as e:
        raise SystemExit(f"hst study modes: {e}") from None
    print(f"wrote {path}")
    return 0


def _first_window_of(ds: WindowDataset, agent: str, recording: str | None) -> int:
    """The first window of ``ds`` (of ``recording`` only, if given) where track ``agent`` is scored."""
    import pandas as pd

    from ..eval.compare import id_text

    names = [ix.rec.name for ix in ds.indices]
    if recording is not None and recording not in names:
        raise SystemExit(f"hst study modes: no recording {recording!r} here (recordings: {', '.join(names[:8])})")
    want = id_text(pd.Series([agent]))[0]
    for r, name in enumerate(names):
        if recording is not None and name != recording:
            continue
        for i in ds.windows_of(r):
            s = ds[i]  # as plotted: the transforms (JRDB's 7 m rule) leave out some agents
            if want in set(id_text(pd.Series(s.agent_ids[s.score_mask]))):
                return i
    where = f"recording {recording!r}" if recording is not None else "any recording here"
    raise SystemExit(f"hst study modes: agent {agent} is scored in no window of {where}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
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
        split_jumps_flag(q)
        q.add_argument("--resample", type=positive(float), metavar="DT",
                       help="--dataset table: put the recordings on a grid of DT seconds (default: an HST model's "
                       "own step; with baselines only, each file's own)")
        q.add_argument("--num-hist", type=positive(int), default=8,
                       help="--dataset table, baselines only: observed steps")
        q.add_argument("--num-future", type=positive(int), default=12,
                       help="--dataset table, baselines only: predicted steps")
        q.add_argument("--keypoint-subset", action="store_true", help="score the authors' keypoint subset only")
        q.add_argument("--batch-size", type=positive(int), default=64)
        q.set_defaults(func=fn)
    st.choices["history"].add_argument("--out", required=True, help="folder for history.{png,json,md}")
    st.choices["history"].add_argument("--every", type=positive(int), default=1,
                                       help="evaluate every n-th window only")
    st.choices["modes"].add_argument("--out", required=True, help="the PNG to write")
    st.choices["modes"].add_argument("--window", type=int, help="window index (default: the most agents)")
    st.choices["modes"].add_argument("--recording", help="the window of this recording (a --per-agent file's "
                                     "'recording'; with --timestamp)")
    st.choices["modes"].add_argument("--timestamp", type=float, metavar="S",
                                     help="... whose current step is at S seconds (a --per-agent file's 'timestamp')")
    st.choices["modes"].add_argument("--agent", metavar="ID",
                                     help="draw this agent's modes only and zoom onto it (its track id, a "
                                          "--per-agent file's 'agent_id'; without --window or --timestamp, in "
                                          "its first scored window)")
    st.choices["modes"].add_argument("--observed", type=positive(int),
                                     help="show only this many observed steps (1 .. the history's)")
