"""``hst export``, ``hst replay`` and ``hst serve``: a model for a robot."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from .._summary import count
from ..data.readers import read_recording
from ._common import (
    map_topic_flags,
    not_over_input,
    positive,
    scene_points_file,
    scene_points_flags,
    whole_number,
    with_scene_points,
)

if TYPE_CHECKING:
    from ..deploy.predictor import Predictor


def cmd_export(args: argparse.Namespace) -> int:
    from ..deploy.export import export_aoti, export_onnx, export_torchscript
    from ..models.hst.pretrained import load_pretrained, pretrained_dt
    from ..train.checkpoint import load_model, recorded_dt, resolve_checkpoint

    if bool(args.pretrained) == bool(args.checkpoint):
        raise SystemExit("hst export: pass exactly one of --checkpoint or --pretrained")
    if args.checkpoint:
        not_over_input("export", resolve_checkpoint(args.checkpoint), args.out)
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
          f"= missing); outputs means, scale_tril, logits of {model.cfg.num_future} steps (docs/deploy.md"
          + ("; from C++: examples/cpp)" if fmt == "aoti" else ")"))
    return 0


def _steps_range(scales: object) -> str:
    """Per-step scales as "a at the first step .. b at the last"."""
    sc = list(scales)
    return f"{sc[0]:.3g}" if len(sc) == 1 else f"{sc[0]:.3g} at the first step .. {sc[-1]:.3g} at the last"


def _predictor(args: argparse.Namespace, cmd: str) -> Predictor:
    """The Predictor of ``--pretrained``, ``--checkpoint`` or ``--aoti`` (exactly one) and its options."""
    from ..deploy.predictor import Predictor

    if sum(map(bool, (args.pretrained, args.checkpoint, args.aoti))) != 1:
        raise SystemExit(f"hst {cmd}: pass exactly one of --checkpoint, --pretrained or --aoti")
    kw = {"max_agents": args.max_agents, "max_gap": args.max_gap, "online_cov_scale": args.online_cov_scale,
          "scene_radius": args.scene_radius}
    if args.collision_map:
        from ..eval.collision import CollisionMap, model_note

        try:
            kw["collision_map"] = CollisionMap.load(args.collision_map)
            if getattr(args, "collision_radius", None):
                kw["collision_map"].coefficients(args.collision_radius)
        except (OSError, ValueError) as e:
            raise SystemExit(f"hst {cmd} --collision-map: {e}") from None
        if note := model_note(kw["collision_map"], args.collision_map, str(args.pretrained or args.checkpoint
                                                                           or args.aoti)):
            print(f"hst {cmd}: {note}", file=sys.stderr)
    if args.aoti:  # what the robot runs: the compiled package
        try:
            predictor = Predictor.from_aoti(args.aoti, dt=args.model_dt, **kw)
        except (FileNotFoundError, ValueError, RuntimeError) as e:
            raise SystemExit(f"hst {cmd} --aoti: {e}") from None
    elif args.pretrained:
        predictor = Predictor.from_pretrained(args.pretrained, **kw)
    else:
        predictor = Predictor.from_checkpoint(args.checkpoint, dt=args.model_dt, **kw)
    if args.scene_points and not predictor.wants_scene_points:
        raise SystemExit(f"hst {cmd}: --scene-points: this model reads no scene points (its HSTConfig.scene_encoder "
                         "is not 'points')")
    return predictor


def cmd_serve(args: argparse.Namespace) -> int:
    import sys
    import threading

    from ..deploy.serve import serve_lines, tcp_server

    predictor = _predictor(args, "serve")  # loaded once: a bad model fails here, before any line is read
    points = scene_points_file("serve", args.scene_points, args.map_spacing) if args.scene_points else None
    if points is not None:
        predictor.set_scene_points(points)
    elif predictor.wants_scene_points and not predictor.memory_cell:
        print("hst serve: note: this model reads static scene points (walls, a map): give --scene-points FILE, or "
              'send a {"scene_points": [[x, y], ...]} line before the first frame; frames are answered with an '
              "error until then", file=sys.stderr)
    import gc

    gc.collect()  # what is garbage now is not kept for good
    gc.freeze()  # the collector leaves the model's and torch's objects alone: a frame's answer 8x cheaper to build
    if args.port is None:
        def write(text: str) -> None:
            sys.stdout.write(text)
            sys.stdout.flush()

        try:
            errors = serve_lines(predictor, sys.stdin, write, modes=args.modes, covariances=not args.no_cov)
        except KeyboardInterrupt:
            print("hst serve: stopped (Ctrl-C)", file=sys.stderr)
            return 130
        except BrokenPipeError:  # whoever read the answers went away: nothing left to answer to
            print("hst serve: the reader of the answers closed its end; stopped", file=sys.stderr)
            return 0
        print(f"hst serve: end of input; {count(errors, 'line')} answered with an error", file=sys.stderr)
        return 0
    first, lock = [predictor], threading.Lock()

    def fresh() -> Predictor:  # the first connection takes the one loaded, each later one its own (a copy of
        with lock:             # the model too: connections in threads of their own share nothing)
            if first:
                return first.pop()
            own = _predictor(args, "serve")
            if points is not None:
                own.set_scene_points(points)
            return own

    server = tcp_server(fresh, args.host, args.port, modes=args.modes, covariances=not args.no_cov)
    host, port = server.server_address[:2]
    print(f"hst serve: listening on {host}:{port} (each connection its own tracks; a JSON object per line)",
          file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from ..deploy.replay import replay

    if args.period is not None and args.every != 1:  # before loading anything
        raise SystemExit("hst replay: pass --every or --period, not both")
    if args.bag is not None and importlib.util.find_spec("rosbags") is None:
        raise SystemExit('hst replay: --bag needs the ros extra: pip install "hstorch[ros]"')
    if args.collision_map and not args.collision_radius:
        raise SystemExit("hst replay: --collision-map maps the chance of a collision of --collision-radius M: pass "
                         "that too")
    predictor = _predictor(args, "replay")
    import gc

    gc.collect()  # what is garbage now is not kept for good
    gc.freeze()  # as a robot process would (docs/deploy.md): no collection walking torch's objects mid-frame
    if args.map_topic:  # a bag's own map as the scene points
        from ..data.rosbag import is_rosbag, read_rosbag

        if args.scene_points or not is_rosbag(args.recording):
            raise SystemExit("hst replay: --map-topic reads the map of a ROS bag's --recording"
                             + (", in place of --scene-points: pass one of them" if args.scene_points else
                                f"; {args.recording} is no bag (give a map file with --scene-points FILE)"))
        rec = read_rosbag(args.recording, dt=args.dt, map_topic=args.map_topic, map_occupied=args.map_occupied,
                          map_spacing=args.map_spacing)
        print(f"{rec.name}: {count(len(rec.meta['scene_points']['x']), 'scene point')} from the bag's {args.map_topic}")
    else:
        rec = read_recording(args.recording, dt=args.dt)
    if args.scene_points:  # in place of the recording's own: handed to the model and drawn
        points = scene_points_file("replay", args.scene_points, args.map_spacing)
        rec, note = with_scene_points("replay", rec, points, args.scene_points)
        print(f"{rec.name}: {note[2:]}")
    res = replay(rec, predictor, args.out, every=args.every, gif_frames=args.gif_frames, occupancy=args.occupancy,
                 period=args.period, modes=args.modes, bag=args.bag, frame_id=args.frame_id,
                 html_frames=args.html_frames if args.html else 0,
                 model_name=str(args.pretrained or args.checkpoint or args.aoti),
                 collision_radius=args.collision_radius)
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
          + (f", {res.cov_scales}, {res.cov_scale_plot}" if res.cov_scales else "")
          + (f", {res.bag} (/hst/forecast, /hst/people)" if res.bag else "")
          + (f", {res.page} (open it in a browser)" if res.page else "")
          + (f", {res.collisions}" if res.collisions else "")
          + (f", {res.collision_plot}" if res.collision_plot else ""))
    if res.collisions:
        c = json.loads(res.summary.read_text())["collision"]
        print(f"the chance that anyone forecast comes within {c['radius']:g} m of the robot on its own path"
              + (f" (mapped through {args.collision_map})" if c.get("mapped") else "") + f", over "
              f"{c['steps']} prediction steps: mean {_number(c['predicted'])}, happened {_number(c['observed'])} "
              f"of the time; Brier skill {_number(c['skill'])} (1 perfect, 0 no better than that rate)")
    return 0


def _number(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _model_flags(p: argparse.ArgumentParser, aoti_use: str) -> None:
    """The Predictor's model and its options, for ``replay`` and ``serve``."""
    p.add_argument("--pretrained", help="a shipped model, e.g. eth_ucy-zara1")
    p.add_argument("--checkpoint", help="an HST run folder, checkpoint folder or model.safetensors")
    p.add_argument("--aoti", metavar="PKG", help=f"a compiled package (`hst export --out hst.pt2`): {aoti_use}")
    p.add_argument("--model-dt", type=positive(float),
                   help="the checkpoint's or package's seconds per step (default: what it recorded)")
    p.add_argument("--max-agents", type=positive(int), default=64, help="tracks per prediction, the closest first")
    p.add_argument("--max-gap", type=positive(float), metavar="S",
                   help="interpolate a track's positions across gaps of at most S seconds (default: 2 model steps)")
    scene_points_flags(p, "for a model that reads static scene points, its walls or map in the tracks' frame "
                          "(replay: in place of the recording's own)")
    p.add_argument("--scene-radius", type=positive(float), metavar="M",
                   help="hand the model only the scene points within M metres of the box around the people "
                        "(default: all)")
    p.add_argument("--collision-map", metavar="JSON",
                   help="map the chances of a collision through this map (hst calibrate --collision-map, fitted on "
                        "recordings of the place; default: the mixtures' own chances)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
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
    _model_flags(r, "replay what the robot runs, with its latency")
    map_topic_flags(r, ", in place of --scene-points")
    r.add_argument("--dt", type=positive(float), help="seconds per step of the recording (default: inferred)")
    r.add_argument("--out", required=True, help="output folder: predictions.parquet, summary.json, replay.gif")
    r.add_argument("--every", type=positive(int), default=1, help="predict every N frames (default 1)")
    r.add_argument("--period", type=float, metavar="S",
                   help="predict at most every S seconds instead (a robot's planning cycle; for logs stamped "
                        "detection by detection, where every distinct timestamp is a frame)")
    r.add_argument("--gif-frames", type=whole_number, default=60, help="frames in the GIF (0: none)")
    r.add_argument("--html", action="store_true",
                   help="also write OUT/replay.html: every prediction (up to --html-frames of them, evenly spaced) "
                        "to scrub through, play, pan and zoom in a browser; self-contained, nothing fetched")
    r.add_argument("--html-frames", type=positive(int), default=1000, metavar="N",
                   help="predictions on the --html page at most (default 1000; each holds the --modes K likeliest "
                        "modes, default 5)")
    r.add_argument("--collision-radius", type=positive(float), metavar="M",
                   help="for a recording with the robot's path: score each forecast's chance that anyone comes "
                        "within M metres of the robot on the path it then took, against what happened "
                        "(OUT/collisions.csv, the summary's collision)")
    r.add_argument("--occupancy", type=float, metavar="CELL_M",
                   help="draw the predicted people per square metre (a planner's cost map) beneath the tracks, "
                        "on cells of this size in metres (0.25, say)")
    r.add_argument("--modes", type=positive(int), metavar="K",
                   help="predictions.parquet keeps each prediction's K most likely modes only (default: all; "
                        "20 modes are 240 rows per track and prediction)")
    r.add_argument("--online-cov-scale", action="store_true",
                   help="scale the covariances at each future step by the factor that fitted that step of the "
                        "replay's own earlier forecasts best (Predictor(online_cov_scale=True)); summary.json "
                        "records the factors at the end, cov_scales.csv and cov_scales.png each prediction's")
    r.add_argument("--bag", choices=["ros2", "ros1"],
                   help="also write the forecasts (/hst/forecast) and the tracked people (/hst/people) as "
                        "visualization_msgs/MarkerArray on the recording's clock, for RViz or Foxglove: ros2, "
                        "a rosbag2 folder OUT/markers with MCAP storage; ros1, OUT/markers.bag (the ros extra)")
    r.add_argument("--frame-id", metavar="FRAME",
                   help="the frame the bag's markers are in (default: the recording's, as a bag converted by "
                        "hst data convert names it, else map)")
    r.set_defaults(func=cmd_replay)

    v = sub.add_parser("serve", help="the online Predictor for a robot stack in any language: a JSON object per "
                                     "line in (a frame of detections), a forecast per line out (docs/deploy.md)")
    _model_flags(v, "serve what the robot runs, with its latency")
    v.add_argument("--modes", type=positive(int), metavar="K", help="send the K most likely modes only (default all)")
    v.add_argument("--no-cov", action="store_true", help="leave the covariances out of the answers")
    v.add_argument("--port", type=whole_number, metavar="P",
                   help="listen for TCP connections on this port (0: a free one, printed) instead of reading stdin "
                        "and writing stdout; each connection gets its own tracks")
    v.add_argument("--host", default="127.0.0.1", help="--port: the address to listen on (default 127.0.0.1)")
    v.add_argument("--online-cov-scale", action="store_true",
                   help="scale the covariances at each future step by the factor that fitted that step of the "
                        "earlier forecasts of this stream best (Predictor(online_cov_scale=True))")
    v.set_defaults(func=cmd_serve)
