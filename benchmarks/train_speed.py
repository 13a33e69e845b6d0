"""Training-step speed of the authors' ETH/UCY preset (batch 16, 14 agents, 20 steps) and of variants,
measured in the same run, interleaved. Prints samples/s (median over rounds) and the ratio to the first
line (the preset as the authors configure it, in our first version). Then, for the recipe's step and the
future-only variant, the FLOPs of one step (forward and backward, matmuls and attention) and the most
samples/s this machine could give if every one of them ran at its 512^3 matmul rate: the ceiling.

    python benchmarks/train_speed.py [--steps 2] [--rounds 5] [--flops-only]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from latency import cpu_peak_gflops, cpu_sdpa_flop, machine_probe, matmul_gflops  # benchmarks/latency.py
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count

from hstorch.data.dataset import SceneBatch
from hstorch.models.hst import PRESETS, HumanSceneTransformer
from hstorch.models.hst.layers import Dropout, MultiHeadAttention
from hstorch.models.hst.loss import hst_loss

AUTHORS_TF_SAMPLES_PER_S = 0.37  # their TensorFlow step on a machine like ours (issue 4)


def batch(B: int = 16, A: int = 14, seed: int = 0) -> SceneBatch:
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(B, A, 20, 2, generator=g).cumsum(2) * 0.4
    return SceneBatch(pos, torch.ones(B, A, dtype=torch.bool), num_hist=8, dt=0.4)


def torch_dropout(model: torch.nn.Module) -> None:
    """Swap the byte-sampled dropout for torch.nn.Dropout (the first version)."""
    for mod in list(model.modules()):
        for child_name, child in list(mod.named_children()):
            if isinstance(child, Dropout):
                setattr(mod, child_name, torch.nn.Dropout(child.p))


def make_step(cfg, bf16: bool = False, full_tail: bool = False,  # noqa: ANN001
              first_dropout: bool = False, fold: bool = True, flash_modes: bool = False) -> Callable[[], None]:
    """One training step (forward, loss, backward, Adam) of a fresh model on the benchmark batch.
    ``fold=False``: learned queries attend through the full projections (the first version).
    ``flash_modes``: the attention across modes on the flash kernel (before the twenty-first session)."""
    torch.manual_seed(0)
    model = HumanSceneTransformer(cfg).train()
    if full_tail:  # the first version: every layer on every token
        model.last_global = len(model.kinds)
    if first_dropout:
        torch_dropout(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    b = batch()
    gt, mask = b.future(), b.future_mask()

    def step() -> None:
        MultiHeadAttention.fold_learned_queries = fold
        MultiHeadAttention.few_key_forms = not flash_modes
        try:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                pred = model(b)
            loss = hst_loss(pred, gt, mask).total
            opt.zero_grad()
            loss.backward()
        finally:
            MultiHeadAttention.fold_learned_queries = True
            MultiHeadAttention.few_key_forms = True
        opt.step()

    step()  # warm-up
    return step


def _cpu_sdpa_backward(grad_out, q, k, v, *args, out_shape=None, **kwargs) -> int:  # noqa: ANN001, ANN002, ANN003
    return sdpa_backward_flop_count(grad_out, q, k, v)


def step_gflop(cfg) -> float:  # noqa: ANN001
    """FLOPs of one training step on the benchmark batch: every matmul and the attention kernels, forward
    and backward (torch's counter knows only the GPU attention kernels; the CPU ones get the same formulas).
    Adam's elementwise update is not counted."""
    ops = torch.ops.aten
    mapping = {ops._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa_flop,
               ops._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_sdpa_backward}
    torch.manual_seed(0)
    model = HumanSceneTransformer(cfg).train()
    b = batch()
    with FlopCounterMode(display=False, custom_mapping=mapping) as fc:
        hst_loss(model(b), b.future(), b.future_mask()).total.backward()
    return fc.get_total_flops() / 1e9


def ceiling(cfgs: dict[str, object]) -> None:
    """GFLOP per step and the samples/s they would allow at this machine's matmul rate right now, and at
    its fp32 peak."""
    rate, peak = matmul_gflops(), cpu_peak_gflops()
    print(f"\n{machine_probe(rate)}; fp32 peak {peak:.0f} GFLOP/s ({torch.get_num_threads()} threads)")
    print(f"{'':46s} {'GFLOP/step':>10} {'at the matmul rate':>20} {'at the peak':>20}   (samples/s, x authors)")
    for name, cfg in cfgs.items():
        g = step_gflop(cfg)
        cells = [f"{16 * r / g:8.1f} (x{16 * r / g / AUTHORS_TF_SAMPLES_PER_S:4.0f})" for r in (rate, peak)]
        print(f"{name:46s} {g:10.1f} {cells[0]:>20} {cells[1]:>20}")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=2, help="steps per variant per round")
    p.add_argument("--rounds", type=int, default=5, help="samples/s is the median over rounds")
    p.add_argument("--flops-only", action="store_true", help="only the FLOPs and the ceiling (no timing)")
    args = p.parse_args()
    base = PRESETS["eth_ucy"]
    fast = base.replace(attention_dropout=0.0)
    ceilings = {"recipe's step (attention_dropout=0)": fast,
                "  future_only_modes=True (not the paper's)": fast.replace(future_only_modes=True)}
    if args.flops_only:
        ceiling(ceilings)
        return
    old_modes = {"flash_modes": True}  # the steps before the mode attention left the flash kernel
    variants = {  # name: make_step's arguments
        "first version (preset, every layer on all tokens)": dict(cfg=base, full_tail=True, first_dropout=True,
                                                                   fold=False, **old_modes),
        "+ future-only tail after the last FSA": dict(cfg=base, first_dropout=True, fold=False, **old_modes),
        "+ byte-sampled dropout": dict(cfg=base, fold=False, **old_modes),
        "+ attention_dropout=0 (the recipe's setting)": dict(cfg=fast, fold=False, **old_modes),
        "+ learned queries in the key space": dict(cfg=fast, **old_modes),
        "+ mode attention as batched matmuls": dict(cfg=fast),
        "  same, with torch.nn.Dropout (ablation)": dict(cfg=fast, first_dropout=True),
        "  same, bf16 autocast (not kept: slower)": dict(cfg=fast, bf16=True),
        "  same, future_only_modes=True (not the paper's)": dict(cfg=fast.replace(future_only_modes=True)),
        "  future_only_modes, modes on the flash kernel": dict(cfg=fast.replace(future_only_modes=True), **old_modes),
    }
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch 16, 14 agents, 20 steps")
    steps = {name: make_step(**v) for name, v in variants.items()}
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):  # interleaved, so that a noisy neighbour hits every variant alike
        for name, step in steps.items():
            t = time.perf_counter()
            for _ in range(args.steps):
                step()
            times[name].append((time.perf_counter() - t) / args.steps)
    ref = None
    for name in variants:
        sps = 16 / statistics.median(times[name])
        ref = ref or sps
        print(f"{name:46s} {sps:8.2f} samples/s   x{sps / ref:5.2f} vs first   "
              f"x{sps / AUTHORS_TF_SAMPLES_PER_S:6.1f} vs authors' TF (0.37 samples/s)")
    ceiling(ceilings)


if __name__ == "__main__":
    main()
