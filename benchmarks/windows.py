"""Window building: the vectorised WindowIndex against a plain Python loop over windows and agents, on
the ETH/UCY univ test split (the largest), measured in the same run. Then a long robot log whose tracker
gives every person a new id (an hour at 10 Hz, 3,000 ids): the index against one dense [ids, steps] table
of presence counts (how the index was built before 2026-12-22), time and peak memory.

    python benchmarks/windows.py --data-root ../shared/data/eth_ucy [--ids 3000 --minutes 60]
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
import pandas as pd

from hstorch.data import eth_ucy
from hstorch.data.schema import Recording
from hstorch.data.windows import WindowIndex, WindowSpec


def loop_count(rec, spec) -> int:  # noqa: ANN001
    """The same scored count with a loop per window and per agent (the baseline)."""
    steps = rec.steps()
    tracks = rec.tracks.assign(step=steps)
    present = {a: set(g["step"]) for a, g in tracks.groupby("agent_id")}
    n = 0
    for s in range(0, int(steps.max()) + 2 - spec.num_steps):
        for st in present.values():
            if all(t in st for t in range(s, s + spec.num_steps)):
                n += 1
    return n


def dense_count(rec: Recording, spec: WindowSpec) -> int:
    """The same scored count (score "future", stride 1) from [ids, steps] tables (the baseline)."""
    codes, ids = pd.factorize(rec.tracks["agent_id"])
    steps = rec.steps()
    present = np.zeros((len(ids), int(steps.max()) + 1), bool)
    present[codes, steps] = True
    cum = np.zeros((present.shape[0], present.shape[1] + 1), np.int32)
    np.cumsum(present, axis=1, out=cum[:, 1:])
    starts = np.arange(present.shape[1] - spec.num_steps + 1)
    n_hist = cum[:, starts + spec.num_hist] - cum[:, starts]
    n_future = cum[:, starts + spec.num_steps] - cum[:, starts + spec.num_hist]
    return int(((n_hist > 0) & (n_future > 0)).sum())


def long_log(ids: int, minutes: float, seed: int = 0) -> Recording:
    """``ids`` people, each walking 3 to 60 s in straight lines with noise, at random times, 10 Hz."""
    rng = np.random.default_rng(seed)
    n_steps = int(minutes * 600)
    parts = []
    for i in range(ids):
        life = int(rng.integers(30, 600))
        first = int(rng.integers(0, max(n_steps - life, 1)))
        t = np.arange(first, min(first + life, n_steps))
        v = rng.normal(0, 1, 2) * 0.1
        xy = rng.uniform(0, 50, 2) + np.cumsum(v + rng.normal(0, 0.02, (len(t), 2)), 0)
        parts.append(pd.DataFrame({"timestamp": t * 0.1, "frame": t, "agent_id": i, "x": xy[:, 0], "y": xy[:, 1]}))
    return Recording(pd.concat(parts).sort_values(["timestamp", "agent_id"], kind="stable"), 0.1, name="long")


def timed(fn, *args) -> tuple[object, float, float]:  # noqa: ANN001
    tracemalloc.start()
    t = time.perf_counter()
    out = fn(*args)
    seconds = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return out, seconds, peak


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data-root", required=True)
    p.add_argument("--ids", type=int, default=3000, help="people (track ids) in the long log")
    p.add_argument("--minutes", type=float, default=60.0, help="length of the long log")
    args = p.parse_args()
    recs = eth_ucy.load_split(args.data_root, "univ", "test")
    t = time.perf_counter()
    fast = sum(WindowIndex(r, eth_ucy.PROTOCOL).num_scored for r in recs)
    t_fast = time.perf_counter() - t
    t = time.perf_counter()
    slow = sum(loop_count(r, eth_ucy.PROTOCOL) for r in recs)
    t_slow = time.perf_counter() - t
    assert fast == slow, (fast, slow)
    print(f"univ test: {fast} scored agent-windows; vectorised {t_fast * 1e3:.1f} ms, loop {t_slow * 1e3:.1f} ms, "
          f"speed-up x{t_slow / t_fast:.0f}")
    np.testing.assert_equal(fast, 24334)

    rec = long_log(args.ids, args.minutes)
    spec = WindowSpec(8, 12, score="future")
    index, t_index, m_index = timed(WindowIndex, rec, spec)
    dense, t_dense, m_dense = timed(dense_count, rec, spec)
    assert index.num_scored == dense, (index.num_scored, dense)
    print(f"long log ({args.minutes:g} min at 10 Hz, {args.ids} ids, {rec.num_rows} rows): {dense} scored "
          f"agent-windows; index {t_index:.2f} s, peak {m_index / 1e6:.0f} MB; dense table {t_dense:.2f} s, peak "
          f"{m_dense / 1e6:.0f} MB: x{t_dense / t_index:.0f} faster, x{m_dense / m_index:.0f} less memory")


if __name__ == "__main__":
    main()
