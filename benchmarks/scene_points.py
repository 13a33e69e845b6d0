"""What a robot's map costs a model that reads static scene points, and what ``scene_radius`` saves: one
``predict()`` of the Predictor for people walking in one room of a building, with every wall point of the
building against only those within ``--radius`` metres of the people (``Predictor(scene_radius=)``),
interleaved in the same run, for buildings of one room (the crowd's 20 x 14 m: about 300 points) up to
many.

    python benchmarks/scene_points.py [--people 20] [--sides 20 60 120 200] [--radius 15] [--repeats 30]
                                      [--threads 2]

The model: the shipped ``crowd-keypoints`` configuration with a point-cloud scene encoder (the layers of
docs/crowd.md, "The walls as scene points"), untrained (the cost does not depend on the weights). The
building: a square of side S metres, walls every 10 m both ways, a point every 0.25 m (what
``read_scene_points`` makes of a map's walls). Columns: the points, the points within the radius, predict()
ms with all and with the radius (medians), and their ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hstorch.deploy.predictor import Predictor
from hstorch.models.hst import HumanSceneTransformer
from hstorch.models.hst.pretrained import load_pretrained, pretrained_dt

LAYERS = ("fsa", "fsa", "scene", "mi", "fsa", "mode", "fsa", "mode")


def building(side: float, room: float = 10.0, spacing: float = 0.25) -> np.ndarray:
    """``[P, 2]`` wall points of a square building of ``side`` metres with walls every ``room`` metres."""
    along = np.arange(0.0, side + 1e-9, spacing)
    lines = np.arange(0.0, side + 1e-9, room)
    xs = [np.stack([np.full_like(along, c), along], 1) for c in lines]  # walls along y
    ys = [np.stack([along, np.full_like(along, c)], 1) for c in lines]  # walls along x
    return np.unique(np.round(np.concatenate(xs + ys), 6), axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--people", type=int, default=20)
    ap.add_argument("--sides", type=float, nargs="+", default=[20.0, 60.0, 120.0, 200.0])
    ap.add_argument("--radius", type=float, default=15.0)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_pretrained("crowd-keypoints").cfg.replace(scene_encoder="points", layers=LAYERS,
                                                         features=("position",))
    model = HumanSceneTransformer(cfg).eval()
    dt = pretrained_dt("crowd-keypoints")
    rng = np.random.default_rng(0)
    start = rng.uniform([1.0, 1.0], [9.0, 9.0], (args.people, 2))  # in the first room
    vel = rng.normal(0, 0.6, (args.people, 2))
    print(f"{args.people} people, {cfg.num_modes} modes, {args.threads} threads; radius {args.radius:g} m")
    print(f"{'side m':>7} {'points':>7} {'near':>6} {'all ms':>8} {'radius ms':>10} {'ratio':>7}")
    for side in args.sides:
        walls = building(side)
        pair = [Predictor(model, dt=dt, scene_points=walls),
                Predictor(model, dt=dt, scene_points=walls, scene_radius=args.radius)]
        for p in pair:
            for k in range(cfg.num_hist):
                p.update(dt * k, {i: start[i] + vel[i] * dt * k for i in range(args.people)})
            p.predict()  # warm
        times: list[list[float]] = [[], []]
        for _ in range(args.repeats):
            for j, p in enumerate(pair):  # interleaved: the machine's noise falls on both alike
                t0 = time.perf_counter()
                p.predict()
                times[j].append((time.perf_counter() - t0) * 1e3)
        _, pos, _, _ = pair[1].history()
        near = len(pair[1]._near(walls, pos))
        full, cut = (float(np.median(t)) for t in times)
        print(f"{side:7.0f} {len(walls):7d} {near:6d} {full:8.1f} {cut:10.1f} {full / cut:6.2f}x")


if __name__ == "__main__":
    main()
