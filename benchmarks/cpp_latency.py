"""One forecast from C++ against the same package called from Python: the AOTInductor package of the
authors' presets (``hst export --format aoti``), batch 1, at 1, 10, 20, 50 and 100 humans, called through
``examples/cpp/forecast --time N`` (``hst::Forecaster``: inputs copied in, outputs copied out, the mode
weights' softmax) and through ``AOTIForecaster`` in Python (the backend "aoti" of benchmarks/latency.py).

    python benchmarks/cpp_latency.py [--configs "jrdb, 1 mode" ...] [--counts 1 10 20 50 100] [--repeats 200]

Needs cmake and a C++ compiler (the example is built against this environment's libtorch, about 15 s);
each package takes one to two minutes to build. The two are timed in turns (``--rounds``, Python then C++
in each round; the median of each one's round medians), so that a change in the shared machine's speed hits
both. Prints ms, Hz, the ratio Python / C++, and C++'s Hz against the authors' TensorFlow model timed on a
machine like this one (issue 6). The C++ means are checked against Python's (1e-4 m) at every count.
"""

from __future__ import annotations

import argparse
import io
import statistics
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from latency import AUTHORS_HZ, CONFIGS, COUNTS, inputs, machine_probe, time_ms  # benchmarks/latency.py

from hstorch.deploy import AOTIForecaster, TensorForecaster, export_aoti
from hstorch.models.hst import HumanSceneTransformer

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "cpp"


def build_example(build: Path) -> Path:
    prefix = f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}"
    for cmd in (["cmake", "-S", str(EXAMPLE), "-B", str(build), prefix], ["cmake", "--build", str(build)]):
        subprocess.run(cmd, check=True, capture_output=True)
    return build / "forecast"


def write_csv(path: Path, x: tuple[torch.Tensor, ...], names: list[str]) -> None:
    """The example's input (examples/cpp/forecast.cpp): a row per agent and step, step 0 = now."""
    history = x[0][0].numpy()  # [A, H, 2]
    A, H = history.shape[:2]
    cols: dict[str, np.ndarray] = {"agent": np.repeat(np.arange(A), H), "step": np.tile(np.arange(H) - H + 1, A),
                                   "x": history[..., 0].reshape(-1), "y": history[..., 1].reshape(-1)}
    extra = dict(zip(names[1:], x[1:], strict=True))
    if "head_yaw" in extra:
        cols["head_yaw"] = extra["head_yaw"][0].numpy().reshape(-1)
    if "keypoints" in extra:
        kp = extra["keypoints"][0].numpy().reshape(A * H, 99)
        cols.update({f"k{k}": kp[:, k] for k in range(99)})
    pd.DataFrame(cols).to_csv(path, index=False, na_rep="nan")


def cpp_ms(program: Path, package: Path, csv: Path, repeats: int) -> tuple[float, pd.DataFrame]:
    run = subprocess.run([str(program), str(package), str(csv), "--time", str(repeats)], capture_output=True,
                         text=True, check=True)
    line = next(s for s in run.stderr.splitlines() if "median" in s)
    return float(line.split("median ")[1].split(" ms")[0]), pd.read_csv(io.StringIO(run.stdout))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    p.add_argument("--counts", type=int, nargs="+", default=list(COUNTS))
    p.add_argument("--repeats", type=int, default=200, help="calls per timing (fewer where they would take over 5 s)")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch 1; the AOTInductor package "
          "from Python (AOTIForecaster) and from C++ (examples/cpp, hst::Forecaster)")
    print(machine_probe())
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        program = build_example(Path(tmp) / "build")
        print(f"examples/cpp built in {time.perf_counter() - t:.0f} s")
        for name in args.configs:
            torch.manual_seed(0)
            model = HumanSceneTransformer(CONFIGS[name]).eval()
            wrapper = TensorForecaster(model)
            t = time.perf_counter()
            package = export_aoti(model, Path(tmp) / "hst.pt2")
            forecaster = AOTIForecaster(package)
            print(f"\n{name} (package built in {time.perf_counter() - t:.0f} s)")
            print(f"{'humans':>6} {'python ms':>10} {'c++ ms':>8} {'python Hz':>10} {'c++ Hz':>8} "
                  f"{'python/c++':>10} {'authors Hz':>10} {'c++ x authors':>13}")
            for A in args.counts:
                x = inputs(wrapper, A)
                csv = Path(tmp) / "history.csv"
                write_csv(csv, x, wrapper.input_names)

                def call(f: AOTIForecaster = forecaster, x: tuple[torch.Tensor, ...] = x) -> object:
                    with torch.inference_mode():
                        return f(*x)

                py, cpp = [], []
                for _ in range(args.rounds):
                    py.append(time_ms(call, args.repeats))
                    calls = max(3, min(args.repeats, int(5000 / py[-1])))  # about 5 s, as time_ms in Python
                    ms, out = cpp_ms(program, package, csv, calls)
                    cpp.append(ms)
                means = call()[0][0].numpy()  # [A, F, M, 2]
                F, M = means.shape[1:3]
                got = out.sort_values(["agent", "mode", "step"])[["x", "y"]].to_numpy().reshape(A, M, F, 2)
                err = np.abs(got.transpose(0, 2, 1, 3) - means).max()
                assert err < 1e-4, f"C++ means differ from Python's by {err:.2g} m at {A} humans"
                py_ms, c_ms = statistics.median(py), statistics.median(cpp)
                authors = AUTHORS_HZ[name][COUNTS.index(A)] if A in COUNTS else float("nan")
                print(f"{A:>6} {py_ms:>10.3f} {c_ms:>8.3f} {1000 / py_ms:>10.1f} {1000 / c_ms:>8.1f} "
                      f"{py_ms / c_ms:>10.2f} {authors:>10.2f} {1000 / c_ms / authors:>13.1f}")


if __name__ == "__main__":
    main()
