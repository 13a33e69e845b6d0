"""Parameter counts of the HST presets next to the authors' figures, and the forward time of each preset
(eval mode, batch 1, one scene of N agents with a full history) at 1, 10, 20, 50 and 100 agents.
Each time is also printed as a ratio to the 1-agent time measured in the same run.

    python benchmarks/model_size.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import torch

from hstorch.data.dataset import SceneBatch
from hstorch.models.hst import PRESETS, HumanSceneTransformer

AUTHORS_PARAMS = {"jrdb": 1.15e6}  # their JRDB config, as their TensorFlow model reports it
AGENTS = (1, 10, 20, 50, 100)


def scene(cfg, agents: int) -> SceneBatch:  # noqa: ANN001
    g = torch.Generator().manual_seed(agents)
    pos = torch.randn(1, agents, cfg.num_hist, 2, generator=g).cumsum(2) * 0.4
    kp = torch.randn(1, agents, cfg.num_hist, 33, 3, generator=g) * 0.2 if "keypoints" in cfg.features else None
    b = SceneBatch(pos, torch.ones(1, agents, dtype=torch.bool), num_hist=cfg.num_hist, dt=0.4, keypoints=kp)
    if cfg.scene_encoder == "points":
        b.scene_points = torch.randn(1, 512, 2, generator=g) * 5
    return b


def forward_ms(model: HumanSceneTransformer, batch: SceneBatch, repeats: int) -> float:
    with torch.inference_mode():
        model(batch)
        t = time.perf_counter()
        for _ in range(repeats):
            model(batch)
    return 1e3 * (time.perf_counter() - t) / repeats


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'preset':16s} {'params':>10s} {'authors':>10s}   " + "  ".join(f"{a:>4d} agents" for a in AGENTS))
    for name, cfg in PRESETS.items():
        model = HumanSceneTransformer(cfg).eval()
        n = model.num_parameters()
        ref = AUTHORS_PARAMS.get(name)
        times = [forward_ms(model, scene(cfg, a), args.repeats) for a in AGENTS]
        print(f"{name:16s} {n:10,d} {f'{ref:,.0f}' if ref else 'n/a':>10s}   "
              + "  ".join(f"{t:8.1f} ms" for t in times))
        print(f"{'':16s} {'':10s} {'':10s}   " + "  ".join(f"   x{t / times[0]:6.1f}" for t in times)
              + "   (vs 1 agent)")


if __name__ == "__main__":
    main()
