"""AOTInductor build options for the ``hst export --format aoti`` package, measured against the default
build in the same run: Inductor's weight freezing (oneDNN prepacked linear layers), and freezing with
``max_autotune`` over Inductor's own C++ GEMM template and ATen (each matmul timed at the example shapes,
the faster kept). Also the floor a matmul library call sets at few humans: one ``[19, 128] x [128, 128]``
addmm (one human's 19 steps through one linear layer of the JRDB preset), in microseconds.

    python benchmarks/aoti_options.py [--config "jrdb, 1 mode"] [--counts 1 10 20 50] [--variants ...]

Each build takes one to five minutes on 2 cores. Prints ms (median of --repeats calls after warm-up), the
ratio to the default build, and the largest output difference to eager PyTorch.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import torch
from latency import CONFIGS, inputs, machine_probe, time_ms

from hstorch.deploy import AOTIForecaster, TensorForecaster, export_aoti
from hstorch.models.hst import HumanSceneTransformer

VARIANTS: dict[str, dict[str, object]] = {
    "default": {},
    "freezing": {"freezing": True},
    "freezing+cpp-gemm": {"freezing": True, "max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN"},
}


def addmm_us(rows: int, width: int = 128) -> float:
    x, w, b = torch.randn(rows, width), torch.randn(width, width), torch.randn(width)
    out = torch.empty(rows, width)

    def hundred() -> None:
        for _ in range(100):
            torch.addmm(b, x, w.t(), out=out)

    with torch.inference_mode():
        return time_ms(hundred, 20, budget_s=2.0) * 10


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="jrdb, 1 mode", choices=list(CONFIGS))
    p.add_argument("--counts", type=int, nargs="+", default=[1, 10, 20, 50])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--example-agents", type=int, default=3, help="the agent count each build traces (and tunes) at")
    p.add_argument("--max-agents", type=int, default=1024, help="the largest agent count each build accepts")
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.config}; batch 1; builds traced at "
          f"{args.example_agents} agents, up to {args.max_agents}")
    print(machine_probe())
    print(f"one addmm [19, 128] x [128, 128]: {addmm_us(19):.1f} us; [380, 128] x [128, 128]: {addmm_us(380):.1f} us")
    torch.manual_seed(0)
    model = HumanSceneTransformer(CONFIGS[args.config]).eval()
    wrapper = TensorForecaster(model)
    with tempfile.TemporaryDirectory() as tmp:
        built = {}
        for name in args.variants:
            t = time.perf_counter()
            built[name] = AOTIForecaster(export_aoti(model, Path(tmp) / f"{name.replace('+', '_')}.pt2",
                                                     max_agents=args.max_agents, options=VARIANTS[name],
                                                     example_agents=args.example_agents))
            print(f"{name}: built in {time.perf_counter() - t:.0f} s", flush=True)
        print(f"{'humans':>6} {'eager ms':>9} " + " ".join(f"{n + ' ms':>24}" for n in built) + "  max |d| vs eager")
        for A in args.counts:
            x = inputs(wrapper, A)
            with torch.inference_mode():
                ref = wrapper(*x)
                eager = time_ms(lambda x=x: wrapper(*x), args.repeats)
                ms = {n: time_ms(lambda r=r, x=x: r(*x), args.repeats) for n, r in built.items()}
                err = max((a - b).abs().max().item() for r in built.values() for a, b in zip(r(*x), ref, strict=True))
            base = ms.get("default", next(iter(ms.values())))
            cells = " ".join(f"{v:11.2f} (x{base / v:4.2f} default)" for v in ms.values())
            print(f"{A:6d} {eager:9.2f} {cells}  {err:.1e}", flush=True)
    print("\n(x N default): speed-up over the default build in this run.")


if __name__ == "__main__":
    main()
