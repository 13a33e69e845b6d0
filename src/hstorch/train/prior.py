"""Fitting the motion prior (``HSTConfig.motion_prior``) before training.

Every agent of up to ``windows`` training windows (drawn at random; ``None``: every window), each drawn
``passes`` times with the training transforms (a new draw per pass, as a new epoch of training would draw
them: histories come cut short as in training), whose F future steps are all known gives one example: its
observed history (and, with ``prior_neighbours``, its nearest agents) and its future's deviation from the
model's anchor, both in its heading frame. The prior's MLP is trained on them winner-takes-all: for
each example the loss is the mean distance over the future steps of the nearest of the M trajectories,
the quantity minADE scores, so the M trajectories spread over the ways an agent with that history goes
on. Each batch is also mirrored across the heading at random (a left turn is as likely as a right one).
Adam, a cosine decay over ``steps``. Then the weights are copied into the model's prior, which the
network's training leaves as it is.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from ..data.dataset import collate_scenes
from ..models.hst import HumanSceneTransformer
from ..models.hst.prior import MotionPrior, heading_turn


@torch.no_grad()
def prior_examples(model: HumanSceneTransformer, dataset: Dataset, windows: int | None = 4000, seed: int = 0,
                   batch_size: int = 64, progress: bool = True, passes: int = 1
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``[N, 3H]`` prior inputs (``MotionPrior.inputs``; ``[N, 3H + 5K]`` with ``prior_neighbours`` K) and
    ``[N, F, 2]`` deviations from the anchor in the heading frame, of every agent with a whole future and
    at least one observed position in up to ``windows`` windows of ``dataset`` (``None``: all), each drawn
    ``passes`` times (epochs ``0 .. passes - 1`` of a dataset with ``set_epoch``; its epoch is restored
    after)."""
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes!r}")
    n = len(dataset)
    size = n if windows is None else min(windows, n)
    pick = np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))
    loader = DataLoader(Subset(dataset, pick.tolist()), batch_size=batch_size, collate_fn=collate_scenes)
    set_epoch = getattr(dataset, "set_epoch", None)
    if passes > 1 and set_epoch is None:
        raise ValueError("passes > 1 needs a dataset with set_epoch (a new draw of its transforms per pass)")
    epoch_before = getattr(dataset, "epoch", 0)
    F = model.cfg.num_future
    xs, ys = [], []
    try:
        for p in range(passes):
            if set_epoch is not None:
                set_epoch(p)
            desc = "motion prior: examples" + (f", pass {p + 1}/{passes}" if passes > 1 else "")
            for x, y in _examples_of(model, loader, progress, desc):
                xs.append(x)
                ys.append(y)
    finally:
        if set_epoch is not None:
            set_epoch(epoch_before)
    if not xs:
        return torch.zeros(0, model.prior.net[0].in_features), torch.zeros(0, F, 2)
    return torch.cat(xs), torch.cat(ys)


def _examples_of(model: HumanSceneTransformer, loader: DataLoader, progress: bool, desc: str
                 ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """One pass over ``loader``: per batch, the kept agents' prior inputs and deviations."""
    H, F = model.cfg.num_hist, model.cfg.num_future
    for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress, leave=False):
        motion = model.motion(batch)
        gt = batch.future()[:, :, :F].float()  # [B, A, F, 2]
        if gt.shape[2] < F:
            raise ValueError(f"the windows have {gt.shape[2]} future steps; the model predicts {F}")
        history = batch.history()[:, :, -H:].float()
        keep = torch.isfinite(gt).all(-1).all(-1) & torch.isfinite(history).all(-1).any(-1)  # [B, A]
        direction = model.heading(batch, motion=motion)  # [B, A, 2]
        dev = heading_turn(gt - model.anchor(batch, motion=motion).float(), direction)  # [B, A, F, 2]
        yield model.prior.inputs(history, motion[0], direction, motion[1].float())[keep], dev[keep]


def fit_motion_prior(model: HumanSceneTransformer, dataset: Dataset, windows: int | None = 4000, steps: int = 3000,
                     batch_size: int = 512, lr: float = 1e-3, seed: int = 0, progress: bool = True,
                     passes: int = 1) -> float:
    """Fit ``model.prior`` in place (module docstring); returns the last batch's loss (metres)."""
    if model.prior is None:
        raise ValueError("this model has no motion prior (HSTConfig.motion_prior=False)")
    x, y = prior_examples(model, dataset, windows, seed, progress=progress, passes=passes)
    used = len(dataset) if windows is None else min(windows, len(dataset))
    M = model.cfg.num_modes
    if len(x) < M:
        raise ValueError(f"{len(x)} agents with a whole future in {used} windows: too few "
                         f"to fit a motion prior of {M} modes")
    g = torch.Generator().manual_seed(seed)
    prior = MotionPrior(model.cfg).requires_grad_(True)
    with torch.random.fork_rng():  # the fit's initialisation leaves the caller's random stream alone
        torch.manual_seed(seed)
        for layer in prior.net:
            if isinstance(layer, torch.nn.Linear):
                layer.reset_parameters()
    opt = torch.optim.Adam(prior.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0))))
    flip_x = prior.mirror_sign  # [3H + 5K]: mirroring across the heading flips every y
    flip_y = torch.tensor([1.0, -1.0])
    loss = torch.tensor(math.nan)
    bar = tqdm(range(steps), desc="motion prior: fit", unit="step", disable=not progress, leave=False)
    with torch.enable_grad():
        for _ in bar:
            i = torch.randint(len(x), (min(batch_size, len(x)),), generator=g)
            mirror = (torch.rand(len(i), generator=g) < 0.5)[:, None]
            xb = torch.where(mirror, x[i] * flip_x, x[i])  # [n, 3H + 5K]
            yb = torch.where(mirror[..., None], y[i] * flip_y, y[i])  # [n, F, 2]
            pred = prior.net(xb).view(len(i), M, -1, 2)  # [n, M, F, 2]
            loss = (pred - yb[:, None]).norm(dim=-1).mean(-1).amin(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    model.prior.load_state_dict(prior.state_dict())
    return float(loss.detach())
