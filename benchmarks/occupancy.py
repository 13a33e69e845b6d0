"""Cost of ``Forecast.occupancy``: each mode summed over its own box of cells (``grid_density``) against the
dense sum of every mode at every cell (``mixture_density``), measured in the same run.

    python benchmarks/occupancy.py [--people 20] [--grids 50 100 200] [--pretrained eth_ucy-zara1]

A scene of walkers (random starts and velocities, seeded) goes through the Predictor for 8 frames; the
forecast's 12 steps x people x modes are then put on square grids of 26 m, covariances widened to half a
cell as ``occupancy`` does. Prints ms for both (best of --repeats), the ratio, the largest difference
relative to the grid's maximum, and the people the boxed grid counts at the first and last step.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hstorch import Predictor
from hstorch.deploy.predictor import grid_density, mixture_density


def best_ms(fn, repeats: int) -> tuple[float, np.ndarray]:  # noqa: ANN001
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return 1000 * min(times), out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--people", type=int, default=20)
    p.add_argument("--grids", type=int, nargs="+", default=[50, 100, 200])
    p.add_argument("--pretrained", default="eth_ucy-zara1")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    predictor = Predictor.from_pretrained(args.pretrained)
    rng = np.random.default_rng(0)
    start, vel = rng.uniform(0, 10, (args.people, 2)), rng.normal(0, 0.5, (args.people, 2))
    for k in range(8):
        predictor.update(0.4 * k, {i: tuple(start[i] + vel[i] * 0.4 * k) for i in range(args.people)})
    f = predictor.predict()
    A, F, M = f.means.shape[:3]
    means = f.means.transpose(1, 0, 2, 3).reshape(F, A * M, 2)
    weights = np.tile(f.weights, A)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {A} people x {M} modes x {F} steps "
          f"({args.pretrained})")
    for n in args.grids:
        xs = ys = np.linspace(-8, 18, n)
        cell = xs[1] - xs[0]
        cov = f.covariances.transpose(1, 0, 2, 3, 4).reshape(F, A * M, 2, 2) + np.diag([cell * cell / 4] * 2)
        gx, gy = np.meshgrid(xs, ys)
        points = np.stack([gx.ravel(), gy.ravel()], -1)
        dense_ms, dense = best_ms(lambda: mixture_density(points, means, cov, weights), args.repeats)  # noqa: B023
        boxed_ms, boxed = best_ms(lambda: grid_density(xs, ys, means, cov, weights), args.repeats)  # noqa: B023
        diff = np.abs(dense.reshape(boxed.shape) - boxed).max() / boxed.max()
        count = boxed.sum((1, 2)) * cell * cell
        print(f"{n:4d} x {n:<4d} ({cell:.2f} m cells): dense {dense_ms:7.1f} ms   boxed {boxed_ms:6.1f} ms   "
              f"x{dense_ms / boxed_ms:5.1f}   max diff {diff:.1e} of the max   people {count[0]:.2f} / {count[-1]:.2f}")


if __name__ == "__main__":
    main()
