"""Mode anchors (``HSTConfig.mode_anchors``): one fixed trajectory per mode, fitted before training.

Each training agent with a whole history and future (as the protocol scores) gives its deviation from
the model's anchor (constant velocity, or its last position), turned into its heading frame: ``[F, 2]``
metres. The k-means centres of those deviations (``scipy.cluster.vq.kmeans2``, k-means++ seeding) become
the modes' anchors, so that at the first step the modes already spread over the ways people turn, speed
up and slow down, and the loss's mode choice sends each agent to the mode nearest its path. The farthest
5% of the deviations (by their largest step) are left out of the fit: the recordings hold a few tracks
that jump by 10 m and more, which k-means++ seeding would otherwise give modes of their own.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.cluster.vq import kmeans2
from torch.utils.data import DataLoader, Dataset, Subset
from tqdm import tqdm

from ..data.dataset import collate_scenes
from ..models.hst import HumanSceneTransformer
from ..models.hst.prior import heading_turn


@torch.no_grad()
def heading_deviations(model: HumanSceneTransformer, dataset: Dataset, windows: int = 4000, seed: int = 0,
                       batch_size: int = 64, progress: bool = True) -> torch.Tensor:
    """``[N, F, 2]``: the deviations from ``model``'s anchor, in each agent's heading frame, of every agent
    whose H history and F future steps are all known, in up to ``windows`` windows of ``dataset`` drawn at
    random."""
    n = len(dataset)
    pick = np.sort(np.random.default_rng(seed).choice(n, size=min(windows, n), replace=False))
    loader = DataLoader(Subset(dataset, pick.tolist()), batch_size=batch_size, collate_fn=collate_scenes)
    F = model.cfg.num_future
    out = []
    for batch in tqdm(loader, desc="mode anchors", unit="batch", disable=not progress, leave=False):
        motion = model.motion(batch)
        gt = batch.future()[:, :, :F].float()  # [B, A, F, 2]
        if gt.shape[2] < F:
            raise ValueError(f"the windows have {gt.shape[2]} future steps; the model predicts {F}")
        seen = torch.isfinite(batch.history()[:, :, -model.cfg.num_hist:]).all(-1).all(-1)  # [B, A]
        whole = torch.isfinite(gt).all(-1).all(-1) & seen  # [B, A] the agents the protocol scores
        dev = gt - model.anchor(batch, motion=motion).float()  # [B, A, F, 2]
        turned = heading_turn(dev, model.heading(batch, motion=motion))  # [B, A, F, 2]
        out.append(turned[whole])  # [n, F, 2]
    return torch.cat(out) if out else torch.zeros(0, F, 2)


def fit_mode_anchors(model: HumanSceneTransformer, dataset: Dataset, windows: int = 4000, seed: int = 0,
                     keep: float = 0.95, progress: bool = True) -> torch.Tensor:
    """Fit ``model.head.mode_anchors`` ``[F, M, 2]`` in place from ``dataset`` (see the module docstring;
    ``keep``: the share of the deviations fitted, the nearest by their largest step) and return it.
    Raises if the windows hold fewer whole futures than the model has modes."""
    if model.head.mode_anchors is None:
        raise ValueError("this model has no mode anchors (HSTConfig.mode_anchors=False)")
    M = model.cfg.num_modes
    dev = heading_deviations(model, dataset, windows, seed, progress=progress)  # [N, F, 2]
    if len(dev) and keep < 1:
        far = dev.norm(dim=-1).amax(-1)  # [N]
        dev = dev[far <= far.quantile(keep)]
    if len(dev) < M:
        raise ValueError(f"{len(dev)} agents with a whole future in {min(windows, len(dataset))} windows: too "
                         f"few for {M} mode anchors")
    data = dev.flatten(1).double().numpy()  # [N, 2F]
    centres, _ = kmeans2(data, M, minit="++", seed=np.random.default_rng(seed))  # [M, 2F]
    anchors = torch.from_numpy(centres).float().view(M, -1, 2).transpose(0, 1)  # [F, M, 2]
    model.head.mode_anchors.copy_(anchors)
    return model.head.mode_anchors
