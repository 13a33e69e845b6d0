"""Online latency of one forward pass (batch 1) at 1, 10, 20, 50 and 100 humans, for the authors' configs
(JRDB with 1 and 6 modes, ETH/UCY with 20), eager, eager under bf16 autocast, TorchScript, ONNX Runtime,
torch.compile and AOTInductor (the ``hst export --format aoti`` package).

    python benchmarks/latency.py [--counts 1 10 20 50 100] \
        [--backends eager eager-flash baked bf16 bf16w torchscript torchscript-unbaked onnx compiled aoti
                    aoti-unbaked aoti-bf16 aoti-flash] [--configs ...]

``--configs`` also takes "jrdb, 6 modes, future-only modes" and "eth_ucy, 20 modes, future-only modes":
the same presets with ``future_only_modes=True`` (the layers after multimodality induction on the future
steps only; not the authors' model), set against the same authors' figures.

"bf16" is eager under bf16 autocast; "bf16w" eager with the weights in bf16 (``model.to_bfloat16()``: no
casts per call, the head float32), and "aoti-bf16" the AOTInductor package of that model.
"unfused" is eager with the q, k, v matmuls of inference run separately, as in training (the change that
stacked them is measured against it); "strided" is eager with the stack's strided views of one scene
passed to the linear layers as they are (before the layers made them contiguous); "1thread" is eager on
one thread (the others use all of them). "baked" is eager on ``model.baked()`` (linear layers stored
transposed, attention projections stacked and folded once). "torchscript" and "aoti" are what
``export_torchscript`` and ``export_aoti`` build (from the baked model); "torchscript-unbaked" and
"aoti-unbaked" are built from the model as it is (how the exports were built before); "aoti-flash" is the
package with the attention across modes on the flash kernel (before ``few_key_attention``), and
"eager-flash" eager with it there (as eager ran until the twenty-first session).
Prints ms (median of --repeats calls after warm-up, the backends called in turn; with ``--block N``, N calls
of each backend in a row per turn, the first of them left out: back-to-back calls) and Hz per backend, the
ratio to eager measured in the same run, and the ratio to the authors' TensorFlow model timed on a machine
like this one (the better of their two runs, issue 6). Also the FLOPs of one eager forward and the fraction
of this CPU's fp32 peak it reaches (peak: threads x clock x 64 FLOP/cycle with AVX-512, two 16-wide FMA
units per core, else 32; an assumption).
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from hstorch.deploy import AOTIForecaster, TensorForecaster, export_aoti, export_onnx, export_torchscript
from hstorch.models.hst import PRESETS, HSTConfig, HumanSceneTransformer
from hstorch.models.hst.layers import MultiHeadAttention, TransformerLayer

COUNTS = (1, 10, 20, 50, 100)
# The authors' TF 2.15 model, graph mode, batch 1, 2 cores (issue 6): the better of two runs, in Hz.
AUTHORS_HZ = {
    "jrdb, 1 mode": (140, 41, 20, 5.5, 1.5),
    "jrdb, 6 modes": (106, 17.6, 4.5, 1.7, 0.48),
    "eth_ucy, 20 modes": (128, 10, 2.0, 0.40, 0.13),
}
CONFIGS: dict[str, HSTConfig] = {
    "jrdb, 1 mode": PRESETS["jrdb"].replace(num_modes=1),
    "jrdb, 6 modes": PRESETS["jrdb"],
    "eth_ucy, 20 modes": PRESETS["eth_ucy"],
}
# Not the authors' model: the layers after multimodality induction on the future steps only
# (``HSTConfig.future_only_modes``). Timed against the same authors' figures, opt in with --configs.
VARIANT_OF = {f"{name}, future-only modes": name for name, cfg in CONFIGS.items() if cfg.num_modes > 1}
VARIANTS = {v: CONFIGS[name].replace(future_only_modes=True) for v, name in VARIANT_OF.items()}
AUTHORS_HZ.update({v: AUTHORS_HZ[name] for v, name in VARIANT_OF.items()})
ALL_CONFIGS = {**CONFIGS, **VARIANTS}


def cpu_peak_gflops() -> float:
    """threads x clock x FLOP per cycle: 64 with AVX-512 (two 16-wide FMA units), else 32 (two 8-wide)."""
    mhz, wide = 0.0, False
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("cpu MHz"):
            mhz = max(mhz, float(line.split(":")[1]))
        elif line.startswith("flags"):
            wide = wide or "avx512f" in line.split()
    return torch.get_num_threads() * mhz / 1000 * (64 if wide else 32)


def matmul_gflops() -> float:
    """This machine's fp32 matmul throughput right now (512 x 512 x 512), GFLOP/s."""
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    return 2 * 512 ** 3 / time_ms(lambda: a @ b, 50, budget_s=2.0) / 1e6


def machine_probe(mm_gflops: float | None = None) -> str:
    """How fast this shared machine is right now, to compare tables made at different times: fp32 matmul
    throughput (512 x 512 x 512; ``mm_gflops`` if measured already) and the cost of one tiny operator (an add
    on 16 floats)."""
    mm_gflops = matmul_gflops() if mm_gflops is None else mm_gflops
    x = torch.zeros(16)

    def chain() -> None:
        y = x
        for _ in range(100):
            y = y + 1.0

    op = time_ms(chain, 50, budget_s=2.0) * 10  # us per operator
    return f"machine now: {mm_gflops:.0f} GFLOP/s fp32 matmul (512^3), {op:.1f} us per tiny operator"


def cpu_sdpa_flop(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:  # noqa: ANN001, ANN003
    """FLOPs of the CPU flash-attention kernel: the same formula torch uses for its GPU kernels."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def forward_gflop(wrapper: TensorForecaster, A: int) -> float:
    # torch's counter knows the GPU attention kernels only; count the CPU one the same way
    cpu_sdpa = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa_flop}
    with FlopCounterMode(display=False, custom_mapping=cpu_sdpa) as fc:  # (it needs autograd on)
        wrapper(*inputs(wrapper, A))
    return fc.get_total_flops() / 1e9


class OpCounter(TorchDispatchMode):
    """Counts the ATen operators one call dispatches (below autograd: what the CPU kernels see)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
        self.count += 1
        return func(*args, **(kwargs or {}))


def forward_ops(wrapper: TensorForecaster, A: int, fused: bool = True) -> int:
    x = inputs(wrapper, A)
    MultiHeadAttention.fuse_for_inference = fused
    try:
        with torch.inference_mode():
            wrapper(*x)  # the stacked projection weights are built on the first call
            with OpCounter() as c:
                wrapper(*x)
    finally:
        MultiHeadAttention.fuse_for_inference = True
    return c.count


def inputs(wrapper: TensorForecaster, A: int) -> tuple[torch.Tensor, ...]:
    """Walks; keypoints (for models that use them) at about half of the agent-timesteps."""
    x = wrapper.example_inputs(A)
    if len(x) > 1:
        x[1][:, :, ::2] = float("nan")
    return x


def time_ms(fn: Callable[[], object], repeats: int, budget_s: float = 5.0) -> float:
    for _ in range(2):
        fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats and (time.perf_counter() - start < budget_s or len(times) < 3):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000


def time_interleaved(fns: dict[str, Callable[[], object]], repeats: int, budget_s: float = 10.0,
                     block: int = 1) -> dict[str, float]:
    """Median ms of each function, called in turn so that a change in the shared machine's speed hits every
    backend alike: ``block`` calls of one, then of the next, for ``repeats`` rounds. With ``block=1`` every
    call follows another backend's (whose weights then fill the caches); with more, the first call of each
    block is left out and the rest are back-to-back calls of one model, as a robot calling one predictor
    every frame, or a benchmark timing one model alone, would see them."""
    for f in fns.values():
        for _ in range(2):
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    start = time.perf_counter()
    for _ in range(repeats):
        for k, f in fns.items():
            for i in range(block):
                t = time.perf_counter()
                f()
                if i or block == 1:
                    times[k].append(time.perf_counter() - t)
        if time.perf_counter() - start > budget_s and len(times[k]) >= 3:
            break
    return {k: statistics.median(v) * 1000 for k, v in times.items()}


def inference(fn: Callable[..., object]) -> Callable[[tuple[torch.Tensor, ...]], object]:
    """A backend: ``fn(*inputs)`` under ``torch.inference_mode``."""
    def run(x: tuple[torch.Tensor, ...]) -> object:
        with torch.inference_mode():
            return fn(*x)
    return run


def backends(model: HumanSceneTransformer, wanted: list[str], tmp: Path, name: str
             ) -> dict[str, Callable[[tuple[torch.Tensor, ...]], object]]:
    wrapper = TensorForecaster(model)
    out: dict[str, Callable[[tuple[torch.Tensor, ...]], object]] = {}

    out["eager"] = inference(wrapper)
    def switched_off(cls: type, switch: str) -> Callable[[tuple[torch.Tensor, ...]], object]:
        """Eager with one of the model's class switches off (the change it stands for, undone)."""
        def run(x: tuple[torch.Tensor, ...]) -> object:
            setattr(cls, switch, False)
            try:
                with torch.inference_mode():
                    return wrapper(*x)
            finally:
                setattr(cls, switch, True)
        return run

    if "baked" in wanted:
        out["baked"] = inference(TensorForecaster(model.baked()))
    if "unfused" in wanted:
        out["unfused"] = switched_off(MultiHeadAttention, "fuse_for_inference")
    if "strided" in wanted:
        out["strided"] = switched_off(TransformerLayer, "dense_rows")
    if "eager-flash" in wanted:
        out["eager-flash"] = switched_off(MultiHeadAttention, "few_key_forms")
    if "1thread" in wanted:
        def one_thread(x: tuple[torch.Tensor, ...]) -> object:
            n = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                with torch.inference_mode():
                    return wrapper(*x)
            finally:
                torch.set_num_threads(n)

        out["1thread"] = one_thread
    if "bf16" in wanted:
        def bf16(x: tuple[torch.Tensor, ...]) -> object:
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
                return wrapper(*x)

        out["bf16"] = bf16
    if "bf16w" in wanted or "aoti-bf16" in wanted:
        model16 = copy.deepcopy(model).to_bfloat16()
        if "bf16w" in wanted:
            out["bf16w"] = inference(TensorForecaster(model16))
    for ts_name, bake in (("torchscript", True), ("torchscript-unbaked", False)):
        if ts_name in wanted:
            ts = torch.jit.load(str(export_torchscript(model, tmp / f"{name}-{ts_name}.pt", baked=bake))).eval()
            out[ts_name] = inference(torch.jit.optimize_for_inference(torch.jit.freeze(ts)))
    if "onnx" in wanted:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = torch.get_num_threads()
        opts.inter_op_num_threads = 1
        session = ort.InferenceSession(str(export_onnx(model, tmp / f"{name}.onnx")), opts,
                                       providers=["CPUExecutionProvider"])
        names = wrapper.input_names

        def onnx(x: tuple[torch.Tensor, ...]) -> object:
            return session.run(None, {n: t.numpy() for n, t in zip(names, x, strict=True)})

        out["onnx"] = onnx
    if "compiled" in wanted:
        out["compiled"] = inference(torch.compile(wrapper, dynamic=True))
    if "aoti" in wanted:
        out["aoti"] = inference(AOTIForecaster(export_aoti(model, tmp / f"{name}.pt2")))
    if "aoti-unbaked" in wanted:  # the package as built before export_aoti baked the model
        out["aoti-unbaked"] = inference(AOTIForecaster(export_aoti(model, tmp / f"{name}-unbaked.pt2", baked=False)))
    if "aoti-bf16" in wanted:
        out["aoti-bf16"] = inference(AOTIForecaster(export_aoti(model16, tmp / f"{name}-bf16.pt2")))
    if "aoti-flash" in wanted:  # the package as built before the mode attention left the flash kernel
        with MultiHeadAttention.flash_for_modes():
            out["aoti-flash"] = inference(AOTIForecaster(export_aoti(model, tmp / f"{name}-flash.pt2")))
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--counts", type=int, nargs="+", default=list(COUNTS))
    p.add_argument("--backends", nargs="+", default=["eager", "bf16", "torchscript", "onnx", "compiled"],
                   choices=["eager", "eager-flash", "baked", "unfused", "strided", "1thread", "bf16", "bf16w",
                            "torchscript", "torchscript-unbaked", "onnx", "compiled", "aoti", "aoti-unbaked",
                            "aoti-bf16", "aoti-flash"])
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(ALL_CONFIGS))
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--block", type=int, default=1,
                   help="calls of one backend in a row per round (the first left out); 1: strictly interleaved")
    p.add_argument("--flops-only", action="store_true", help="only count the FLOPs of one forward (no timing)")
    p.add_argument("--ops-only", action="store_true",
                   help="only count the ATen operators of one forward, unfused and fused (no timing)")
    args = p.parse_args()
    if args.ops_only:
        print("ATen operators per forward (batch 1), unfused -> fused: " + ", ".join(map(str, args.counts)) + " humans")
        for cname in args.configs:
            wrapper = TensorForecaster(HumanSceneTransformer(ALL_CONFIGS[cname]).eval())
            print(f"{cname:18s} " + " ".join(f"{forward_ops(wrapper, A, False):5d} -> {forward_ops(wrapper, A):4d}"
                                             for A in args.counts))
        return
    if args.flops_only:
        print(f"GFLOP per forward (batch 1): {', '.join(f'{A} humans' for A in args.counts)}")
        for cname in args.configs:
            wrapper = TensorForecaster(HumanSceneTransformer(ALL_CONFIGS[cname]).eval())
            print(f"{cname:18s} " + " ".join(f"{forward_gflop(wrapper, A):8.3f}" for A in args.counts))
        return
    warnings.filterwarnings("ignore")
    peak = cpu_peak_gflops()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs; "
          f"assumed fp32 peak {peak:.0f} GFLOP/s; batch 1; "
          + ("each call after another backend's" if args.block == 1 else
             f"{args.block} calls of a backend in a row, the first left out"))
    print(machine_probe())
    with tempfile.TemporaryDirectory() as tmp:
        for cname in args.configs:
            torch.manual_seed(0)
            model = HumanSceneTransformer(ALL_CONFIGS[cname]).eval()
            t = time.perf_counter()
            fns = backends(model, args.backends, Path(tmp), cname.replace(", ", "-").replace(" ", ""))
            print(f"\n{cname}: hidden {model.cfg.hidden}, {model.num_parameters():,} parameters "
                  f"(exports built in {time.perf_counter() - t:.0f} s)")
            head = f"{'humans':>6} {'GFLOP':>7} " + " ".join(f"{b + ' ms':>15}" for b in fns) + \
                f"  {'best Hz':>8} {'(backend)':>12} {'authors Hz':>10} {'x authors':>9}  {'% peak (best)':>13}"
            print(head)
            wrapper = TensorForecaster(model)
            for A in args.counts:
                x = inputs(wrapper, A)
                gflop = forward_gflop(wrapper, A)
                ms = time_interleaved({b: lambda f=f, x=x: f(x) for b, f in fns.items()}, args.repeats,
                                      block=args.block)
                winner = min(ms, key=ms.get)
                best = ms[winner]
                authors = AUTHORS_HZ[cname][COUNTS.index(A)] if A in COUNTS else float("nan")
                cells = " ".join(f"{v:8.2f} (x{ms['eager'] / v:4.1f})" for v in ms.values())
                print(f"{A:6d} {gflop:7.3f} {cells}  {1000 / best:8.1f} {winner:>12} {authors:10.2f} "
                      f"{1000 / best / authors:9.1f}  {100 * gflop / (best / 1000) / peak:12.1f}%")
    print("\n(x N) after each ms: speed-up over eager in this run. Hz and 'x authors' use the fastest backend.")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
