"""``hst pose``: keypoints and head yaw for a track table, from images."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._common import not_over_input, positive


def cmd_pose(args: argparse.Namespace) -> int:
    not_over_input("pose", args.tracks, args.out)
    from ..pose.extract import PoseUnavailableError

    partial = Path(f"{args.out}.partial.npz")  # what a run stopped part way estimated: the next one goes on
    try:
        from ..pose.tracks import add_keypoints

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


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    po = sub.add_parser("pose", help="add 3-D keypoints and head yaw to a track table from images (pose extra)")
    po.add_argument("--images", required=True, help="folder the table's 'image' column is relative to")
    po.add_argument("--tracks", required=True, help="track table (.csv/.parquet) with image and box columns")
    po.add_argument("--out", required=True, help="the canonical recording to write (.parquet)")
    po.add_argument("--camera", help="JSON with intrinsics and camera_to_world (3 x 3 each)")
    po.add_argument("--min-confidence", type=float, default=0.5, help="below this a pose becomes NaN")
    po.add_argument("--box-margin", type=float, default=0.0,
                    help="widen each box by this fraction of its size on each side before cropping (default 0)")
    po.add_argument("--dt", type=positive(float), help="seconds per step (default: inferred)")
    po.set_defaults(func=cmd_pose)
