"""What the streaming Predictor costs on top of the model: one frame of `update()` plus `predict()` against
the model's own forward pass on the same batch, interleaved in the same run, for a pretrained model and
1 to 100 people walking at random.

    python benchmarks/predictor.py [--pretrained eth_ucy-zara1 | --aoti hst.pt2] [--counts 1 10 20 50 100]
                                   [--repeats 50] [--threads 2]

``--aoti``: a package from ``hst export --format aoti`` (``Predictor.from_aoti``) instead of the eager model.
``--against FILE``: another version of ``hstorch/deploy/predictor.py`` (e.g. ``git show
REV:src/hstorch/deploy/predictor.py > old.py``), whose Predictor is fed the same frames, interleaved, with
the same cached model: two more columns, its own work alone and the ratio of it to this version's.

Columns: the model's forward (``model.forecast`` on the batch ``predict()`` built, ms), `update` and
`predict` (ms), the Predictor's own work (update + predict - forward, ms), the whole frame as a multiple
of the forward ("x forward"), and the own work measured alone ("alone ms": a second Predictor, fed the same
frames in a loop of its own, whose model hands back the prediction it made once, so neither the forward
nor its threads are in it).
Medians over the repeats.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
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


class Cached:
    """A forecaster that runs ``model`` once per agent count and then hands back that prediction: what is
    left of a frame is the Predictor's own work."""

    def __init__(self, model: object) -> None:
        self.model, self.cfg, self.num_modes = model, model.cfg, model.num_modes
        self.seen: dict[int, object] = {}

    def forecast(self, batch: SceneBatch) -> object:
        n = batch.positions.shape[1]
        if n not in self.seen:
            self.seen[n] = self.model.forecast(batch)
        return self.seen[n]


def predictor_class(source: str) -> type:
    """The Predictor class of another version of hstorch/deploy/predictor.py (its relative imports resolve
    against the installed hstorch)."""
    spec = importlib.util.spec_from_file_location("hstorch.deploy._baseline_predictor", source)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--against {source}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module.Predictor


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="eth_ucy-zara1")
    p.add_argument("--aoti", help="an AOTInductor package (.pt2) to run instead of the eager pretrained model")
    p.add_argument("--counts", type=int, nargs="+", default=[1, 10, 20, 50, 100])
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--against", metavar="FILE", help="another version of hstorch/deploy/predictor.py to compare with")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.aoti:
        pred = Predictor.from_aoti(args.aoti, max_agents=max(args.counts))
    else:
        pred = Predictor.from_pretrained(args.pretrained, max_agents=max(args.counts))
    model = pred.model
    cached = Cached(model)
    alone = Predictor(cached, dt=pred.dt, max_agents=pred.max_agents)
    base = predictor_class(args.against)(cached, dt=pred.dt, max_agents=pred.max_agents) if args.against else None
    print(f"{args.aoti or args.pretrained}, torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"medians of {args.repeats} frames")
    print(f"{'humans':>6} {'forward ms':>11} {'update ms':>10} {'predict ms':>11} {'own ms':>8} {'x forward':>10} "
          f"{'alone ms':>9}" + (f" {'against ms':>10} {'x faster':>8}" if base else ""))
    for n in args.counts:
        pred.reset()
        alone.reset()
        if base:
            base.reset()
        pos, vel = walkers(n)
        t = 0.0
        for _ in range(pred.num_hist + 2):  # a full history first
            pred.update(t, frame(pos, vel, t))
            t += pred.dt
        for who in (alone, base):  # the same frames for the own-work loop; the cached model's one forward
            if who is not None:
                for k in range(pred.num_hist + 2):
                    who.update(k * pred.dt, frame(pos, vel, k * pred.dt))
                who.predict()
        batch = batch_of(pred)
        fwd, upd, prd, solo, other = [], [], [], [], []
        for _ in range(args.repeats):
            detections = frame(pos, vel, t)
            a = time.perf_counter()
            pred.update(t, detections)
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
        t = alone.timestamp + alone.dt
        for r in range(args.repeats):  # the own work alone, in a loop of its own (no forward's threads about)
            detections = frame(pos, vel, t)
            for who in ((alone, base) if r % 2 == 0 else (base, alone)):  # taking turns at coming first
                if who is None:
                    continue
                e = time.perf_counter()
                who.update(t, detections)
                who.predict()
                (solo if who is alone else other).append(time.perf_counter() - e)
            t += pred.dt
        f, u, q, s = (1e3 * np.median(x) for x in (fwd, upd, prd, solo))
        own = 1e3 * np.median(np.array(upd) + np.array(prd) - np.array(fwd))
        line = f"{n:>6} {f:>11.2f} {u:>10.2f} {q:>11.2f} {own:>8.2f} {(u + q) / f:>10.2f} {s:>9.2f}"
        if base:
            o = 1e3 * np.median(other)
            line += f" {o:>10.2f} {o / s:>8.2f}"
        print(line)


if __name__ == "__main__":
    main()
