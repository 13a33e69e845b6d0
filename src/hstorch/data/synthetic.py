"""A small synthetic scene for the demo and for tests: people crossing a square.

Each person enters at a random time at the square's edge, walks towards a point on another edge at a
personal speed (1.0-1.6 m/s) with a slowly drifting heading (a random walk on the turn rate), and is
removed on leaving the square. Deterministic by seed. Positions only (no keypoints).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .schema import Recording


def make_demo_recording(num_agents: int = 16, num_steps: int = 80, dt: float = 0.4, size: float = 16.0,
                        seed: int = 0) -> Recording:
    rng = np.random.default_rng(seed)
    rows = []
    for agent in range(num_agents):
        side = rng.integers(4)
        start = _edge_point(side, rng.uniform(0.1, 0.9), size)
        goal = _edge_point((side + rng.integers(1, 4)) % 4, rng.uniform(0.1, 0.9), size)
        heading = np.arctan2(*(goal - start)[::-1])
        speed = rng.uniform(1.0, 1.6)
        turn = 0.0
        p = start.copy()
        t_enter = int(rng.integers(0, max(num_steps - 25, 1)))
        for k in range(t_enter, num_steps):
            rows.append((k * dt, k, agent, p[0], p[1]))
            turn = 0.8 * turn + rng.normal(0.0, 0.06)
            heading += turn
            p = p + speed * dt * np.array([np.cos(heading), np.sin(heading)])
            if not (-0.5 <= p[0] <= size + 0.5 and -0.5 <= p[1] <= size + 0.5):
                break
    df = pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"])
    df = df.sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)
    return Recording(df, dt=dt, name=f"demo-seed{seed}", source="hstorch.data.synthetic",
                     meta={"dt_source": "synthetic"})


def _edge_point(side: int, u: float, size: float) -> np.ndarray:
    return np.array([(u * size, 0.0), (size, u * size), (u * size, size), (0.0, u * size)][side])
