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
* Coverage (optional): ``coverage_P`` is the share of valid agent-steps whose true position lies inside the
  mixture's P% highest-density region (:func:`hdr_level`); a calibrated model has ``coverage_P`` = P%.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from ..prediction import Prediction

if TYPE_CHECKING:
    from .collision import CollisionMap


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


def _log_density(x: torch.Tensor, means: torch.Tensor, tril: torch.Tensor, log_w: torch.Tensor) -> torch.Tensor:
    """``[n, S]`` log density, up to a constant, of the 2-D mixtures ``means`` ``[n, M, 2]``, lower
    Cholesky factors ``tril`` ``[n, M, 2, 2]`` and log weights ``log_w`` ``[n, M]`` at ``x`` ``[n, S, 2]``.
    The 2 x 2 triangular solve written out: a tenth of ``MultivariateNormal.log_prob``'s time here."""
    a, b, c = (tril[:, None, :, i, j] for i, j in ((0, 0), (1, 0), (1, 1)))  # [n, 1, M]
    d = x[:, :, None] - means[:, None]  # [n, S, M, 2]
    z1 = d[..., 0] / a
    z2 = (d[..., 1] - b * z1) / c
    return torch.logsumexp(log_w[:, None] - 0.5 * (z1 * z1 + z2 * z2) - torch.log(a * c), -1)


def hdr_level(pred: Prediction, gt: torch.Tensor, mask: torch.Tensor, num_samples: int = 100, seed: int = 0,
              chunk: int = 2048) -> torch.Tensor:
    """``[B, A, F]``: per agent and step, the mass of the smallest region of its mixture that holds the true
    position (the mixture's highest-density region through it), estimated as the share of ``num_samples``
    draws from the mixture denser there than the truth; NaN where masked. For a calibrated model the
    levels are uniform on [0, 1]: the truth lies in the P% region P% of the time (seeded: the same
    prediction gives the same levels)."""
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples!r}")
    out = torch.full(mask.shape, math.nan, dtype=torch.float32, device=mask.device)
    idx = mask.nonzero(as_tuple=True)
    if not len(idx[0]):
        return out
    means = pred.means[idx].float()  # [N, M, 2]
    tril = pred.scale_tril[idx].float()  # [N, M, 2, 2]
    log_w = pred.logits.float().log_softmax(-1)[idx[0]]  # [N, M]: the scene's weights, per agent-step
    truth = gt[idx].float()[:, None]  # [N, 1, 2]
    g = torch.Generator(device=means.device).manual_seed(seed)
    levels = []
    for lo in range(0, len(means), chunk):
        m, t, w = means[lo:lo + chunk], tril[lo:lo + chunk], log_w[lo:lo + chunk]
        n = len(m)
        comp = torch.multinomial(w.exp(), num_samples, replacement=True, generator=g)  # [n, S]
        eps = torch.randn(n, num_samples, 2, 1, generator=g, device=m.device)
        pick = comp[..., None].expand(n, num_samples, 2)
        draw = m.gather(1, pick) + (t.gather(1, pick[..., None].expand(n, num_samples, 2, 2)) @ eps).squeeze(-1)
        denser = _log_density(draw, m, t, w) > _log_density(truth[lo:lo + chunk], m, t, w)  # [n, S]
        levels.append(denser.float().mean(-1))
    out[idx] = torch.cat(levels)
    return out


def coverage_key(level: float) -> str:
    """``coverage_50`` for the 50% region."""
    return f"coverage_{round(100 * level):d}"


COVERAGE_LEVELS = tuple(round(0.05 * i, 2) for i in range(1, 20))  # 5% .. 95%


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
                    horizons_s: Sequence[float] = (), k: int | None = None, coverage: Sequence[float] = (),
                    collision_radius: float | None = None, history: torch.Tensor | None = None,
                    collision_map: CollisionMap | None = None) -> dict[str, torch.Tensor]:
    """Per-agent ``[B, A]`` metrics (NaN: no value) and per-step ``[B, A, F]`` NLL (key ``nll``).

    Keys: ``min_ade``, ``min_fde``, ``ml_ade``, ``ml_fde``, ``joint_min_ade``, ``joint_min_fde``,
    ``nll``, and ``<key>@<h>s`` for each horizon (NLL at a horizon is the NLL of that step); for each level
    P of ``coverage`` (in (0, 1)), ``coverage_<100 P>``: per step, 1 where the truth lies inside the
    mixture's P highest-density region (:func:`hdr_level`), else 0. With ``collision_radius``, the
    chance of a collision of each scored agent taken for a robot on its true path, and what happened
    (:func:`hstorch.eval.collision.collision_metrics`: flat, a value per pair-step and per robot-step;
    with the agents' ``history`` ``[B, A, H, 2]``, split into strangers and companions as well; with a
    ``collision_map``, its chances).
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
    if coverage:
        if not all(0 < c < 1 for c in coverage):
            raise ValueError(f"coverage levels must lie in (0, 1), got {list(coverage)}")
        level = hdr_level(pred, gt, mask)  # [B, A, F]
        for c in coverage:
            out[coverage_key(c)] = torch.where(mask, (level <= c).float(), torch.full_like(level, math.nan))
    if collision_radius is not None:
        from .collision import collision_metrics

        out.update(collision_metrics(pred.means, pred.scale_tril, pred.probs, gt, mask, collision_radius,
                                      history, collision_map))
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

    def merge(self, other: MetricAccumulator) -> None:
        """Add another accumulator's sums and counts (the metrics of other windows)."""
        for key, v in other.sums.items():
            self.sums[key] = self.sums.get(key, 0.0) + v
            self.counts[key] = self.counts.get(key, 0) + other.counts[key]

    def result(self) -> dict[str, float]:
        return {k: (self.sums[k] / self.counts[k] if self.counts[k] else math.nan) for k in self.sums}
