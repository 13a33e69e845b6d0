"""What the streaming Predictor costs on top of the model: one frame of `update()` plus `predict()` against
the model's own forward pass on the same batch, interleaved in the same run, for a pretrained model and
1 to 100 people walking at random.

    python benchmarks/predictor.py [--pretrained eth_ucy-zara1 | --aoti hst.pt2] [--counts 1 10 20 50 100]
                                   [--repeats 50] [--threads 2]

``--aoti``: a package from ``hst export --format aoti`` (``Predictor.from_aoti``) instead of the eager model.

Columns: the model's forward (``model.forecast`` on the batch ``predict()`` built, ms), `update` and
`predict` (ms), the Predictor's own work (update + predict - forward, ms) and the whole frame as a multiple
of the forward ("x forward"). Medians over the repeats.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hstorch.data.dataset import SceneBatch
from hstorch.deploy.predictor import Predictor


def walkers(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-8, 8, (n, 2)), rng.normal(0, 0.6, (n, 2))  # start [n, 2] m, velocity [n, 2] m/s


def frame(pos: np.ndarray, vel: np.ndarray, t: float) -> dict[int, np.ndarray]:
    return {i: pos[i] + vel[i] * t for i in range(len(pos))}


def batch_of(pred: Predictor) -> SceneBatch:
    """The batch ``pred.predict()`` hands the model now."""
    seen: list[SceneBatch] = []
    model = pred.model
    model.forecast = lambda b: (seen.append(b), type(model).forecast(model, b))[1]
    try:
        pred.predict()
    finally:
        del model.forecast  # the class's method again
    return seen[-1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="eth_ucy-zara1")
    p.add_argument("--aoti", help="an AOTInductor package (.pt2) to run instead of the eager pretrained model")
    p.add_argument("--counts", type=int, nargs="+", default=[1, 10, 20, 50, 100])
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.aoti:
        pred = Predictor.from_aoti(args.aoti, max_agents=max(args.counts))
    else:
        pred = Predictor.from_pretrained(args.pretrained, max_agents=max(args.counts))
    model = pred.model
    print(f"{args.aoti or args.pretrained}, torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"medians of {args.repeats} frames")
    print(f"{'humans':>6} {'forward ms':>11} {'update ms':>10} {'predict ms':>11} {'own ms':>8} {'x forward':>10}")
    for n in args.counts:
        pred.reset()
        pos, vel = walkers(n)
        t = 0.0
        for _ in range(pred.num_hist + 2):  # a full history first
            pred.update(t, frame(pos, vel, t))
            t += pred.dt
        batch = batch_of(pred)
        fwd, upd, prd = [], [], []
        for _ in range(args.repeats):
            a = time.perf_counter()
            pred.update(t, frame(pos, vel, t))
            b = time.perf_counter()
            pred.predict()
            c = time.perf_counter()
            with torch.inference_mode():
                model.forecast(batch)
            d = time.perf_counter()
            upd.append(b - a)
            prd.append(c - b)
            fwd.append(d - c)
            t += pred.dt
        f, u, q = (1e3 * np.median(x) for x in (fwd, upd, prd))
        own = 1e3 * np.median(np.array(upd) + np.array(prd) - np.array(fwd))
        print(f"{n:>6} {f:>11.2f} {u:>10.2f} {q:>11.2f} {own:>8.2f} {(u + q) / f:>10.2f}")


if __name__ == "__main__":
    main()
