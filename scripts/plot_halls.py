"""Six recordings of ``hst data synth --halls random`` (or ``cluttered``): each hall's walls, stops, hidden
spawns, the robot and the true paths of its people (docs/crowd.md, "Halls of other shapes").

    python scripts/plot_halls.py --out docs/img/crowd-halls.png
    python scripts/plot_halls.py --clutter --out docs/img/crowd-halls-cluttered.png
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hstorch.data import crowd

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="crowd-halls.png")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(6)))
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each recording")
    ap.add_argument("--clutter", action="store_true", help="pillars and furniture in the halls (--halls cluttered)")
    args = ap.parse_args()
    cols = 3
    rows = -(-len(args.seeds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[len(args.seeds):]:
        ax.axis("off")
    for ax, seed in zip(axes.flat, args.seeds, strict=False):
        cfg = crowd.CrowdConfig(duration_s=args.seconds, random_hall=True, clutter=args.clutter)
        rec = crowd.make_crowd_recording(seed, cfg)
        hall = crowd.Hall.from_meta(rec.meta["hall"])
        for _, g in pd.DataFrame(rec.meta["truth"]).groupby("agent_id"):
            ax.plot(g.x, g.y, lw=0.6, alpha=0.6)
        for (a, b) in hall.walls:
            ax.plot([a[0], b[0]], [a[1], b[1]], "k-", lw=2)
        ax.plot(*np.array(hall.stops).T, "gs", ms=5, label="stops")
        if hall.hidden_spawns:
            ax.plot(*np.array(hall.hidden_spawns).T, "m^", ms=6, label="out of the robot's sight")
        ax.plot(rec.meta["robot"]["x"][0], rec.meta["robot"]["y"][0], "r*", ms=13, label="robot")
        ax.set_aspect("equal")
        ax.set_title(f"seed {seed}: {hall.width:.1f} x {hall.height:.1f} m, {len(hall.doors)} doors, "
                     + (f"{len(hall.obstacles)} obstacles, " if hall.obstacles else "")
                     + f"{rec.tracks.agent_id.nunique()} people seen", fontsize=9)
    axes.flat[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
