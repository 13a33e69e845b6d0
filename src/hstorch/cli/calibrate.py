"""``hst calibrate``: an HST's mode spread and covariance scales chosen on a validation split; with
``--collision-map``, a map of its chance of a collision fitted there instead."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..data import eth_ucy
from ..data.dataset import WindowDataset
from ..data.readers import read_on_grid, recording_files
from ..data.windows import WindowSpec
from ..eval.runner import model_spec
from ._common import (
    eth_ucy_root,
    image_out,
    near_robot_split,
    positive,
    same_scene,
    same_step,
    spec_dt,
    split_jumps_flag,
    table_grid,
)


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

    from ..data.resample import stretch_time
    from ..eval.calibrate import (
        DEFAULT_GRID,
        HOLD_BYTES,
        Forecasts,
        choose_spread,
        cov_scan,
        forecast_bytes,
        forecast_rows,
        recording_halves,
        spread_scan,
        widen_scan,
    )
    from ..models.hst.config import cov_level, cov_scales
    from ..models.hst.pretrained import pretrained_info, pretrained_path
    from ..train.checkpoint import CONFIG_FILE, load_model, resolve_checkpoint, write_with_config

    if bool(args.pretrained) == bool(args.checkpoint):
        raise SystemExit("hst calibrate: pass --checkpoint or --pretrained (one of them)")
    if args.pretrained:  # how it was trained: the package's index, or the run's config.json
        src, record = pretrained_path(args.pretrained), pretrained_info(args.pretrained)
    else:
        src = resolve_checkpoint(args.checkpoint)
        info = src.parent / CONFIG_FILE
        record = json.loads(info.read_text()) if info.is_file() else {}
    train_cfg = record.get("train") or {}
    if (args.collision_radii or args.collision_pairs or args.collision_plot) and not args.collision_map:
        raise SystemExit("hst calibrate: --collision-radii, --collision-pairs and --collision-plot are --collision-map "
                         "FILE's: pass it too")
    if args.collision_plot:
        args.collision_plot = image_out("calibrate --collision-plot", args.collision_plot)
    if args.collision_map:
        other = [f for f in ("write", "grid", "cov_grid", "cov_per_step", "cov_keep_level", "from_online",
                             "output_json") if getattr(args, f)]
        if other:
            raise SystemExit(f"hst calibrate --collision-map fits the chance of a collision and chooses no spread or "
                             f"covariance scale: drop {', '.join('--' + f.replace('_', '-') for f in other)} (fit the "
                             f"map on the model file that --write wrote, in a second run)")
    if args.from_online:
        return _bake_online_scales(args, src, record)
    _run_data_defaults(args, record)
    model = load_model(src)
    model_dt = spec_dt(args.pretrained or args.checkpoint)
    if args.dataset == "table":
        if not args.files:
            raise SystemExit("hst calibrate --dataset table: pass --files, your validation recordings")
        spec = WindowSpec(model.cfg.num_hist, model.cfg.num_future, stride=1, score="future")
        grid = table_grid(args, model_dt, "calibrate")
        ds = WindowDataset(read_on_grid(args.files, dt=args.dt, resample=grid, split_jumps=args.split_jumps),
                           model_spec(model, spec))
        where = f"{len(recording_files(args.files))} recording(s)"
    elif args.dataset in ("jrdb", "crowd"):
        from ..data import jrdb_protocol as jp

        ts = args.time_scale if args.time_scale is not None else float(train_cfg.get("val_time_scale", 1.0))
        ds = near_robot_split("calibrate", args, model, jp.PROTOCOL,
                               {str(args.pretrained or args.checkpoint): model_dt}, ts)
        where = f"{args.dataset}/{args.split}" + (f", stretched x{ts:g} in time" if ts != 1.0 else "")
    else:
        root = eth_ucy_root(args.data_root, "calibrate")
        scene = args.scene or record.get("scene")
        if scene is None:
            raise SystemExit("hst calibrate: pass --scene, the held-out scene the model was trained for")
        same_scene("calibrate", {str(args.pretrained or args.checkpoint): args.pretrained or args.checkpoint},
                    scene)
        ts = args.time_scale if args.time_scale is not None else float(train_cfg.get("val_time_scale", 1.0))
        ds = WindowDataset([stretch_time(r, ts) for r in eth_ucy.load_split(root, scene, args.split)],
                           model_spec(model, eth_ucy.PROTOCOL))
        same_step("calibrate", {str(args.pretrained or args.checkpoint): model_dt}, ds.dt,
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
    if args.collision_map:
        return _fit_collision_map(args, model, ds, f"{args.pretrained or src} on {where}")
    if args.cov_keep_level and not args.cov_per_step:
        raise SystemExit("hst calibrate: --cov-keep-level keeps the covariances' level and changes their shape "
                         "per future step: it needs --cov-per-step")
    keep, keep_cov = model.cfg.mode_spread, cov_level(model.cfg)  # a scale per step: their geometric mean
    # the model runs once: every spread and covariance scale below rescales these forecasts (exact). With
    # --cov-per-step, in two halves by recording, for the held-out check of the steps' ratios. A split
    # whose forecasts would not fit in HOLD_BYTES is forecast again for each scan instead
    halves = recording_halves(ds) if args.cov_per_step else None
    size = forecast_bytes(model, ds)
    if size > HOLD_BYTES:
        print(f"the forecasts of {where} would take up to {size / 2**30:.1f} GB: the model runs again for each "
              "scan (--every N scores one window in N)")
        fc, parts = ds, halves
    else:
        try:
            parts = [forecast_rows(model, h, args.batch_size, desc=f"forecasts {k + 1}/{len(halves or [ds])}")
                     for k, h in enumerate(halves or [ds])]
        except ValueError:  # a half without a scored agent: no held-out check, the whole set at once
            if halves is None:
                raise
            parts = [forecast_rows(model, ds, args.batch_size)]
        fc, parts = Forecasts.cat(parts), parts if len(parts) == 2 else None
    if model.cfg.anchor == "origin":  # its means are no offsets from an anchor: nothing for a spread to scale
        if args.grid:
            raise SystemExit("hst calibrate: --grid scans the mode spread, which scales the modes' offsets from "
                             "an anchor; this model has anchor='origin' (no anchor). Leave --grid out")
        print(f"{src}: anchor='origin', so there is no mode spread to choose (it stays {keep:g}); the "
              "covariance scale only")
        scan, best = {}, keep
    else:
        scan, best = calibrate(
            lambda g: spread_scan(model, fc, g, batch_size=args.batch_size), args.grid, keep, args.tolerance,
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
            lambda g: cov_scan(model, fc, g, spread=best, batch_size=args.batch_size), args.cov_grid, keep_cov,
            args.cov_tolerance, "nll",
            lambda r: f"covariance {'level' if stepped else 'scale'} at spread {best:g} ({r['num_steps_scored']} "
                      f"agent-steps scored; the model's own: {keep_cov:g}"
                      + (", the geometric mean of its scales per step" if stepped else "") + ")",
            "level" if stepped else "scale", {"NLL": "nll"})
    chosen_cov: float | tuple[float, ...] = (
        tuple(cbest * s / keep_cov for s in own_scales) if stepped else cbest)
    steps_json = None
    if args.cov_per_step:
        chosen_cov, steps_json = _calibrate_per_step(model, fc, parts, best, cbest, own_scales, args.batch_size)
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


def _fit_collision_map(args: argparse.Namespace, model, ds, where: str) -> int:  # noqa: ANN001
    """``hst calibrate --collision-map FILE``: a :class:`~hstorch.eval.collision.CollisionMap` of the
    chance of a collision at each of ``--collision-radii``, fitted on ``ds``: the robot's own pairs with
    the people, where every recording carries its path, else the strangers' (``--collision-pairs``); with
    two recordings or more, first a held-out check: fitted on half the recordings (even, odd), scored on
    the other half."""
    import numpy as np
    from torch.utils.data import Subset

    from ..eval.calibrate import held_out_maps, recording_halves, robot_pairs, stranger_pairs
    from ..eval.collision import MAP_RADII, fit_collision_map

    base = ds.dataset if isinstance(ds, Subset) else ds  # (--every: a Subset of the split's windows)
    with_path = all(ix.has_robot for ix in base.indices)
    kind = args.collision_pairs or ("robot" if with_path else "strangers")
    if kind == "robot" and not with_path:
        bare = [ix.rec.name for ix in base.indices if not ix.has_robot]
        raise SystemExit(f"hst calibrate --collision-pairs robot: {', '.join(bare)} "
                         f"carr{'y' if len(bare) > 1 else 'ies'} no robot path (meta robot: a ROS bag converted "
                         "with --robot-frame, a JRDB scene, hst data synth's crowd); --collision-pairs strangers "
                         "takes people for the robot")
    pairs_of = robot_pairs if kind == "robot" else stranger_pairs
    radii = sorted({float(r) for r in (args.collision_radii or MAP_RADII)})
    halves = recording_halves(ds)
    parts = [pairs_of(model, h, radii, args.batch_size, desc=f"pairs {k + 1}/{len(halves or [ds])}")
             for k, h in enumerate(halves or [ds])]
    pairs = {r: tuple(np.concatenate([p[r][i] for p in parts]) for i in (0, 1)) for r in radii}

    try:
        cmap = fit_collision_map(pairs, where, drop_empty=True, kind=kind,
                                 model=str(args.pretrained or args.checkpoint))
    except ValueError as e:
        raise SystemExit(f"hst calibrate --collision-map: {e}") from None
    if dropped := [f"{r:g} m" for r in radii if r not in cmap.radii]:
        print(f"nobody came within {', '.join(dropped)} of anyone: the map leaves "
              f"{'it' if len(dropped) == 1 else 'them'} out (more recordings would give one)")
        radii = list(cmap.radii)
    # radius: chances, the other half's map of them, came within
    held = held_out_maps(parts, radii, kind)[0] if halves is not None else {}
    empty = [r for r in radii if halves is not None and r not in held]
    whose = "the robot on its recorded path and each person" if kind == "robot" else "the pairs of strangers"
    print(f"the chance of a collision on {where}, {whose}" + (
        "" if kind == "robot" else " (each scored agent with a whole future taken for a robot on its true path)"))
    print(f"{'radius':>7}  {'pair-steps':>10}  {'happened':>8}  {'chance':>8}  {'mapped':>8}  {'a':>6}  {'b':>5}"
          + ("  held out: chance  mapped  Brier gain" if held else ""))
    for i, r in enumerate(cmap.radii):
        chance, hit = pairs[r]
        line = (f"{r:6.3g}m  {len(hit):10,d}  {hit.mean():8.4f}  {chance.mean():8.4f}  {cmap(chance, r).mean():8.4f}"
                f"  {cmap.a[i]:+6.2f}  {cmap.b[i]:5.2f}")
        if r in held:
            c, after, h = held[r]
            before, now = np.mean((c - h) ** 2), np.mean((after - h) ** 2)
            line += f"  {c.mean():16.4f}  {after.mean():6.4f}  {(before - now) / before if before else 0.0:+10.1%}"
        print(line)
    if held:
        worse = [f"{r:g} m" for r, (c, after, h) in held.items() if np.mean((after - h) ** 2) >= np.mean((c - h) ** 2)]
        print("held out: each half's map scored on the other half of the recordings (even, odd)"
              + (f"; it does not help at {', '.join(worse)}: the map does not carry between your recordings there"
                 if worse else ""))
    if halves is None:
        print("held out: one recording, so no check on recordings the map was not fitted on")
    elif empty:
        print(f"held out: in one half of the recordings (even, odd) nobody came within "
              f"{', '.join(f'{r:g}' for r in empty)} m, so no check there on recordings the map was not fitted on "
              "(more recordings would give one)")
    out = Path(args.collision_map)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmap.save(out)
    print(f"wrote {out}: pass it as Predictor(collision_map=...), hst serve / hst replay --collision-map, the ROS "
          "nodes' collision_map parameter, or hst eval --collision-map to score it on other recordings")
    if args.collision_plot:
        from ..eval.collision import binned
        from ..viz import plot_collision_map

        panels = {}
        for r in cmap.radii:
            c, after, h = held[r] if r in held else (pairs[r][0], cmap(pairs[r][0], r), pairs[r][1])
            panels[f"within {r:g} m" + (", held out" if r in held else "")] = {
                "as forecast": binned(c, h), "mapped" if r in held else "mapped (fitted on these)": binned(after, h)}
        try:
            whom = "the person comes within the radius of the robot" if kind == "robot" else \
                "the other person comes within the radius"
            drawn = plot_collision_map(panels, args.collision_plot, title=f"{where}, {whose}",
                                       xlabel=f"predicted chance that {whom}")
            print(f"wrote {drawn}")
        except ValueError as e:
            print(f"no --collision-plot: {e}")
    return 0


def _bake_online_scales(args: argparse.Namespace, src: Path, record: dict) -> int:
    """``hst calibrate --from-online FILE``: the model's covariance scales times the factors a Predictor
    learnt online (``hst replay --online-cov-scale``'s summary.json, or an ``OnlineCovScale.state_dict()``
    saved as JSON), written with ``--write``: an export of it (ONNX, AOTInductor) carries the place's scales."""
    import numpy as np

    from ..eval.online import OnlineCovScale
    from ..models.hst.config import cov_scales
    from ..train.checkpoint import read_model_config, write_with_config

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


def _cov_text(cov: float | tuple[float, ...]) -> str:
    """A covariance scale as the command prints it: the number, or the per-step numbers."""
    return f"{cov:g}" if not isinstance(cov, tuple) else "per step " + " ".join(f"{s:.3g}" for s in cov)


def _calibrate_per_step(model, fc, halves, spread: float, level: float, own: tuple[float, ...],  # noqa: ANN001
                        batch_size: int) -> tuple[tuple[float, ...], dict]:
    """``hst calibrate --cov-per-step``: each future step's covariance scale by the NLL at that step, at the
    covariance level ``level``, from the model's :class:`~hstorch.eval.calibrate.Forecasts` ``fc`` (or the
    dataset, forecast again), and ``halves`` (the same in two halves by recording, or None); prints each
    step's, with the NLL before and after (at the chosen scales, exact). Returns the scales and the JSON
    record."""
    import numpy as np

    from ..eval.calibrate import cov_step_scan, held_out_step_gain, per_step_scales
    from ..eval.online import MIN_POINTS, SCALES

    parts = [cov_step_scan(model, h, SCALES, spread=spread, batch_size=batch_size) for h in (halves or [fc])]
    sums, counts = sum(p[0] for p in parts), sum(p[1] for p in parts)
    gain = held_out_step_gain(parts) if len(parts) == 2 and all(p[1].sum() for p in parts) else None
    scales, b, c = per_step_scales(sums, own, level, SCALES, counts)
    k1 = int(np.argmin(np.abs(np.log(SCALES))))
    nll_own = -sums[:, k1] / np.maximum(counts, 1)
    after, _ = cov_step_scan(model, fc, (1.0,), spread=spread, batch_size=batch_size, step_scales=scales)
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


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    cal = sub.add_parser("calibrate", help="choose an HST's mode spread (by minADE) and covariance scale (by NLL) "
                                           "on a validation split, or fit a map of its chance of a collision "
                                           "(--collision-map)")
    cal.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    cal.add_argument("--pretrained", help="a shipped model (`hst models`): eth_ucy-<scene>, crowd-<inputs>")
    cal.add_argument("--dataset", choices=["eth_ucy", "table", "jrdb", "crowd"],
                     help="default: the run's (a run of hst train also gives its --data-root, or its validation "
                          "files for --files), else eth_ucy; jrdb and crowd under the JRDB protocol")
    cal.add_argument("--scene", choices=eth_ucy.SCENES, help="the held-out scene (default: the one trained for)")
    cal.add_argument("--split", default="val", choices=["val", "train"],
                     help="never test: a setting chosen on a test split is not a result (default: val)")
    cal.add_argument("--data-root", help="folder with <scene>/<train|val|test>/*.txt (eth_ucy), or the folder "
                                         "hst data convert --format jrdb or hst data synth wrote")
    cal.add_argument("--time-scale", type=positive(float),
                     help="stretch the recordings in time (default: the run's val_time_scale, else 1)")
    cal.add_argument("--files", nargs="+", help="validation recordings, files or folders (--dataset table; "
                                                "default: the run's --val-files)")
    cal.add_argument("--dt", type=positive(float), help="seconds per step of the recordings (default: inferred)")
    split_jumps_flag(cal)
    cal.add_argument("--resample", type=positive(float), metavar="DT",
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
    cal.add_argument("--collision-map", metavar="JSON",
                     help="no scan: fit a map of the chance of a collision within each of --collision-radii "
                          "(logit(p') = a + b logit(p)) on the split's recordings (the robot's pairs or the "
                          "strangers', --collision-pairs) and write it here, for Predictor(collision_map=...), hst "
                          "serve, hst replay, the ROS nodes and hst eval")
    cal.add_argument("--collision-pairs", choices=["robot", "strangers"],
                     help="with --collision-map: fit it on the robot's own pairs with the people, on the path its "
                          "recordings carry (the default where every one does), or on the pairs of strangers, "
                          "people taken for the robot (the default otherwise: ETH/UCY)")
    cal.add_argument("--collision-radii", type=positive(float), nargs="+", metavar="M",
                     help="with --collision-map: the radii to fit it at, your robot's among them (the robot's "
                          "radius plus a person's; default: 0.5 0.6 1); a map refuses any other radius")
    cal.add_argument("--collision-plot", metavar="PNG",
                     help="with --collision-map: a panel per radius, the chances as forecast and as mapped against "
                          "how often the pairs came that close (held out where the recordings allow)")
    cal.add_argument("--write", help="write the model file with the chosen spread and covariance scale here")
    cal.add_argument("--output-json", help="write the scan to this JSON file")
    cal.add_argument("--every", type=positive(int), default=1,
                     help="use every n-th window only (a quicker, rougher scan)")
    cal.add_argument("--batch-size", type=positive(int), default=64)
    cal.set_defaults(func=cmd_calibrate)
