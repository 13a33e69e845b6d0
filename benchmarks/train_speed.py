"""Training-step speed of the authors' ETH/UCY preset (batch 16, 14 agents, 20 steps) and of variants,
measured in the same run. Prints samples/s and the ratio to the first line (the preset as the authors
configure it).

    python benchmarks/train_speed.py [--steps 5]
"""

from __future__ import annotations

import argparse
import time

import torch

from hstorch.data.dataset import SceneBatch
from hstorch.models.hst import PRESETS, HumanSceneTransformer
from hstorch.models.hst.loss import hst_loss

AUTHORS_TF_SAMPLES_PER_S = 0.37  # their TensorFlow step on a machine like ours (issue 4)


def batch(B: int = 16, A: int = 14, seed: int = 0) -> SceneBatch:
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(B, A, 20, 2, generator=g).cumsum(2) * 0.4
    return SceneBatch(pos, torch.ones(B, A, dtype=torch.bool), num_hist=8, dt=0.4)


def samples_per_s(cfg, steps: int, bf16: bool = False, full_tail: bool = False) -> float:  # noqa: ANN001
    torch.manual_seed(0)
    model = HumanSceneTransformer(cfg).train()
    if full_tail:  # the first version: every layer on every token
        model.last_global = len(model.kinds)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    b = batch()
    mask = b.future_mask()

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = model(b)
        loss = hst_loss(pred, b.future(), mask).total
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm-up
    t = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * b.positions.shape[0] / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=5)
    args = p.parse_args()
    base = PRESETS["eth_ucy"]
    variants = {
        "first version (preset, every layer on all tokens)": (base, False, True),
        "+ future-only tail after the last FSA": (base, False, False),
        "+ attention_dropout=0": (base.replace(attention_dropout=0.0), False, False),
        "+ attention_dropout=0, bf16 autocast": (base.replace(attention_dropout=0.0), True, False),
    }
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch 16, 14 agents, 20 steps")
    ref = None
    for name, (cfg, bf16, full_tail) in variants.items():
        sps = samples_per_s(cfg, args.steps, bf16, full_tail)
        ref = ref or sps
        print(f"{name:50s} {sps:8.2f} samples/s   x{sps / ref:5.2f} vs first   "
              f"x{sps / AUTHORS_TF_SAMPLES_PER_S:6.1f} vs authors' TF (0.37 samples/s)")


if __name__ == "__main__":
    main()
