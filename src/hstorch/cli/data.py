"""``hst data``: convert, synthesise or download data."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from .._summary import count
from ..data import eth_ucy
from ..data.readers import READERS, quiet_jump_warning, read_recording, recording_files
from ..data.rosbag import is_rosbag, read_rosbag
from ..data.schema import DataFormatError, split_at_jumps
from ._common import (
    map_topic_flags,
    non_negative,
    positive,
    scene_points_file,
    scene_points_flags,
    whole_number,
    with_scene_points,
)


def cmd_convert_jrdb(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..data.jrdb_convert import check_files, convert_scene, test_scenes, train_scenes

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
        if args.scene_points:
            raise SystemExit("hst data convert --format jrdb: --scene-points is for your own logs; a JRDB scene's "
                             "static points come from its lidar scans (--pointclouds)")
        return cmd_convert_jrdb(args)
    if not args.input:
        raise SystemExit("hst data convert: name the files or folders to convert")
    if args.map_topic and args.scene_points:
        raise SystemExit("hst data convert: --map-topic (the bag's map) or --scene-points FILE, not both")
    out = Path(args.out)
    if out.is_file() and out.suffix != ".parquet":
        raise SystemExit(f"hst data convert: --out {out} is a file; name a folder, or a .parquet file for one input")
    if out.suffix == ".parquet" and len(args.input) > 1:
        raise SystemExit(f"hst data convert: --out {out} is one .parquet file for {len(args.input)} inputs; name a "
                         "folder")
    targets: list[tuple[Path, Path]] = []
    for src in map(Path, args.input):
        if src.is_dir() and not is_rosbag(src):
            if out.suffix == ".parquet":
                raise SystemExit(f"hst data convert: {src} is a folder; --out names the folder its Parquet files go "
                                 "to")
            try:
                files = recording_files([src], args.format)
            except FileNotFoundError as e:
                raise SystemExit(f"hst data convert: {e}") from None
            # an output folder inside the input folder: what an earlier run wrote there is no input
            files = [p for p in files if not p.resolve().is_relative_to(out.resolve())] or files
            targets += [(p, out / p.relative_to(src).with_name(f"{p.stem}.parquet")) for p in files]
        elif src.exists():
            targets.append((src, out if out.suffix == ".parquet" else out / f"{src.stem}.parquet"))
        else:
            raise SystemExit(f"hst data convert: {src}: no such file or folder")
    if args.map_topic and (tables := [str(p) for p, _ in targets if not is_rosbag(p)]):
        raise SystemExit(f"hst data convert: --map-topic reads a ROS bag's map; {', '.join(tables[:3])} "
                         f"{'is no bag' if len(tables) == 1 else f'({len(tables)} files) are no bags'} (give a map "
                         "file with --scene-points FILE)")
    sources: dict[Path, Path] = {}
    for path, dest in targets:  # before anything is written: no input overwritten, no output written twice
        if dest.resolve() == path.resolve():
            raise SystemExit(f"hst data convert: {path} would be written over itself; pass another --out")
        if dest.resolve() in sources:
            raise SystemExit(f"hst data convert: {sources[dest.resolve()]} and {path} would both be written to "
                             f"{dest}; convert them to separate --out folders")
        sources[dest.resolve()] = path
    # read before anything is written: a bad file stops the command
    points = scene_points_file("data convert", args.scene_points, args.map_spacing) if args.scene_points else None
    failed: list[Path] = []
    for path, dest in targets:
        try:
            with quiet_jump_warning(args.split_jumps):  # the jumps are cut below and counted
                rec = _read(path, args, format=args.format, dt=args.dt, time_unit=args.time_unit)
            cuts = 0
            if args.split_jumps:  # before resampling, which would interpolate across a jump
                tracks, cuts = split_at_jumps(rec.tracks)
                rec = replace(rec, tracks=tracks)
            if args.resample is not None or (rec.num_rows and not rec.on_grid()):
                from ..data.resample import to_grid

                grid = to_grid(rec, args.resample)  # irregular timestamps: onto the log's own step
                if grid.tracks is not rec.tracks:  # resampled, not kept or relabelled
                    grid.meta["dt_source"] = f"resampled from {grid.meta['resampled_from_dt']:g} s"
                rec = grid
        except ImportError as e:  # the ros extra
            raise SystemExit(f"hst data convert: {path}: {e}") from None
        except (DataFormatError, ValueError) as e:  # one bad log of a folder: the others are still converted
            if len(targets) == 1:
                raise
            print(f"hst data convert: error: {e}", file=sys.stderr)
            failed.append(path)
            continue
        note = ""
        if points is not None:
            rec, note = with_scene_points("data convert", rec, points, args.scene_points)
        elif args.map_topic:
            note = f"; {count(len(rec.meta['scene_points']['x']), 'scene point')} from the bag's {args.map_topic}"
        rec.to_parquet(dest)
        print(f"{path} -> {dest}: {count(rec.num_rows, 'row')}, {count(rec.tracks['agent_id'].nunique(), 'agent')}, "
              f"dt={f'{rec.dt:.6g}' if rec.dt else 'unknown'} s ({rec.meta.get('dt_source', '')})"
              + (f"; cut {count(cuts, 'jump')} (a track's rows from its k-th jump on: id <id>~k)" if cuts else "")
              + note)
    if failed:
        raise SystemExit(f"hst data convert: converted {len(targets) - len(failed)} of {count(len(targets), 'file')}; "
                         f"{len(failed)} could not be read (the errors above), nothing written for them: "
                         + ", ".join(map(str, failed)))
    return 0


def _read(path: Path, args: argparse.Namespace, format: str = "auto", **kwargs):  # noqa: ANN202, A002
    """One recording; a ROS bag with the command's --topic, --frame, --robot-frame, --marker-ns and (convert)
    --map-topic."""
    if format == "rosbag" or (format == "auto" and is_rosbag(path)):
        maps = ({"map_topic": args.map_topic, "map_occupied": args.map_occupied, "map_spacing": args.map_spacing}
                if getattr(args, "map_topic", None) else {})
        return read_rosbag(path, topic=args.topic, frame=args.frame, robot_frame=args.robot_frame,
                           marker_ns=args.marker_ns, dt=kwargs.get("dt"), **maps)
    return read_recording(path, format=format, **kwargs)


def cmd_info(args: argparse.Namespace) -> int:
    """What each recording or bag holds."""
    from ..data.rosbag import describe_bag

    try:
        inputs = recording_files(args.input)  # a folder: the recordings and bags under it
    except FileNotFoundError as e:
        raise SystemExit(f"hst data info: {e}") from None
    for i, src in enumerate(inputs):
        if i:
            print()
        try:
            if is_rosbag(src) and not args.read:
                _print_bag(describe_bag(src))
                continue
            rec = _read(src, args)
        except ImportError as e:
            raise SystemExit(f"hst data info: {src}: {e}") from None
        except FileNotFoundError as e:
            raise SystemExit(f"hst data info: {e}") from None
        _print_recording(src, rec)
    return 0


def _print_bag(info: dict) -> None:
    print(f"{info['path']}: {info['seconds']:.1f} s, {count(info['messages'], 'message')}")
    width = max((len(t["topic"]) for t in info["topics"]), default=5)
    for t in info["topics"]:
        rate = f"{t['rate_hz']:7.2f} Hz" if t["rate_hz"] is not None else "      - Hz"
        people = (f"  people: {t['people_per_message']:.1f} a message, in {', '.join(t['frames']) or '(no frame)'}"
                  if "frames" in t else "")
        if len(t.get("marker_ns", ())) > 1:  # a sphere and a label per person: --marker-ns picks the people
            people += f" (markers of {len(t['marker_ns'])} namespaces: {', '.join(t['marker_ns'])}; --marker-ns NS)"
        camera = ""
        if "camera_frame" in t:
            where = "in /tf" if t["camera_in_tf"] else "not in /tf: hst pose --bag cannot place it"
            k = f"CameraInfo on {t['camera_info']}" if t["camera_info"] else "no CameraInfo beside it"
            camera = f"  camera: frame {t['camera_frame'] or '(none)'} ({where}), {k}"
        print(f"  {t['topic']:<{width}}  {t['messages']:>7}  {rate}  {t['type']}{people}{camera}")
    if info["tf"]:
        print("  tf:")
        for e in info["tf"]:
            kind = f"moving, {e['rate_hz']:.1f} Hz" if e["moving"] and e["rate_hz"] else ("moving" if e["moving"]
                                                                                          else "static")
            print(f"    {e['parent']} -> {e['frame']} ({kind})")
    found = [t for t in info["topics"] if "frames" in t]
    if not found:
        print("  no topic holds a list of people (docs/data.md, \"ROS bags\")")
    else:
        topic = "" if len(found) == 1 else f" --topic {found[0]['topic']}"
        spaces = found[0].get("marker_ns", [])
        ns = f" --marker-ns {'people' if 'people' in spaces else 'NS'}" if len(spaces) > 1 else ""
        print(f"  convert: hst data convert {info['path']}{topic}{ns} --out DIR   (the people in the tf tree's "
              "fixed frame; --frame F to choose)")
        cameras = [t["topic"] for t in info["topics"] if t["type"] in ("sensor_msgs/msg/Image",
                                                                         "sensor_msgs/msg/CompressedImage")]
        if cameras:
            print(f"  keypoints: hst pose --bag {info['path']}{topic} --image-topic {cameras[0]} --out OUT.parquet   "
                  "(the people found in the camera's images; the pose extra, docs/pose.md)")
        maps = [t["topic"] for t in info["topics"] if t["type"].endswith("OccupancyGrid")]
        if maps:
            print(f"  map: add --map-topic {maps[0]} to convert for its walls as the recordings' static scene points "
                  "(for a model that reads them: crowd-position-walls)")


def _print_recording(src: Path, rec) -> None:  # noqa: ANN001
    t = rec.tracks
    span = float(t.timestamp.max() - t.timestamp.min()) if len(t) else 0.0
    dt = f"{rec.dt:.6g} s" if rec.dt else "unknown"
    print(f"{src}: {count(rec.num_rows, 'row')}, {count(t['agent_id'].nunique(), 'agent')}, {span:.1f} s; dt {dt} "
          f"({rec.meta.get('dt_source', '')}); {'on' if rec.on_grid() else 'not on'} a common grid")
    if len(t):
        per_agent = t.groupby("agent_id").size()
        print(f"  rows per agent: median {per_agent.median():g}, max {per_agent.max()}; at most "
              f"{t.groupby('timestamp').size().max()} agents at one time")
    if rec.has_keypoints:
        from ..data.schema import KEYPOINT_COLUMNS

        print(f"  keypoints at {t[list(KEYPOINT_COLUMNS)].notna().all(axis=1).mean():.0%} of the rows")
    if rec.has_head_yaw:
        print(f"  head yaw at {t['head_yaw'].notna().mean():.0%} of the rows")
    meta = rec.meta if isinstance(rec.meta, dict) else {}
    if meta.get("frame") or meta.get("topic"):
        print(f"  from topic {meta.get('topic')}, in frame {meta.get('frame')}")
    if meta.get("robot"):
        print(f"  the robot's path: {count(len(meta['robot']['timestamp']), 'position')}")
    if (points := rec.scene_points()) is not None:
        source = rec.meta.get("map_topic") if isinstance(rec.meta, dict) else None
        print(f"  static scene points: {len(points)}" + (f" (the bag's map on {source})" if source else ""))


def cmd_synth(args: argparse.Namespace) -> int:
    from ..data.crowd import SPLITS, CrowdConfig, write_benchmark

    splits = dict(SPLITS)
    for name, n in (("train", args.train), ("val", args.val), ("test", args.test)):
        if n is not None:
            splits[name] = n
    if not sum(splits.values()):
        raise SystemExit("hst data synth: --train, --val and --test are all 0: nothing to write")
    cfg = CrowdConfig(duration_s=args.minutes * 60.0, random_hall=args.halls in ("random", "cluttered"),
                      clutter=args.halls == "cluttered", robot_repulsion=args.robot_repulsion)
    written = write_benchmark(args.out, seed=args.seed, cfg=cfg, splits=splits)
    for split, files in written.items():
        print(f"{split}: {len(files)} recording(s) of {args.minutes:g} min in {Path(args.out) / split}"
              + (f", each in a hall of its own random shape{', pillars and furniture in it' if cfg.clutter else ''} "
                 "(meta hall, its walls as scene_points)" if cfg.random_hall else ""))
    if args.rosbag:  # the same recordings as a robot logs them, to try the bag workflow (docs/data.md)
        from ..data.rosbag import write_rosbag
        from ..data.schema import Recording

        for split, files in written.items():
            for f in files:
                try:
                    write_rosbag(Recording.from_parquet(f), Path(args.rosbag) / split / f"{f.stem}.bag")
                except (ImportError, FileExistsError) as e:
                    raise SystemExit(f"hst data synth --rosbag: {e}") from None
        print("and as ROS 1 bags (people_msgs/People in base_link, /tf odom -> base_link, the walls on /map) in "
              f"{args.rosbag}/<split>/: try `hst data info` and `hst data convert` on them")
    print(f"train on it with `hst train --config jrdb --dataset crowd --data-root {args.out} --out RUN "
          "--max-steps 1600 --max-minutes 40` (docs/crowd.md has the settings of its results)")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    try:
        dest = eth_ucy.download(args.to, base_url=args.base_url)
    except ConnectionError as e:
        print(f"hst data download: {e}", file=sys.stderr)
        return 1
    print(f"ETH/UCY files are in {dest}; use --data-root {dest}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    data = sub.add_parser("data", help="convert or download data").add_subparsers(dest="data_command",
                                                                                  required=True)
    c = data.add_parser("convert", help="convert a supported format into canonical Parquet")
    c.add_argument("input", nargs="*", help="files, or folders converted recursively")
    c.add_argument("--out", required=True, help="output folder (or a .parquet file for one input file)")
    c.add_argument("--format", default="auto", choices=["auto", *sorted(READERS), "jrdb"])
    c.add_argument("--root", help="--format jrdb: the JRDB folder (train_dataset/, test_dataset/, processed/)")
    c.add_argument("--tracker", default="ss3d_mot", help="--format jrdb: the tracker folder for the test scenes")
    c.add_argument("--from-labels", action="store_true",
                   help="--format jrdb: train tracks from the hand labels, not from matched detections")
    c.add_argument("--max-distance", type=positive(float), default=15.0, help="--format jrdb: metres from the robot")
    c.add_argument("--pointclouds", action="store_true",
                   help="--format jrdb: also read pointclouds/lower_velodyne/ into each scene's static points "
                        "(meta scene_points; needs the jrdb extra)")
    c.add_argument("--pointcloud-every", type=positive(int), default=15,
                   help="--format jrdb --pointclouds: read every n-th scan (default 15, one per second)")
    c.add_argument("--topic", help="ROS bags: the topic of tracked people (default: the one whose messages hold a "
                                   "list of people)")
    c.add_argument("--frame", help="ROS bags: the fixed frame to put the people in through /tf (default: the tf "
                                   "tree's root when their own frame moves in it, such as odom or map)")
    c.add_argument("--robot-frame", help="ROS bags: the robot's frame, whose path is kept with the recording "
                                         "(default: base_footprint or base_link)")
    c.add_argument("--marker-ns", help="ROS bags of visualization_msgs/MarkerArray: the namespace of the markers "
                                       "that are the people")
    c.add_argument("--dt", type=positive(float), help="seconds per step (default: inferred and reported)")
    c.add_argument("--time-unit", default="s", choices=["s", "ms", "us", "ns"],
                   help="the unit of a table's timestamps (written as seconds)")
    c.add_argument("--resample", type=positive(float), metavar="DT",
                   help="write the recordings on a grid of DT seconds (positions interpolated within tracks; "
                        "files whose timestamps lie on no grid are resampled to their own step by default)")
    c.add_argument("--split-jumps", action="store_true",
                   help="cut a track where it jumps (over 1.5 m at over 10 m/s between two observations: a "
                        "tracker's id switch); the rows after the k-th jump get the id <id>~k")
    scene_points_flags(c, "static scene points every recording carries (meta scene_points, for a model with "
                          "scene_encoder='points'), in the recordings' frame")
    map_topic_flags(c, " (--frame the map's frame keeps them still)")
    c.set_defaults(func=cmd_convert)

    i = data.add_parser("info", help="what recordings and ROS bags hold (for a bag: its topics, which hold "
                                     "people, and its tf tree)")
    i.add_argument("input", nargs="+", help="recordings or bags")
    i.add_argument("--read", action="store_true", help="for a bag: read its people as hst data convert would "
                                                       "and describe that recording")
    for flag in ("--topic", "--frame", "--robot-frame", "--marker-ns"):
        i.add_argument(flag, help=f"with --read: as hst data convert {flag}")
    i.set_defaults(func=cmd_info)

    sy = data.add_parser("synth", help="write the synthetic crowd benchmark with pose cues")
    sy.add_argument("--out", required=True, help="output folder: train/, val/, test/ recordings")
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--minutes", type=positive(float), default=3.0, help="length of each recording (default 3)")
    sy.add_argument("--train", type=whole_number, help="training recordings (default 10)")
    sy.add_argument("--val", type=whole_number, help="validation recordings (default 3)")
    sy.add_argument("--test", type=whole_number, help="test recordings (default 3)")
    sy.add_argument("--halls", choices=["benchmark", "random", "cluttered"], default="benchmark",
                    help="benchmark: every recording in the benchmark's 20 m x 14 m hall (default); random: "
                         "each in a hall of its own random shape (12-28 m by 10-18 m, 2-4 doors, 1-3 partitions, "
                         "drawn from its seed), for models that read walls to learn walls, not one hall; "
                         "cluttered: random halls with 2-5 round pillars and 1-3 tables at any angle standing "
                         "in them, walls of shapes the benchmark's straight ones are not")
    sy.add_argument("--robot-repulsion", type=non_negative, default=0.0, metavar="S",
                    help="how strongly people keep out of the robot's way (its repulsion, as a person's is 2; "
                         "default 0: they walk as if it were not there, the benchmark)")
    sy.add_argument("--rosbag", metavar="DIR", help="also write each recording as a ROS 1 bag under DIR/<split>/, "
                                                    "as a robot would log it, the hall's walls as a map on /map "
                                                    "(the ros extra)")
    sy.set_defaults(func=cmd_synth)

    dl = data.add_parser("download", help="fetch a public benchmark")
    dl.add_argument("dataset", choices=["eth_ucy"])
    dl.add_argument("--to", required=True, help="destination folder")
    dl.add_argument("--base-url", default=eth_ucy.SOURCE_URL, help=argparse.SUPPRESS)
    dl.set_defaults(func=cmd_download)
