"""The training loop on real ETH/UCY windows: where the time goes (data loading vs the step) and what
bucketing scenes by agent count saves, measured in the same run.

    python benchmarks/train_loop.py --data-root ../shared/data/eth_ucy [--scene zara1] [--batches 30]
    python benchmarks/train_loop.py --data-root ../shared/data/eth_ucy --batch-sizes 4 8 16 32

Prints samples/s of each variant and its ratio to the unbucketed loop, plus the share of the time spent
making batches (augmentation + collation, in the main process as the trainer does with num_workers=0).
With ``--batch-sizes``, the bucketed loop at each batch size instead (the same number of samples each, about
``--batches`` x 16), against batch 16: how the rate per sample depends on the batch size. With
``--max-agents``, the bucketed loop with at most that many agents per training window (the focus agent and
its closest neighbours; ``--set max_agents=N`` in ``hst train``), against the default 14.

    python benchmarks/train_loop.py --data-root ../shared/data/eth_ucy --max-agents 14 8
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from hstorch.data.dataset import collate_scenes
from hstorch.models.hst import PRESETS, HumanSceneTransformer
from hstorch.models.hst.loss import hst_loss
from hstorch.train.data import eth_ucy_datasets
from hstorch.train.trainer import EpochBatchSampler, TrainConfig


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data-root", required=True)
    p.add_argument("--scene", default="zara1")
    p.add_argument("--batches", type=int, default=30, help="batches per variant per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batch-sizes", type=int, nargs="+", help="compare these batch sizes (bucketed)")
    p.add_argument("--max-agents", type=int, nargs="+", help="compare these agent limits per window (bucketed)")
    args = p.parse_args()
    model_cfg = PRESETS["eth_ucy"].replace(attention_dropout=0.0)
    cfg = TrainConfig()
    limits = [cfg.max_agents] + [m for m in args.max_agents or () if m != cfg.max_agents]
    datasets = {}
    for m in limits:
        train_set = eth_ucy_datasets(args.data_root, args.scene, model_cfg, TrainConfig(max_agents=m))[0]
        datasets[m] = (train_set, np.minimum(train_set.agent_counts(), m))
    train_set, sizes = datasets[cfg.max_agents]
    torch.manual_seed(0)
    model = HumanSceneTransformer(model_cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def run(bucket: bool, epoch: int, batch_size: int = cfg.batch_size, max_agents: int = cfg.max_agents
            ) -> tuple[float, float, int, float]:
        train_set, sizes = datasets[max_agents]
        sampler = EpochBatchSampler(len(train_set), batch_size, 0, epoch, sizes=sizes if bucket else None)
        data_s = step_s = 0.0
        samples, agents = 0, []
        for idx in sampler.batches[: max(1, args.batches * cfg.batch_size // batch_size)]:
            t = time.perf_counter()
            batch = collate_scenes([train_set[i] for i in idx])
            t2 = time.perf_counter()
            loss = hst_loss(model(batch), batch.future(), batch.future_mask()).total
            opt.zero_grad()
            loss.backward()
            opt.step()
            data_s += t2 - t
            step_s += time.perf_counter() - t2
            samples += len(idx)
            agents.append(batch.positions.shape[1])
        return samples / (data_s + step_s), data_s / (data_s + step_s), samples, float(np.mean(agents))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.scene} train, "
          f"{len(train_set)} windows, batch {cfg.batch_size}, at most {cfg.max_agents} agents")
    results: dict[str, list[tuple[float, float, int, float]]] = {}
    if args.max_agents:
        for r in range(args.rounds):
            for m in limits:
                results.setdefault(f"bucketed, at most {m} agents", []).append(run(True, epoch=r, max_agents=m))
    elif args.batch_sizes:
        sizes_wanted = [cfg.batch_size] + [b for b in args.batch_sizes if b != cfg.batch_size]
        for r in range(args.rounds):
            for bs in sizes_wanted:
                results.setdefault(f"bucketed, batch {bs}", []).append(run(True, epoch=r, batch_size=bs))
    else:
        for r in range(args.rounds):
            for name in ("unbucketed", "bucketed by agent count"):
                results.setdefault(name, []).append(run(name != "unbucketed", epoch=r))
    ref = None
    for name, rs in results.items():
        sps = statistics.median(x[0] for x in rs)
        ref = ref or sps
        print(f"{name:26s} {sps:7.2f} samples/s  x{sps / ref:5.2f}   data share "
              f"{statistics.median(x[1] for x in rs):5.1%}   mean padded agents {np.mean([x[3] for x in rs]):5.1f}")


if __name__ == "__main__":
    main()
