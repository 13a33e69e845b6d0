"""``hst pose``: keypoints and head yaw for a track table from its images, or for a ROS bag's people from its
camera."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from .._summary import count
from ..data.schema import KEYPOINT_COLUMNS, DataFormatError, Recording
from ._common import not_over_input, positive


def cmd_pose(args: argparse.Namespace) -> int:
    if args.bag is not None:
        if args.tracks is not None or args.images is not None:
            raise SystemExit("hst pose: give --bag (the people and the images of a ROS bag) or --tracks and "
                             "--images (a track table and its image files), not both")
        if args.image_topic is None:
            raise SystemExit("hst pose --bag: name the camera's image topic, --image-topic T (hst data info BAG "
                             "lists the bag's topics)")
        if args.out is None and args.preview is None:
            raise SystemExit("hst pose --bag: give --out (the recording to write) or --preview DIR (pictures of "
                             "the boxes, to check the camera and /tf first), or both")
        source = args.bag
    else:
        missing = [f for f, v in (("--tracks", args.tracks), ("--images", args.images)) if v is None]
        if missing:
            raise SystemExit(f"hst pose: {' and '.join(missing)} missing: give a track table and its images "
                             "(--tracks, --images) or a ROS bag (--bag, --image-topic)")
        if args.out is None:
            raise SystemExit("hst pose: --out missing: the recording to write (.parquet)")
        stray = [f for f, v in (("--image-topic", args.image_topic), ("--camera-info-topic", args.camera_info_topic),
                                ("--preview", args.preview), ("--camera-frame", args.camera_frame),
                                ("--topic", args.topic), ("--frame", args.frame), ("--robot-frame", args.robot_frame),
                                ("--marker-ns", args.marker_ns)) if v is not None]
        if stray:
            raise SystemExit(f"hst pose: {', '.join(stray)} go with --bag")
        source = args.tracks
    if args.out is not None:
        not_over_input("pose", source, args.out)
    from ..pose.extract import PoseUnavailableError

    if args.bag is not None:
        try:
            return _pose_bag(args)
        except ImportError as e:  # the ros extra, or the pose extra
            raise SystemExit(f"hst pose: {e}") from None

    from ..pose.tracks import add_keypoints

    try:
        done = _estimate(args.out, lambda partial: add_keypoints(
            args.tracks, args.images, camera=args.camera, min_confidence=args.min_confidence, dt=args.dt,
            resume=partial, box_margin=args.box_margin or 0.0))
    except PoseUnavailableError as e:
        raise SystemExit(f"hst pose: {e}") from None
    if done is None:
        return 130
    rec, out = done
    info = rec.meta["pose"]
    n = info["kept"]
    kept = f"; the table's own keypoints or head yaw kept at {n} other row{'s' * (n != 1)}" if n else ""
    print(f"{args.tracks}: keypoints for {info['found']} of {info['estimated']} crops "
          f"({rec.num_rows} rows{kept}) -> {out}")
    return 0


def _estimate(out: str | Path, run: Callable[[Path], Recording]) -> tuple[Recording, Path] | None:
    """``run(partial)`` written to ``out``, with ``OUT.partial.npz`` for what a run stopped part way
    estimated (the next run goes on from it; removed once the output is written). None on Ctrl-C."""
    partial = Path(f"{out}.partial.npz")
    try:
        rec = run(partial)
    except KeyboardInterrupt:
        if partial.is_file():
            print(f"\nhst pose: stopped; the crops estimated so far are kept in {partial}: the same command "
                  "goes on from there", file=sys.stderr)
        return None
    written = rec.to_parquet(out)
    partial.unlink(missing_ok=True)
    return rec, written


def _pose_bag(args: argparse.Namespace) -> int:
    """``hst pose --bag``: a bag, or every bag under a folder (one output file per bag, under --out)."""
    from ..data.readers import recording_files
    from ..data.rosbag import is_rosbag

    src = Path(args.bag)
    if not src.exists():
        raise SystemExit(f"hst pose: --bag {src}: no such file or folder")
    if is_rosbag(src):
        targets = [(src, None if args.out is None else Path(args.out),
                    None if args.preview is None else Path(args.preview))]
    else:
        if not src.is_dir():
            raise SystemExit(f"hst pose: --bag {src} is not a ROS bag (a .bag file or a ROS 2 bag folder) nor a "
                             "folder of them")
        if args.out is not None and Path(args.out).suffix == ".parquet":
            raise SystemExit(f"hst pose: --bag {src} is a folder of bags; --out names the folder their Parquet "
                             "files go to")
        try:
            bags = recording_files([src], "rosbag")
        except FileNotFoundError as e:
            raise SystemExit(f"hst pose: {e}") from None
        rel = [b.relative_to(src) for b in bags]
        targets = [(b, None if args.out is None else Path(args.out) / r.with_name(f"{r.stem}.parquet"),
                    None if args.preview is None else Path(args.preview) / r.with_name(r.stem))
                   for b, r in zip(bags, rel, strict=True)]
    failed = []
    for bag, out, preview in targets:
        try:
            if _pose_one_bag(args, bag, out, preview) == 130:
                return 130
        except (DataFormatError, ValueError) as e:  # one bad bag of a folder: the others are still posed
            if len(targets) == 1:
                raise
            print(f"hst pose: error: {e}", file=sys.stderr)
            failed.append(bag)
    if failed:
        raise SystemExit(f"hst pose: {len(targets) - len(failed)} of {len(targets)} bags done; {len(failed)} could "
                         "not be (the errors above), nothing written for them: " + ", ".join(map(str, failed)))
    return 0


def _pose_one_bag(args: argparse.Namespace, bag: Path, out: Path | None, preview: Path | None) -> int:
    """One bag: plan the crops, draw the preview, run the estimator (with an output file)."""
    from ..pose.bag import add_keypoints_from_bag, plan_crops, preview_crops

    plan = plan_crops(bag, args.image_topic, topic=args.topic, frame=args.frame, robot_frame=args.robot_frame,
                      marker_ns=args.marker_ns, camera_info_topic=args.camera_info_topic, camera=args.camera,
                      person_height=args.person_height, max_offset=args.max_offset, dt=args.dt,
                      camera_frame=args.camera_frame)
    said = {"no image": f"no image within {args.max_offset:g} s", "no tf": "no camera pose in /tf",
            "behind": "behind the camera", "outside": "out of its view", "small": "too far (box under 40 px)",
            "occluded": "occluded by a nearer person"}
    parts = [f"{n} {said[k]}" for k, n in plan.without_crop().items() if n]
    no_crop = f"; no crop: {', '.join(parts)}" if parts else ""
    jobs = plan.jobs
    cams = [(c.topic, sum(1 for k, _, _ in jobs if k == i), len({b for k, b, _ in jobs if k == i}))
            for i, c in enumerate(plan.cameras)]
    on = ", ".join(f"{count(n, 'crop')} of {count(m, 'image')} on {t}" for t, n, m in cams)
    if out is None:
        pics = preview_crops(plan, preview, count=args.preview_count)
        print(f"{bag}: {on} for {plan.rec.num_rows} rows{no_crop}; {count(len(pics), 'picture')} of the boxes in "
              f"{preview}/ (green: a crop; they should sit on the people). Add --out OUT.parquet to estimate")
        return 0
    done = _estimate(out, lambda partial: add_keypoints_from_bag(
        bag, args.image_topic, min_confidence=args.min_confidence,
        box_margin=0.1 if args.box_margin is None else args.box_margin, resume=partial, plan=plan))
    if done is None:
        return 130
    rec, written = done
    info = rec.meta["pose"]
    pics = ""
    if preview is not None:
        found = rec.tracks[list(KEYPOINT_COLUMNS[:1])].notna().to_numpy()[:, 0]
        n = len(preview_crops(plan, preview, count=args.preview_count, found=found))
        pics = f"; {count(n, 'picture')} of the boxes in {preview}/"
    print(f"{bag}: keypoints at {info['found']} of {info['rows']} rows from {on}{no_crop} -> {written}{pics}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    po = sub.add_parser("pose", help="add 3-D keypoints and head yaw to a track table from images, or to a ROS "
                                     "bag's people from its camera (pose extra)")
    po.add_argument("--images", help="folder the table's 'image' column is relative to")
    po.add_argument("--tracks", help="track table (.csv/.parquet) with image and box columns")
    po.add_argument("--bag", help="a ROS bag (ROS 1 .bag or ROS 2 folder; the ros extra too): its tracked people, "
                                  "found in its camera images through /tf (docs/pose.md); a folder of bags: "
                                  "one output file each, under --out")
    po.add_argument("--out", help="the canonical recording to write (.parquet)")
    po.add_argument("--camera", help="JSON with intrinsics and camera_to_world (3 x 3 each); with --bag, "
                                     "intrinsics only (for a bag without CameraInfo)")
    po.add_argument("--min-confidence", type=float, default=0.5, help="below this a pose becomes NaN")
    po.add_argument("--box-margin", type=float,
                    help="widen each box by this fraction of its size on each side before cropping (default 0; "
                         "0.1 with --bag)")
    po.add_argument("--dt", type=positive(float), help="seconds per step (default: inferred)")
    bag = po.add_argument_group("ROS bags (--bag)")
    bag.add_argument("--image-topic", nargs="+", metavar="TOPIC",
                     help="the camera's sensor_msgs/Image or CompressedImage topic; several cameras' topics: each "
                          "row takes the one where the person's box is largest")
    bag.add_argument("--camera-info-topic", nargs="+", metavar="TOPIC",
                     help="their CameraInfo, one per image topic (default: each image topic's sibling camera_info)")
    bag.add_argument("--camera-frame", nargs="+", metavar="FRAME",
                     help="the optical frame (x right, y down, z forward) of each image topic, for images "
                          "stamped with another frame_id (default: their frame_id)")
    bag.add_argument("--topic", help="the tracked people (default: the one topic whose messages hold people)")
    bag.add_argument("--frame", help="the fixed frame (default: as hst data convert)")
    bag.add_argument("--robot-frame", help="the robot's frame (default: base_footprint or base_link)")
    bag.add_argument("--marker-ns", help="for a MarkerArray: the namespace of the markers that are the people")
    bag.add_argument("--person-height", type=positive(float), default=1.8,
                     help="metres: the height of the box a person's position is projected to (default 1.8)")
    bag.add_argument("--preview", metavar="DIR",
                     help="draw each person's box on some of the images (PNGs in DIR), to check the camera and "
                          "/tf; without --out, only that (no pose extra needed)")
    bag.add_argument("--preview-count", type=positive(int), default=6, help="how many images --preview draws")
    bag.add_argument("--max-offset", type=positive(float), default=0.1,
                     help="seconds between a row's stamp and its image at most (default 0.1)")
    po.set_defaults(func=cmd_pose)
