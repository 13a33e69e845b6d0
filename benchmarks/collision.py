"""The cost of ``Forecast.collision_probability`` (the chance of each person, and of anyone, within a radius
of the robot at each future step) for 1, 10 and 100 candidate paths, against the same chances estimated by
sampling, as a planner might otherwise compute them: ``--draws`` positions per person, mode and step (the
modes drawn by their weights), counted within the radius. Measured in the same run, interleaved.

    python benchmarks/collision.py [--people 20] [--modes 6] [--paths 1 10 100] [--draws 1000] [--repeats 5]

The scene: ``--people`` people around the robot (0.5 to 6 m off), each mode a walk of 12 steps of 0.4 s whose
spread grows from 3 cm to 0.8 m, as the shipped models' do; the paths: straight lines from the robot at
random headings and speeds up to 1.2 m/s. Prints ms per call for both, their ratio, and how far the sampled
``anyone`` lies from the exact one (its largest difference over paths and steps).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from hstorch.deploy import Forecast


def scene(people: int, modes: int, seed: int = 0) -> Forecast:
    rng = np.random.default_rng(seed)
    steps = 12
    start = rng.uniform(0.5, 6, people)[:, None] * np.exp(1j * rng.uniform(0, 2 * np.pi, people))[:, None]
    heading = np.exp(1j * (np.angle(-start) + rng.normal(0, 1.0, (people, modes))))  # roughly towards the robot
    walk = start[:, :, None] + 1.2 * 0.4 * np.arange(1, steps + 1)[None, :, None] * heading[:, None, :] * rng.uniform(
        0.3, 1.0, (people, 1, modes))  # [A, F, M]
    means = np.stack([walk.real, walk.imag], -1)
    spread = np.linspace(0.03, 0.8, steps)[None, :, None, None, None]
    a = rng.normal(size=(people, steps, modes, 2, 2)) * spread / np.sqrt(2)
    cov = a @ np.swapaxes(a, -1, -2) + np.eye(2) * 1e-6
    w = rng.dirichlet(np.ones(modes))
    return Forecast(timestamp=0.0, times=0.4 * np.arange(1, steps + 1), track_ids=list(range(people)), means=means,
                    covariances=cov, weights=w, most_likely=means[:, :, int(np.argmax(w))],
                    last_seen=np.zeros(people))


def paths_of(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = 0.4 * np.arange(1, 13)
    v = rng.uniform(0, 1.2, n)[:, None] * np.exp(1j * rng.uniform(0, 2 * np.pi, n))[:, None] * t  # [N, F]
    return np.stack([v.real, v.imag], -1)


def sampled_anyone(f: Forecast, paths: np.ndarray, radius: float, draws: int, rng: np.random.Generator
                   ) -> np.ndarray:
    """``[N, F]``: the chance of anyone within ``radius``, by drawing a mode for the scene and then every
    person's position from that mode's Gaussian, ``draws`` times."""
    A, F, M = f.means.shape[:3]
    mode = torch.from_numpy(rng.choice(M, size=draws, p=f.weights))
    chol = torch.linalg.cholesky(torch.from_numpy(f.covariances))  # [A, F, M, 2, 2]
    z = torch.from_numpy(rng.normal(size=(A, F, draws, 2)))
    x = torch.from_numpy(f.means)[:, :, mode] + torch.einsum("afdij,afdj->afdi", chol[:, :, mode], z)  # [A, F, D, 2]
    p = torch.from_numpy(paths)[:, None, :, None]  # [N, 1, F, 1, 2]
    hit = ((x[None] - p).square().sum(-1) <= radius**2).any(1)  # [N, F, D]
    return hit.double().mean(-1).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--people", type=int, default=20)
    ap.add_argument("--modes", type=int, default=6)
    ap.add_argument("--paths", type=int, nargs="+", default=[1, 10, 100])
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--radius", type=float, default=0.6)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    f = scene(args.people, args.modes)
    rng = np.random.default_rng(2)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.people} people x {args.modes} modes x "
          f"12 steps, radius {args.radius} m; sampling: {args.draws} draws")
    print(f"{'paths':>6} {'exact ms':>10} {'sampled ms':>11} {'x faster':>9} {'max |sampled - exact|':>22}")
    for n in args.paths:
        paths = paths_of(n)
        exact_t, sampled_t = [], []
        for _ in range(args.repeats + 1):  # the first round warms up
            t0 = time.perf_counter()
            exact = f.collision_probability(paths, args.radius).anyone
            t1 = time.perf_counter()
            sampled = sampled_anyone(f, paths, args.radius, args.draws, rng)
            t2 = time.perf_counter()
            exact_t.append(t1 - t0)
            sampled_t.append(t2 - t1)
        e, s = statistics.median(exact_t[1:]) * 1e3, statistics.median(sampled_t[1:]) * 1e3
        print(f"{n:>6} {e:>10.1f} {s:>11.1f} {s / e:>9.2f} {np.abs(sampled - exact).max():>22.4f}")


if __name__ == "__main__":
    main()
