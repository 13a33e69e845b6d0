"""Lower precision for inference: bf16 autocast, bf16 weights (``model.to_bfloat16()``) and dynamic int8
linear layers against float32, on a shipped model. Accuracy on a validation split (never test) and eager
latency at 20 humans, the variants timed in turn in the same run.

    python benchmarks/precision.py --data-root ../shared/data/eth_ucy [--pretrained eth_ucy-zara1]
    python benchmarks/precision.py --dataset crowd --data-root CROWD --checkpoint RUN   # a jrdb-preset model

Prints minADE20 / minFDE20, ML-ADE and NLL on the validation split of the model's scene for each variant,
the change against float32, the largest change of any predicted mean, and ms per forward (batch 1, 20
humans) with the ratio to float32.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch
from latency import time_interleaved  # benchmarks/latency.py, beside this script
from torch.ao.quantization import quantize_dynamic
from torch.utils.data import Subset

from hstorch.data import eth_ucy
from hstorch.data.dataset import SceneBatch, WindowDataset
from hstorch.deploy import TensorForecaster
from hstorch.eval.runner import evaluate
from hstorch.models.hst.pretrained import load_pretrained, pretrained_info
from hstorch.prediction import Prediction


class Autocast:
    """A forecaster running another one under bf16 autocast."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model, self.num_modes = model, model.num_modes

    def forecast(self, batch: SceneBatch) -> Prediction:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            p = self.model.forecast(batch)
        return Prediction(p.means.float(), p.scale_tril.float(), p.logits.float())

    def __call__(self, *x: torch.Tensor) -> object:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return TensorForecaster(self.model)(*x)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data-root", required=True)
    p.add_argument("--pretrained", default="eth_ucy-zara1")
    p.add_argument("--checkpoint", help="a run folder instead of --pretrained (with --dataset crowd)")
    p.add_argument("--dataset", default="eth_ucy", choices=["eth_ucy", "crowd"],
                   help="crowd: the validation split of `hst data synth` output, JRDB protocol")
    p.add_argument("--humans", type=int, default=20)
    p.add_argument("--max-windows", type=int, default=400, help="an evenly spaced subset of the split (0: all)")
    p.add_argument("--repeats", type=int, default=40, help="timed calls of each variant")
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    if args.dataset == "crowd":
        from hstorch.data import crowd
        from hstorch.data import jrdb_protocol as jp
        from hstorch.train.checkpoint import load_model

        scene, name = "crowd", args.checkpoint or args.pretrained
        val = WindowDataset(crowd.load_split(args.data_root, "val"), jp.PROTOCOL, transform=jp.eval_transform())

        def load() -> torch.nn.Module:
            return load_model(args.checkpoint) if args.checkpoint else load_pretrained(args.pretrained)
    else:
        scene, name = pretrained_info(args.pretrained)["scene"], args.pretrained
        val = WindowDataset(eth_ucy.load_split(args.data_root, scene, "val"), eth_ucy.PROTOCOL)

        def load() -> torch.nn.Module:
            return load_pretrained(args.pretrained)
    if args.max_windows and len(val) > args.max_windows:
        val = Subset(val, np.linspace(0, len(val) - 1, args.max_windows).astype(int).tolist())
    fp32 = load().eval()
    int8 = quantize_dynamic(load().eval(), {torch.nn.Linear}, dtype=torch.qint8)
    bf16 = load().eval().to_bfloat16()
    variants = {"float32": fp32, "bf16 autocast": Autocast(fp32), "bf16 weights (to_bfloat16)": bf16,
                "int8 dynamic (linear layers)": int8}
    x = TensorForecaster(fp32).example_inputs(args.humans)
    if len(x) > 1:
        x[1][:, :, ::2] = float("nan")  # keypoints at about half of the agent-timesteps
    ref_means = None
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {name} on {scene} val "
          f"({len(val)} windows); latency: batch 1, {args.humans} humans, eager")
    print(f"{'variant':30s} {'minADE':>9} {'minFDE':>9} {'ML-ADE':>7} {'NLL':>7} {'max |d mean|':>12} "
          f"{'ms':>7} {'x fp32':>7}")
    calls = {name: m if isinstance(m, Autocast) else TensorForecaster(m) for name, m in variants.items()}
    rows = {}
    for name, m in variants.items():
        res = evaluate(m, val, k=None, batch_size=64, progress=False)
        with torch.inference_mode():
            means = calls[name](*x)[0].float()
        ref_means = means if ref_means is None else ref_means
        rows[name] = (res, (means - ref_means).abs().max().item())
    with torch.inference_mode():  # the variants called in turn, so that the machine's drift hits all alike
        ms = time_interleaved({name: (lambda c=c: c(*x)) for name, c in calls.items()}, repeats=args.repeats)
    for name, (res, d) in rows.items():
        print(f"{name:30s} {res['min_ade']:9.4f} {res['min_fde']:9.4f} {res['ml_ade']:7.3f} {res['nll']:7.3f} "
              f"{d:12.4f} {ms[name]:7.2f} {ms['float32'] / ms[name]:7.2f}")
    print("max |d mean|: the largest change of a predicted mean (m) on the latency input, against float32; ms: "
          f"median of {args.repeats} calls of each variant, the variants in turn.")


if __name__ == "__main__":
    main()
