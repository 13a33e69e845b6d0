"""Trajectory metrics in torch: batched and mask-aware.

Conventions
-----------
* ``means`` ``[B, A, F, M, 2]``, ground truth ``gt`` ``[B, A, F, 2]`` and ``mask`` ``[B, A, F]`` (True where a
  step counts: the agent is scored and its ground truth exists). Values under a False mask never matter.
* A horizon of ``h`` seconds is exactly ``n = h / dt`` future steps (it must be a whole number of steps,
  computed without the off-by-one a ``int(t / dt)`` gives at dt = 1/3 s). ADE at ``h`` averages steps
  1..n; FDE at ``h`` is step n. An agent whose ground truth lacks step n has no FDE at ``h``; an agent with
  no valid step up to n has no ADE at ``h``.
* Marginal (per-agent) metrics pick the best mode for each agent; joint (per-scene) metrics pick one mode
  for the whole scene, the one minimising the sum over the scene's agents, and report every agent's error
  under it. ML metrics use the most likely mode (largest scene-level weight; first on ties).
* ``k`` < M restricts best-of-k to the k most likely modes.
* Aggregates: ADE/FDE-type figures average over agents; NLL averages over valid agent-steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ..prediction import Prediction


def horizon_steps(horizon_s: float, dt: float, num_future: int | None = None) -> int:
    """Future steps in ``horizon_s`` seconds at ``dt``; exact, or a ValueError."""
    n = horizon_s / dt
    steps = round(n)
    if steps < 1 or not math.isclose(n, steps, rel_tol=1e-6, abs_tol=1e-6):
        raise ValueError(f"horizon {horizon_s} s is not a whole number (>= 1) of dt = {dt} s steps")
    if num_future is not None and steps > num_future:
        raise ValueError(f"horizon {horizon_s} s = {steps} steps exceeds the {num_future} predicted steps")
    return steps


def _masked_mean(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of ``x`` over ``dim`` where ``mask``; NaN where nothing is valid."""
    m = mask.to(x.dtype)
    total = torch.where(mask, x, torch.zeros_like(x)).sum(dim)
    return total / m.sum(dim)  # 0/0 -> NaN on purpose


def displacement(means: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """[B, A, F, M] Euclidean distance of each mode's mean to the ground truth."""
    return torch.linalg.vector_norm(means - gt.unsqueeze(3), dim=-1)


def ade_per_mode(means: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, steps: int | None = None
                 ) -> torch.Tensor:
    """[B, A, M] average displacement over the valid steps among the first ``steps``."""
    n = steps or gt.shape[2]
    err = displacement(means[:, :, :n], gt[:, :, :n])  # [B, A, n, M]
    return _masked_mean(err, mask[:, :, :n, None].expand_as(err), dim=2)


def fde_per_mode(means: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, steps: int | None = None
                 ) -> torch.Tensor:
    """[B, A, M] displacement at step ``steps`` (default: the last); NaN where that step is invalid."""
    i = (steps or gt.shape[2]) - 1
    err = displacement(means[:, :, i:i + 1], gt[:, :, i:i + 1])[:, :, 0]  # [B, A, M]
    return torch.where(mask[:, :, i, None], err, torch.full_like(err, math.nan))


def best_of(per_mode: torch.Tensor) -> torch.Tensor:
    """[B, A] minimum over modes (NaN stays NaN for agents without a value)."""
    return per_mode.min(dim=-1).values


def joint_best_of(per_mode: torch.Tensor) -> torch.Tensor:
    """[B, A] each agent's value under the scene's single best mode (min of the sum over agents)."""
    valid = ~per_mode.isnan()
    scene_cost = torch.where(valid, per_mode, torch.zeros_like(per_mode)).sum(1)  # [B, M]
    best = scene_cost.argmin(-1)  # [B]
    return per_mode.gather(2, best[:, None, None].expand(-1, per_mode.shape[1], 1)).squeeze(-1)


def of_mode(per_mode: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
    """[B, A] values of mode ``mode`` ``[B]``."""
    return per_mode.gather(2, mode[:, None, None].expand(-1, per_mode.shape[1], 1)).squeeze(-1)


def gmm_nll(pred: Prediction, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, A, F] negative log-likelihood of the ground truth under the mixture; NaN where masked."""
    safe_gt = torch.where(mask[..., None], gt, pred.means[:, :, :, 0])  # finite stand-in under the mask
    nll = -pred.distribution().log_prob(safe_gt)
    return torch.where(mask, nll, torch.full_like(nll, math.nan))


def top_k_modes(pred: Prediction, k: int) -> Prediction:
    """The ``k`` most likely modes of ``pred`` (weights renormalised by the softmax)."""
    if k >= pred.num_modes:
        return pred
    idx = pred.logits.topk(k, dim=-1).indices  # [B, k]
    B, A, F, _, _ = pred.means.shape
    means = pred.means.gather(3, idx[:, None, None, :, None].expand(B, A, F, k, 2))
    tril = pred.scale_tril.gather(3, idx[:, None, None, :, None, None].expand(B, A, F, k, 2, 2))
    return Prediction(means, tril, pred.logits.gather(1, idx))


METRIC_KEYS = ("min_ade", "min_fde", "joint_min_ade", "joint_min_fde", "ml_ade", "ml_fde", "nll")
"""The metrics :func:`compute_metrics` returns (each lower is better)."""
MEANS_ONLY_KEYS = METRIC_KEYS[:4]
"""Those of them that depend on the modes' means alone (not on their weights or covariances)."""


def compute_metrics(pred: Prediction, gt: torch.Tensor, mask: torch.Tensor, dt: float,
                    horizons_s: Sequence[float] = (), k: int | None = None) -> dict[str, torch.Tensor]:
    """Per-agent ``[B, A]`` metrics (NaN: no value) and per-step ``[B, A, F]`` NLL (key ``nll``).

    Keys: ``min_ade``, ``min_fde``, ``ml_ade``, ``ml_fde``, ``joint_min_ade``, ``joint_min_fde``,
    ``nll``, and ``<key>@<h>s`` for each horizon (NLL at a horizon is the NLL of that step).
    """
    F = gt.shape[2]
    ml = pred.most_likely_mode()
    best = top_k_modes(pred, k) if k else pred
    out: dict[str, torch.Tensor] = {}
    full_nll = gmm_nll(pred, gt, mask)
    for suffix, steps in [("", F)] + [(f"@{h:g}s", horizon_steps(h, dt, F)) for h in horizons_s]:
        ade_all = ade_per_mode(pred.means, gt, mask, steps)
        fde_all = fde_per_mode(pred.means, gt, mask, steps)
        ade_k = ade_per_mode(best.means, gt, mask, steps)
        fde_k = fde_per_mode(best.means, gt, mask, steps)
        out["min_ade" + suffix] = best_of(ade_k)
        out["min_fde" + suffix] = best_of(fde_k)
        out["joint_min_ade" + suffix] = joint_best_of(ade_k)
        out["joint_min_fde" + suffix] = joint_best_of(fde_k)
        out["ml_ade" + suffix] = of_mode(ade_all, ml)
        out["ml_fde" + suffix] = of_mode(fde_all, ml)
        out["nll" + suffix] = full_nll if not suffix else full_nll[:, :, steps - 1:steps]
    return out


class MetricAccumulator:
    """Sums metrics over batches: per-agent keys average over agents, NLL keys over agent-steps."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def update(self, metrics: dict[str, torch.Tensor]) -> None:
        for key, v in metrics.items():
            valid = ~v.isnan()
            self.sums[key] = self.sums.get(key, 0.0) + float(v[valid].double().sum())
            self.counts[key] = self.counts.get(key, 0) + int(valid.sum())

    def result(self) -> dict[str, float]:
        return {k: (self.sums[k] / self.counts[k] if self.counts[k] else math.nan) for k in self.sums}
