"""What a robot's map update costs the ROS nodes: ``map_points`` (a ``nav_msgs/OccupancyGrid`` into the
static scene points, :mod:`hstorch.data.maps`) on SLAM-sized grids, against the version before 2026-12-25
(a unique over (column, row) pairs of squares and ``np.add.at``), interleaved in the same run; both must
give the same points.

    python benchmarks/map_points.py [--sides 50 100 200] [--resolution 0.05] [--spacing 0.25] [--repeats 5]

The map: a square of side S metres, a ring of unknown cells 5 m wide around it, walls 0.15 m thick every
10 m both ways and 0.5% of the free cells occupied at random (clutter), as SLAM publishes it (values 0,
100 and -1, int8 as rclpy gives them). A SLAM node publishes its whole grid at each update (every few
seconds), and the node's callback converts all of it, between two people messages. Columns: cells,
occupied cells, scene points, ms now and before (medians), and their ratio.
"""

from __future__ import annotations

import argparse
import array
import time
from types import SimpleNamespace

import numpy as np

from hstorch.deploy.ros import map_points


def previous_map_points(msg: SimpleNamespace, occupied: float = 0.65, spacing: float = 0.25) -> np.ndarray:
    """The conversion as it was before 2026-12-25 (the baseline)."""
    info = msg.info
    grid = np.asarray(msg.data, dtype=np.int16).reshape(int(info.height), int(info.width)) > 100 * occupied
    rows, cols = np.nonzero(grid)
    xy = np.stack([(cols + 0.5) * info.resolution, (rows + 0.5) * info.resolution], 1)
    keys, inv = np.unique(np.floor(xy / spacing).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    sums = np.zeros((len(keys), 2))
    np.add.at(sums, inv, xy)
    xy = sums / np.bincount(inv, minlength=len(keys))[:, None]
    x0, y0 = info.origin.position.x, info.origin.position.y
    return np.stack([x0 + xy[:, 0], y0 + xy[:, 1]], 1)  # the origin's yaw is 0 here


def slam_grid(side: float, resolution: float, rng: np.random.Generator) -> np.ndarray:
    """``[H, W]`` int8 cells of the map described above."""
    ring, n = round(5.0 / resolution), round(side / resolution)
    grid = np.full((n + 2 * ring, n + 2 * ring), -1, np.int8)
    inner = grid[ring:ring + n, ring:ring + n]
    inner[:] = np.where(rng.random(inner.shape) < 0.005, 100, 0)
    thick, every = max(1, round(0.15 / resolution)), round(10.0 / resolution)
    for k in range(0, n, every):
        inner[k:k + thick, :] = 100
        inner[:, k:k + thick] = 100
    return grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sides", type=float, nargs="+", default=[50.0, 100.0, 200.0])
    ap.add_argument("--resolution", type=float, default=0.05)
    ap.add_argument("--spacing", type=float, default=0.25)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"resolution {args.resolution:g} m, a point per {args.spacing:g} m square; medians of {args.repeats}")
    print(f"{'side m':>7} {'cells':>11} {'occupied':>9} {'points':>7} {'now ms':>8} {'before ms':>10} {'ratio':>7}")
    for side in args.sides:
        grid = slam_grid(side, args.resolution, rng)
        origin = SimpleNamespace(position=SimpleNamespace(x=-5.0, y=-5.0, z=0.0),
                                 orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0))
        info = SimpleNamespace(width=grid.shape[1], height=grid.shape[0], resolution=args.resolution, origin=origin)
        msg = SimpleNamespace(info=info, data=array.array("b", grid.tobytes()))
        times: list[list[float]] = [[], []]
        for _ in range(args.repeats):
            for j, fn in enumerate((map_points, previous_map_points)):  # interleaved
                t0 = time.perf_counter()
                pts = fn(msg, spacing=args.spacing)
                times[j].append((time.perf_counter() - t0) * 1e3)
                if j == 0:
                    now = pts
                elif not np.allclose(now, pts, rtol=0, atol=1e-9):
                    raise SystemExit(f"side {side:g}: the two versions give different points")
        fast, slow = (float(np.median(t)) for t in times)
        occupied = int((grid > 65).sum())
        print(f"{side:7.0f} {grid.size:11,d} {occupied:9,d} {len(now):7,d} {fast:8.1f} {slow:10.1f} "
              f"{slow / fast:6.1f}x")


if __name__ == "__main__":
    main()
