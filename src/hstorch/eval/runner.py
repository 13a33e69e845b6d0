"""Run a forecaster over a dataset of windows and aggregate the metrics."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import pandas as pd
import torch
from torch.utils.data import DataLoader, Sampler, Subset
from tqdm import tqdm

from ..data.dataset import SceneBatch, WindowDataset, collate_scenes, require_scene_points
from ..data.windows import Scene, WindowSpec
from ..models.baselines import last_two_observed
from ..models.registry import Forecaster
from ..prediction import Prediction
from .collision import CollisionMap, collision_skill
from .metrics import MetricAccumulator, compute_metrics


class BucketBatchSampler(Sampler[list[int]]):
    """Batches of windows with similar agent counts, in a deterministic order (ascending count).

    A batch holds at most ``batch_size`` windows and, padded to its largest window, at most
    ``agent_budget`` agent rows: big scenes go in small batches, so that padding (whose attention cost
    grows with the square of the padded agent count) stays small.
    """

    def __init__(self, agent_counts: np.ndarray, batch_size: int, agent_budget: int | None = None) -> None:
        order = np.argsort(agent_counts, kind="stable")
        counts = np.maximum(np.asarray(agent_counts)[order], 1)
        self.batches: list[list[int]] = []
        start = 0
        while start < len(order):
            end = min(start + batch_size, len(order))
            if agent_budget is not None:  # ascending counts: the last window of a batch is its largest
                fits = np.flatnonzero(counts[start:end] * np.arange(1, end - start + 1) <= agent_budget)
                end = start + (int(fits[-1]) + 1 if len(fits) else 1)
            self.batches.append(order[start:end].tolist())
            start = end

    def __iter__(self):  # noqa: ANN204
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def model_spec(model: object, spec: WindowSpec) -> WindowSpec:
    """``spec`` as ``model`` (a forecaster, or an HST's config) needs its windows cut: with its scene memory
    (``HSTConfig.scene_memory``, as a flow field with ``scene_memory_flow``), if any, and the static scene
    points near its agents only (``HSTConfig.scene_radius``), if set."""
    cfg = getattr(model, "cfg", model)
    cell = getattr(cfg, "scene_memory", 0.0)
    if cell:
        spec = spec.with_memory(cell, cfg.scene_memory_points, getattr(cfg, "scene_memory_flow", 0.0))
    radius = float(getattr(cfg, "scene_radius", 0.0) or 0.0)
    return replace(spec, scene_radius=radius) if radius else spec


def bucketed_loader(dataset: WindowDataset | Subset, batch_size: int = 64, agent_budget: int | None = 256,
                    with_keys: bool = False, collate: Callable[[Sequence[Scene]], object] | None = None
                    ) -> DataLoader:
    """Batches of windows with similar agent counts (:class:`BucketBatchSampler`), in a fixed order; with
    ``with_keys``, each batch with its windows' ``(recording, timestamp, agent_ids)``, in batch order;
    ``collate``: what makes a batch of the scenes instead (:func:`collate_scenes`)."""
    counts = dataset.agent_counts() if isinstance(dataset, WindowDataset) else \
        dataset.dataset.agent_counts()[dataset.indices]
    return DataLoader(dataset, batch_sampler=BucketBatchSampler(counts, batch_size, agent_budget),
                      collate_fn=collate or (_collate_with_keys if with_keys else collate_scenes),
                      generator=torch.Generator().manual_seed(0))


def _collate_with_keys(scenes: Sequence[Scene]) -> tuple[SceneBatch, list[tuple[str, float, np.ndarray]]]:
    return collate_scenes(scenes), [(s.recording, s.timestamp, s.agent_ids) for s in scenes]


@torch.no_grad()
def evaluate(model: Forecaster, dataset: WindowDataset | Subset, horizons_s: Sequence[float] = (),
             k: int | None = None, batch_size: int = 64, progress: bool = True,
             desc: str = "eval", agent_budget: int | None = 256, coverage: Sequence[float] = (),
             per_agent: list[pd.DataFrame] | None = None, collision_radius: float | None = None,
             collision_map: CollisionMap | None = None) -> dict[str, float]:
    """Aggregate metrics of ``model`` over every window of ``dataset`` (see :mod:`.metrics`; ``coverage``:
    the levels of the highest-density regions to report coverage for). Batches hold at most
    ``batch_size`` windows and ``agent_budget`` padded agent rows (:class:`BucketBatchSampler`). With a
    list ``per_agent``, a table of every scored agent's own figures is appended to it per batch
    (:func:`agent_rows`). ``collision_radius``: also the calibration of the chance of a collision
    (:func:`hstorch.eval.collision.collision_metrics`; with a ``collision_map``, of its chances)."""
    if len(dataset) == 0:
        raise ValueError("the dataset has no windows to evaluate")
    acc = MetricAccumulator()
    scored = _accumulate(acc, model, dataset, horizons_s, k, batch_size, progress, desc, agent_budget, coverage,
                         per_agent, collision_radius, collision_map)
    return metrics_result(acc, scored, len(dataset), model, k)


def evaluate_parts(model: Forecaster, parts: dict[str, WindowDataset | Subset], horizons_s: Sequence[float] = (),
                   k: int | None = None, batch_size: int = 64, progress: bool = True, agent_budget: int | None = 256,
                   coverage: Sequence[float] = (), per_agent: list[pd.DataFrame] | None = None,
                   collision_radius: float | None = None, collision_map: CollisionMap | None = None
                   ) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """:func:`evaluate` of each part (a recording, say) and of all of them pooled (every scored agent counts
    once, as one :func:`evaluate` of all their windows would count it), in one pass over the windows.
    Parts without windows are left out. ``per_agent``, ``collision_radius``: as :func:`evaluate`'s."""
    parts = {name: ds for name, ds in parts.items() if len(ds)}
    if not parts:
        raise ValueError("the dataset has no windows to evaluate")
    total, per, scored_all = MetricAccumulator(), {}, 0
    for name, ds in parts.items():
        acc = MetricAccumulator()
        scored = _accumulate(acc, model, ds, horizons_s, k, batch_size, progress, name, agent_budget, coverage,
                             per_agent, collision_radius, collision_map)
        per[name] = metrics_result(acc, scored, len(ds), model, k)
        total.merge(acc)
        scored_all += scored
    return per, metrics_result(total, scored_all, sum(len(ds) for ds in parts.values()), model, k)


def _accumulate(acc: MetricAccumulator, model: Forecaster, dataset: WindowDataset | Subset,
                horizons_s: Sequence[float], k: int | None, batch_size: int, progress: bool, desc: str,
                agent_budget: int | None, coverage: Sequence[float], per_agent: list[pd.DataFrame] | None = None,
                collision_radius: float | None = None, collision_map: CollisionMap | None = None) -> int:
    """Add the metrics of every window of ``dataset`` to ``acc`` (and a table of its scored agents to
    ``per_agent``); the number of agents scored."""
    require_scene_points(getattr(model, "cfg", None), dataset)
    scored = 0
    for item in tqdm(bucketed_loader(dataset, batch_size, agent_budget, with_keys=per_agent is not None),
                     desc=desc, unit="batch", disable=not progress, leave=False):
        batch, keys = item if per_agent is not None else (item, None)
        batch: SceneBatch
        if not batch.score_mask.any():  # e.g. every agent filtered out (the 7 m rule): nothing to score
            continue
        pred = checked_prediction(model.forecast(batch), batch, model)
        scored += score_batch(acc, batch, pred, horizons_s, k, coverage, per_agent, keys, collision_radius,
                              collision_map)
    return scored


def score_batch(acc: MetricAccumulator, batch: SceneBatch, pred: Prediction, horizons_s: Sequence[float] = (),
                k: int | None = None, coverage: Sequence[float] = (), per_agent: list[pd.DataFrame] | None = None,
                keys: Sequence[tuple[str, float, np.ndarray]] | None = None,
                collision_radius: float | None = None, collision_map: CollisionMap | None = None) -> int:
    """Add the metrics of one batch's (checked) prediction to ``acc`` (and its scored agents' rows to
    ``per_agent``, with the windows' ``keys``); the number of agents scored."""
    mask = batch.future_mask()
    metrics = compute_metrics(pred, batch.future(), mask, batch.dt, horizons_s, k, coverage, collision_radius,
                              batch.history(), collision_map)
    acc.update(metrics)
    if per_agent is not None:
        per_agent.append(agent_rows(keys, batch, mask, metrics))
    return int(batch.score_mask.sum())


AGENT_KEYS = ("min_ade", "min_fde", "ml_ade", "ml_fde", "joint_min_ade", "joint_min_fde")


def agent_rows(keys: Sequence[tuple[str, float, np.ndarray]], batch: SceneBatch, mask: torch.Tensor,
               metrics: dict[str, torch.Tensor]) -> pd.DataFrame:
    """A row per scored agent of ``batch``, whose windows are ``keys`` (each ``(recording, timestamp,
    agent_ids)``, as :func:`bucketed_loader` gives them), with its future mask ``[B, A, F]`` and
    :func:`~.metrics.compute_metrics`' ``metrics`` of it: ``recording``, ``timestamp`` (the window's current
    step, s), ``agent_id``, ``observed`` (history steps it was seen at), ``keypoint_steps`` (history steps
    with any keypoint, 0 without keypoints), ``speed`` (m/s between its last
    two observed positions; NaN when seen once), ``future_steps`` (future steps known, which the NLL
    averages over), the per-agent figures of :data:`AGENT_KEYS` (the FDEs NaN for an
    agent not seen at the last step) and ``nll`` (its mean over the known steps). The dataset's figures
    are their means over the rows (the NLL weighted by ``future_steps``): rows of two models on the same
    windows pair up on ``recording``, ``timestamp`` and ``agent_id``."""
    b, a = (t.numpy() for t in torch.nonzero(batch.score_mask, as_tuple=True))
    mask = mask[b, a]  # [N, F]
    nll = torch.where(mask, metrics["nll"][b, a], torch.zeros(())).sum(-1) / mask.sum(-1).clamp(min=1)
    hist = batch.history()[b, a]  # [N, H, 2]
    p_last, p_prev, last, prev = last_two_observed(hist[None])  # [1, N, 2] x 2, [1, N] x 2
    gap = ((last - prev).clamp(min=1) * batch.dt).to(hist.dtype)  # [1, N] seconds between the two
    speed = torch.where(prev >= 0, torch.linalg.vector_norm(p_last - p_prev, dim=-1) / gap, torch.nan)[0]
    rows = {"recording": [keys[i][0] for i in b], "timestamp": [round(keys[i][1], 6) for i in b],
            "agent_id": [keys[i][2][j] for i, j in zip(b, a, strict=True)],
            "observed": torch.isfinite(hist).all(-1).sum(-1).numpy(),
            "keypoint_steps": (np.zeros(len(b), np.int64) if batch.keypoints is None else  # [N] steps with a pose
                               torch.isfinite(batch.keypoints[b, a, :batch.num_hist]).all(-1).any(-1).sum(-1).numpy()),
            "speed": speed.double().numpy(),
            "future_steps": mask.sum(-1).numpy()}
    rows.update({key: metrics[key][b, a].double().numpy() for key in AGENT_KEYS})
    rows["nll"] = nll.double().numpy()
    return pd.DataFrame(rows)


def checked_prediction(pred: Prediction, batch: SceneBatch, model: Forecaster) -> Prediction:
    """A forecaster's prediction checked against its batch, with the values of agents that are not scored
    (padding, context) made finite: nobody reads them, but torch.distributions checks every value, and a
    model of one's own that predicts NaN for a padding agent (copying its NaN history) failed deep inside
    it. Non-finite values for a scored agent are refused, naming it."""
    B, A = batch.positions.shape[:2]
    if tuple(pred.means.shape[:2]) != (B, A):
        raise ValueError(f"the model predicted for {tuple(pred.means.shape[:2])} (scenes, agents); the batch "
                         f"holds {(B, A)}")
    if pred.means.shape[2] != batch.num_future:
        raise ValueError(f"model predicted {pred.means.shape[2]} steps, expected {batch.num_future}")
    if pred.num_modes != model.num_modes:
        raise ValueError(f"the model predicted {pred.num_modes} modes, and its num_modes says {model.num_modes}")
    if torch.isnan(pred.logits).any() or (pred.logits == float("inf")).any():
        raise ValueError("the model's mixture logits hold NaN or +inf")
    finite = torch.isfinite(pred.means).all(-1) & torch.isfinite(pred.scale_tril).flatten(-2).all(-1)  # [B,A,F,M]
    bad = ~finite.flatten(2).all(-1) & batch.score_mask  # [B, A]
    if bad.any():
        b, a = (int(i) for i in torch.nonzero(bad)[0])
        raise ValueError(f"the model predicted non-finite means or Cholesky factors for {int(bad.sum())} scored "
                         f"agent(s) (first: scene {b} of the batch, agent {a})")
    if finite.all():
        return pred
    keep = batch.score_mask[:, :, None, None].to(pred.means.device)  # [B, A, 1, 1]
    eye = torch.eye(2, dtype=pred.scale_tril.dtype, device=pred.scale_tril.device)
    return Prediction(torch.where(keep[..., None], pred.means, torch.zeros_like(pred.means)),
                      torch.where(keep[..., None, None], pred.scale_tril, eye), pred.logits)


def metrics_result(acc: MetricAccumulator, scored: int, windows: int, model: Forecaster, k: int | None
                   ) -> dict[str, float]:
    """The figures of ``acc``, with the counts of agents scored (and of those seen at the last step), of
    windows, and the ``k`` of best-of-k."""
    res = acc.result()
    res.update(collision_skill(res, acc.counts))
    res["num_agents_scored"] = scored
    # those of them seen at the last predicted step: the only ones min_fde and ml_fde count (score="future"
    # masks a scored agent's missing future steps, so a track that ends early has an ADE and no FDE)
    res["num_agents_final"] = acc.counts.get("min_fde", 0)
    res["num_windows"] = windows
    res["k"] = min(k or model.num_modes, model.num_modes)
    return res


def average_results(per_scene: dict[str, dict[str, float]]) -> dict[str, float]:
    """Unweighted mean over scenes of every float metric (the ETH/UCY convention for the 'Avg' column)."""
    keys = [k for k, v in next(iter(per_scene.values())).items() if isinstance(v, float)]
    out = {k: float(np.mean([r[k] for r in per_scene.values()])) for k in keys}
    for key in ("num_agents_scored", "num_agents_final"):
        out[key] = int(sum(r.get(key, 0) for r in per_scene.values()))
    out["num_windows"] = int(sum(r["num_windows"] for r in per_scene.values()))
    out["k"] = next(iter(per_scene.values()))["k"]
    return out
