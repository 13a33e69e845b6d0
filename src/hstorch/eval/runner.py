"""Run a forecaster over a dataset of windows and aggregate the metrics."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler, Subset
from tqdm import tqdm

from ..data.dataset import SceneBatch, WindowDataset, collate_scenes
from ..models.registry import Forecaster
from .metrics import MetricAccumulator, compute_metrics


class BucketBatchSampler(Sampler[list[int]]):
    """Batches of windows with similar agent counts (less padding), in a deterministic order."""

    def __init__(self, agent_counts: np.ndarray, batch_size: int) -> None:
        order = np.argsort(agent_counts, kind="stable")
        self.batches = [order[i:i + batch_size].tolist() for i in range(0, len(order), batch_size)]

    def __iter__(self):  # noqa: ANN204
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


@torch.no_grad()
def evaluate(model: Forecaster, dataset: WindowDataset | Subset, horizons_s: Sequence[float] = (),
             k: int | None = None, batch_size: int = 64, progress: bool = True,
             desc: str = "eval") -> dict[str, float]:
    """Aggregate metrics of ``model`` over every window of ``dataset`` (see :mod:`.metrics`)."""
    if len(dataset) == 0:
        raise ValueError("the dataset has no windows to evaluate")
    counts = dataset.agent_counts() if isinstance(dataset, WindowDataset) else \
        dataset.dataset.agent_counts()[dataset.indices]
    loader = DataLoader(dataset, batch_sampler=BucketBatchSampler(counts, batch_size),
                        collate_fn=collate_scenes, generator=torch.Generator().manual_seed(0))
    acc = MetricAccumulator()
    scored = 0
    for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress, leave=False):
        batch: SceneBatch
        if not batch.score_mask.any():  # e.g. every agent filtered out (the 7 m rule): nothing to score
            continue
        pred = model.forecast(batch)
        if pred.means.shape[2] != batch.num_future:
            raise ValueError(f"model predicted {pred.means.shape[2]} steps, expected {batch.num_future}")
        mask = batch.future_mask()
        acc.update(compute_metrics(pred, batch.future(), mask, batch.dt, horizons_s, k))
        scored += int(batch.score_mask.sum())
    res = acc.result()
    res["num_agents_scored"] = scored
    res["num_windows"] = len(dataset)
    res["k"] = min(k or model.num_modes, model.num_modes)
    return res


def average_results(per_scene: dict[str, dict[str, float]]) -> dict[str, float]:
    """Unweighted mean over scenes of every float metric (the ETH/UCY convention for the 'Avg' column)."""
    keys = [k for k, v in next(iter(per_scene.values())).items() if isinstance(v, float)]
    out = {k: float(np.mean([r[k] for r in per_scene.values()])) for k in keys}
    out["num_agents_scored"] = int(sum(r["num_agents_scored"] for r in per_scene.values()))
    out["num_windows"] = int(sum(r["num_windows"] for r in per_scene.values()))
    out["k"] = next(iter(per_scene.values()))["k"]
    return out
