"""What `hst serve`'s line protocol costs on top of the Predictor: one frame as a JSON line in and a forecast
as a JSON line out (``serve_lines``) against ``update()`` plus ``predict()`` on the same frame, two
Predictors of one model fed the same frames, interleaved in the same run, for 1 to 100 people walking.

    python benchmarks/serve.py [--pretrained eth_ucy-zara1] [--counts 1 10 20 50 100] [--repeats 40]
                               [--modes K] [--no-cov] [--threads 2]

Columns: the Predictor's frame (ms), the served frame (ms: parse, update, predict, encode), their ratio,
and the answer's size (kB). Medians over the repeats. As ``hst serve`` does, the garbage collector is
frozen after the models are loaded (``--no-freeze``: not), which both Predictors then share.
"""

from __future__ import annotations

import argparse
import gc
import json
import time

import numpy as np
import torch

from hstorch.deploy.predictor import Predictor
from hstorch.deploy.serve import serve_lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pretrained", default="eth_ucy-zara1")
    p.add_argument("--counts", type=int, nargs="+", default=[1, 10, 20, 50, 100])
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument("--modes", type=int, help="send the K most likely modes only")
    p.add_argument("--no-cov", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-freeze", action="store_true",
                   help="leave out the gc.freeze() that hst serve makes after loading the model")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads; {args.pretrained}; modes sent: "
          f"{args.modes or 'all'}, covariances {'no' if args.no_cov else 'yes'}; gc.freeze() "
          f"{'no' if args.no_freeze else 'yes'}")
    print(f"{'people':>6} {'predictor ms':>13} {'served ms':>10} {'x':>6} {'answer kB':>10}")
    for n in args.counts:
        rng = np.random.default_rng(n)
        start, vel = rng.uniform(-8, 8, (n, 2)), rng.normal(0, 0.6, (n, 2))
        direct = Predictor.from_pretrained(args.pretrained, max_agents=max(args.counts))
        served = Predictor.from_pretrained(args.pretrained, max_agents=max(args.counts))
        if not args.no_freeze:
            gc.freeze()
        dt = direct.dt
        plain, line_ms, sizes = [], [], []
        for k in range(8 + args.repeats):  # the first 8 frames fill the history
            t = k * dt
            pos = start + vel * t
            frame = {str(i): pos[i] for i in range(n)}
            line = json.dumps({"timestamp": t, "detections": {i: xy.tolist() for i, xy in frame.items()}})
            t0 = time.perf_counter()
            direct.update(t, frame)
            direct.predict()
            t1 = time.perf_counter()
            out: list[str] = []
            serve_lines(served, [line], out.append, modes=args.modes, covariances=not args.no_cov)
            t2 = time.perf_counter()
            if "error" in out[0]:
                raise SystemExit(out[0])
            if k >= 8:
                plain.append((t1 - t0) * 1e3)
                line_ms.append((t2 - t1) * 1e3)
                sizes.append(len(out[0]) / 1e3)
        a, b = np.median(plain), np.median(line_ms)
        print(f"{n:>6} {a:>13.2f} {b:>10.2f} {b / a:>6.2f} {np.median(sizes):>10.1f}")


if __name__ == "__main__":
    main()
