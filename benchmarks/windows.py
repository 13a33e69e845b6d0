"""Window building: the vectorised WindowIndex against a plain Python loop over windows and agents, on
the ETH/UCY univ test split (the largest), measured in the same run.

    python benchmarks/windows.py --data-root ../shared/data/eth_ucy
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hstorch.data import eth_ucy
from hstorch.data.windows import WindowIndex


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


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data-root", required=True)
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


if __name__ == "__main__":
    main()
