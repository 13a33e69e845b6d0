"""The HST loss: minimum-over-modes NLL of the positions plus a cross-entropy on the mixture logits.

Two ways to choose the mode the loss trains:

* ``"agent"`` (the authors' code): for each agent, the mode with the smallest NLL summed over its valid
  future steps; the cross-entropy pushes the scene-level logits towards each agent's chosen mode.
* ``"scene"`` (the paper's equations): one mode for the whole scene, the smallest NLL summed over all
  agents and steps; the cross-entropy pushes the logits towards it.
* ``"agent_ade"``: as ``"agent"``, but the mode whose mean is closest to the ground truth (the smallest
  summed Euclidean distance over the agent's valid steps: the criterion of minADE) rather than the one of
  smallest NLL, which can favour a wide mode over a close one.

With ``"agent"``, ``ce_nearest_share`` s (ours, 0 by default) splits the cross-entropy between the two
choices: ``(1 - s) * CE(mode of smallest NLL) + s * CE(mode of the closest mean)``; the position term keeps
the NLL's mode. The weights then rank the closest mean higher (the most likely mode's ADE) while the
covariances are trained as before.

The position term is the NLL of the chosen mode averaged over valid agent-steps; the total is
``position + ce_weight * ce + ade_weight * displacement``, where the displacement term (ours, off by
default) is the Euclidean distance of the chosen mode's mean to the ground truth averaged over the same
steps: the quantity minADE scores, with the same weight for every step, where the NLL weights a mean's
error by the inverse of its own covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.distributions import MultivariateNormal

from ...prediction import Prediction

MODE_SELECTIONS = ("agent", "scene", "agent_ade")


@dataclass
class LossOutput:
    total: torch.Tensor
    position: torch.Tensor
    ce: torch.Tensor
    modes: torch.Tensor  # the chosen mode: [B, A] (agent) or [B] (scene)
    displacement: torch.Tensor  # mean distance of the chosen mode's mean to the ground truth, metres


def component_nll(pred: Prediction, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, A, F, M] NLL of the ground truth under each mode's Gaussian; 0 where masked."""
    means = pred.means.float()
    safe = torch.where(mask[..., None], gt.float(), torch.zeros_like(gt, dtype=torch.float32))
    safe = safe.unsqueeze(3).expand_as(means)
    safe = torch.where(mask[..., None, None], safe, means.detach())  # finite, gradient-free stand-in
    nll = -MultivariateNormal(means, scale_tril=pred.scale_tril.float()).log_prob(safe)
    return torch.where(mask[..., None], nll, torch.zeros_like(nll))


def mode_distance(pred: Prediction, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, A, M] summed Euclidean distance of each mode's mean to the ground truth over the valid steps
    (no gradient: it only chooses)."""
    with torch.no_grad():
        d = (pred.means.float() - torch.nan_to_num(gt.float())[:, :, :, None]).norm(dim=-1)  # [B, A, F, M]
        return torch.where(mask[..., None], d, torch.zeros_like(d)).sum(2)


def check_ce_nearest_share(share: float, mode_selection: str) -> None:
    """Refuse a ``ce_nearest_share`` outside [0, 1], or one given with a mode choice other than ``"agent"``."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"ce_nearest_share must be in [0, 1], got {share!r}")
    if share and mode_selection != "agent":
        raise ValueError(f"ce_nearest_share needs mode_selection 'agent' (it mixes that choice with the "
                         f"closest mean), got {mode_selection!r}")


def hst_loss(pred: Prediction, gt: torch.Tensor, mask: torch.Tensor, mode_selection: str = "agent",
             ce_weight: float = 1.0, ade_weight: float = 0.0, ce_nearest_share: float = 0.0) -> LossOutput:
    """Loss for ``pred`` against ground truth ``gt`` ``[B, A, F, 2]`` on the valid steps ``mask`` ``[B, A, F]``."""
    check_ce_nearest_share(ce_nearest_share, mode_selection)
    nll = component_nll(pred, gt, mask)  # [B, A, F, M]
    steps = mask.sum().clamp(min=1)
    logits = pred.logits.float()  # [B, M]
    if mode_selection in ("agent", "agent_ade"):
        cost = nll.sum(2) if mode_selection == "agent" else mode_distance(pred, gt, mask)  # [B, A, M]
        k = cost.argmin(-1)  # [B, A]
        pick = k[:, :, None, None].expand(-1, -1, nll.shape[2], 1)  # [B, A, F, 1]
        chosen = nll.gather(3, pick).squeeze(3)  # [B, A, F]
        has = mask.any(-1)  # [B, A]
        B, A = k.shape
        flat = logits[:, None].expand(B, A, -1).reshape(B * A, -1)  # [B * A, M]
        ce_all = F.cross_entropy(flat, k.reshape(-1), reduction="none").view(B, A)
        if ce_nearest_share:
            near = mode_distance(pred, gt, mask).argmin(-1)  # [B, A]
            ce_near = F.cross_entropy(flat, near.reshape(-1), reduction="none").view(B, A)
            ce_all = (1 - ce_nearest_share) * ce_all + ce_nearest_share * ce_near
        ce = (ce_all * has).sum() / has.sum().clamp(min=1)
    elif mode_selection == "scene":
        k = nll.sum((1, 2)).argmin(-1)  # [B]
        pick = k[:, None, None, None].expand(*nll.shape[:3], 1)  # [B, A, F, 1]
        chosen = nll.gather(3, pick).squeeze(3)  # [B, A, F]
        has = mask.flatten(1).any(-1)  # [B]
        ce = (F.cross_entropy(logits, k, reduction="none") * has).sum() / has.sum().clamp(min=1)
    else:
        raise ValueError(f"mode_selection must be one of {MODE_SELECTIONS}, got {mode_selection!r}")
    position = chosen.sum() / steps
    with torch.set_grad_enabled(bool(ade_weight) and torch.is_grad_enabled()):  # else only reported
        mean = pred.means.float().gather(3, pick[..., None].expand(-1, -1, -1, 1, 2)).squeeze(3)  # [B, A, F, 2]
        err = torch.where(mask[..., None], mean - torch.nan_to_num(gt.float()), torch.zeros_like(mean))
        dist = (err.square().sum(-1) + 1e-12).sqrt() * mask  # [B, A, F]; finite gradient at a perfect step
        displacement = dist.sum() / steps
    total = position + ce_weight * ce + (ade_weight * displacement if ade_weight else 0.0)
    return LossOutput(total, position, ce, k, displacement)
