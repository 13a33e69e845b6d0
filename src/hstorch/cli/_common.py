"""What several of the ``hst`` commands share: tables, argument types, checks on models and data."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from .._summary import count
from ..data.dataset import WindowDataset
from ..data.maps import OCCUPIED, SPACING
from ..data.windows import WindowSpec
from ..eval.runner import model_spec

ETH_UCY_HORIZONS = (1.2, 2.4, 3.6, 4.8)
TABLE_KEYS = ("min_ade", "min_fde", "ml_ade", "ml_fde", "nll")


def model_kwargs(args: argparse.Namespace) -> dict:
    kw: dict = {}
    if args.model == "constant-velocity-sampled":
        kw["num_modes"] = args.num_modes
        kw["seed"] = args.seed
    return kw


def format_table(rows: dict[str, dict], keys: tuple[str, ...] = TABLE_KEYS, strip: str = "", digits: int = 3) -> str:
    """The metrics table; where some scored agents are not seen at the last predicted step (tracks that
    end early under score=future), an "at end" column says how many the FDEs count, and a line says why.
    ``strip``: a prefix the column heads go without; ``digits``: after the point."""
    final = any(r.get("num_agents_final", r["num_agents_scored"]) != r["num_agents_scored"] for r in rows.values())
    head = ["", "agents", *(["at end"] if final else []), *(k.removeprefix(strip) for k in keys)]
    lines = [head]
    for name, r in rows.items():
        lines.append([name, str(r["num_agents_scored"]),
                      *([str(r.get("num_agents_final", r["num_agents_scored"]))] if final else []),
                      *(f"{r[k]:.{digits}f}" if isinstance(r.get(k), float) and math.isfinite(r[k]) else "-"
                        for k in keys)])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    table = "\n".join("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(
        zip(line, widths, strict=True))) for line in lines)
    if final:
        fdes = " and ".join(k for k in keys if k.endswith("_fde")) or "the FDEs"
        table += (f"\nat end: the scored agents seen at the last predicted step, the only ones {fdes} count"
                  "\n(score=future: a scored agent's missing future steps are left out of the ADEs and NLL)")
    return table


def table_grid(args: argparse.Namespace, model_dt: float | None, command: str) -> float | None:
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


def whole_number(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def non_negative(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def positive(kind: type) -> Callable[[str], int | float]:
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


def unique_names(recs: list, paths: list[Path]) -> list[str]:
    """A row label per recording: its name, or its path where two recordings share a name."""
    names = [r.name for r in recs]
    return [str(p) if names.count(n) > 1 else n for n, p in zip(names, paths, strict=True)]


def same_step(command: str, model_dts: dict[str, float | None], data_dt: float | None, where: str) -> None:
    """Refuse models trained on another step than a benchmark's recordings: their windows would span other
    seconds than the model learnt, and its scores would mean nothing (a table is resampled instead)."""
    for name, dt in model_dts.items():
        if dt is not None and data_dt is not None and not math.isclose(dt, data_dt, rel_tol=1e-6):
            raise SystemExit(f"hst {command}: {name} predicts steps of {dt:g} s, and {where} has steps of "
                             f"{data_dt:g} s; evaluate it on recordings of its own step (--dataset table resamples "
                             "them), or train one on this step")


def near_robot_split(command: str, args: argparse.Namespace, model: object, spec: WindowSpec,
                      model_dts: dict[str, float | None], time_scale: float = 1.0) -> WindowDataset:
    """A split of converted JRDB or of the synthetic crowd (``args.dataset``) under the JRDB protocol (the
    7 m rule; the authors' keypoint subset with ``args.keypoint_subset``), checked against the models' step."""
    from ..data import crowd
    from ..data import jrdb_protocol as jp
    from ..data.resample import stretch_time

    if not args.data_root:
        made_by = "hst data convert --format jrdb" if args.dataset == "jrdb" else "hst data synth"
        raise SystemExit(f"hst {command} --dataset {args.dataset}: pass --data-root, the folder `{made_by}` wrote")
    load = jp.load_split if args.dataset == "jrdb" else crowd.load_split
    recs = [stretch_time(r, time_scale) for r in load(args.data_root, args.split)]
    ds = WindowDataset(recs, model_spec(model, spec),
                       transform=jp.eval_transform(getattr(args, "keypoint_subset", False)))
    same_step(command, model_dts, ds.dt, f"{args.dataset}/{args.split}")
    return ds


def same_scene(command: str, specs: dict[str, str], scene: str) -> None:
    """Refuse weights trained with another ETH/UCY scene held out: under leave-one-out, ``scene``'s
    recordings are among their training data, so no split of it is held out from them."""
    from ..train.checkpoint import held_out_scene

    for name, spec in specs.items():
        held = held_out_scene(spec)
        if held is not None and held != scene:
            raise SystemExit(f"hst {command}: {name} was trained with {held} held out, so the recordings of "
                             f"eth_ucy/{scene} are among its training data (eth_ucy/{held}/train holds them): "
                             f"its figures there would not be held-out results. Pass --scene {held}, or a model "
                             f"trained with {scene} held out (--pretrained eth_ucy-{scene}; --pretrained eth_ucy "
                             "for each scene's own)")


def spec_dt(spec: str | None) -> float | None:
    """Seconds per step of a shipped model (``eth_ucy``: the five of them) or of a checkpoint, as its training
    recorded (None: unknown, or no weights)."""
    from ..train.checkpoint import weights_dt

    if spec is None:
        return None
    return weights_dt("eth_ucy-zara1" if spec == "eth_ucy" else spec)


def image_out(what: str, path: str | Path) -> Path:
    """An image file to write (:func:`hstorch.viz.image_path`), or the command's refusal."""
    from ..viz import image_path

    try:
        return image_path(path)
    except ValueError as e:
        raise SystemExit(f"hst {what}: {e}") from None


def not_over_input(cmd: str, source: str | Path, out: str | Path) -> None:
    """Refuse an output path that is the command's input file (it would be lost)."""
    if Path(out).resolve() == Path(source).resolve():
        raise SystemExit(f"hst {cmd}: --out {out} is the input file itself, which would be lost; name another file")


def short_horizon(num_future: int, dt: float) -> str | None:
    """A note when a log's own step looks under 2 s ahead (a 15 Hz log's 12 steps: 0.8 s), naming the
    resampling that looks as far as the ETH/UCY protocol; None otherwise."""
    if num_future * dt >= 2.0:
        return None
    return (f"note: {num_future} future steps of {dt:.4g} s look {num_future * dt:.3g} s ahead; --resample 0.4 "
            f"looks {num_future * 0.4:.3g} s ahead, as the ETH/UCY protocol and the shipped models do")


SPLIT_JUMPS_HELP = ("--dataset table: cut a track where it jumps (over 1.5 m at over 10 m/s between two observations: "
                    "a tracker's id switch), as `hst data convert --split-jumps` does")


def split_jumps_flag(parser: argparse.ArgumentParser) -> None:
    """``--split-jumps`` (None when not given: a resumed run takes its own)."""
    parser.add_argument("--split-jumps", action="store_true", default=None, help=SPLIT_JUMPS_HELP)


def eth_ucy_root(data_root: str | None, command: str) -> Path:
    """``--data-root`` of an ETH/UCY command, which must be a folder; a message that says where to get it."""
    root = Path(data_root or "")
    if not data_root or not root.is_dir():
        what = "is not a folder" if data_root else "(the ETH/UCY files) is needed"
        raise SystemExit(f"hst {command}: --data-root {data_root or 'DIR'} {what}. Get the data with "
                         "`hst data download eth_ucy --to DIR`, then pass --data-root DIR")
    return root


def scene_points_flags(p: argparse.ArgumentParser, what: str) -> None:
    """``--scene-points FILE`` (``what`` they are for) and ``--map-spacing``."""
    p.add_argument("--scene-points", metavar="FILE",
                   help=f"{what}: a table with x and y (CSV or Parquet), a .npy [P, 2], or a robot's map (the "
                        ".yaml ROS's map_saver writes: its occupied cells)")
    p.add_argument("--map-spacing", type=positive(float), default=SPACING, metavar="M",
                   help="--scene-points of a map: metres between its points (default 0.25, as the crowd's walls)")


def map_topic_flags(p: argparse.ArgumentParser, note: str = "") -> None:
    """``--map-topic`` (a bag's map as the static scene points) and ``--map-occupied``, beside
    :func:`scene_points_flags`."""
    p.add_argument("--map-topic", metavar="TOPIC",
                   help="ROS bags: a nav_msgs/OccupancyGrid topic of the bag (/map): its last map's occupied cells, "
                        "a point per --map-spacing metres, become the recording's static scene points, put in its "
                        f"frame through /tf{note}")
    p.add_argument("--map-occupied", type=positive(float), default=OCCUPIED, metavar="P",
                   help="--map-topic: cells occupied above this probability are walls (default 0.65, map_server's)")


def scene_points_file(command: str, path: str, spacing: float) -> np.ndarray:
    """The ``--scene-points`` file's ``[P, 2]`` points, or a SystemExit naming the file and what is wrong."""
    from ..deploy.predictor import read_scene_points

    try:
        return read_scene_points(path, spacing)
    except (FileNotFoundError, ValueError) as e:  # (the message names the file)
        raise SystemExit(f"hst {command}: --scene-points {e}") from None


def with_scene_points(command: str, rec, points: np.ndarray, source: str):  # noqa: ANN001, ANN201
    """``rec`` carrying ``points`` as its static scene (``meta["scene_points"]``), and what to report: how
    many, whose they replace, and a warning on stderr for points nowhere near the tracks (another frame)."""
    meta = dict(rec.meta) if isinstance(rec.meta, dict) else {}
    old = rec.scene_points()
    meta["scene_points"] = {"x": points[:, 0].tolist(), "y": points[:, 1].tolist()}
    meta.pop("map_topic", None)  # (a bag's map they replace)
    xy = rec.tracks[["x", "y"]].to_numpy(np.float64)
    xy = xy[np.isfinite(xy).all(1)]
    if len(xy):
        lo, hi = xy.min(0) - NEAR_TRACKS, xy.max(0) + NEAR_TRACKS
        if not ((points >= lo) & (points <= hi)).all(1).any():
            print(f"hst {command}: warning: no scene point of {source} lies within {NEAR_TRACKS:g} m of "
                  f"{rec.name or 'the recording'}'s tracks (x {xy[:, 0].min():.1f} to {xy[:, 0].max():.1f}, "
                  f"y {xy[:, 1].min():.1f} to {xy[:, 1].max():.1f}; the points x {points[:, 0].min():.1f} to "
                  f"{points[:, 0].max():.1f}, y {points[:, 1].min():.1f} to {points[:, 1].max():.1f}): are they in "
                  "another frame? (ROS bags: hst data convert --frame puts the people in the map's)", file=sys.stderr)
    note = f"; {count(len(points), 'scene point')} from {source}"
    if old is not None:
        note += f" (in place of its own {len(old)})"
    return replace(rec, meta=meta), note


NEAR_TRACKS = 20.0  # metres: scene points further than this from every track are another frame's
