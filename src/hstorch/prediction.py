"""The one output every forecaster returns: a Gaussian mixture per agent and future step.

The mixture weights are shared by the whole scene (one set of ``M`` logits per scene), so mode ``m`` is
one consistent future for all agents at once, as in HST.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

from ._summary import shapes_repr


@dataclass
class Prediction:
    """Means ``[B, A, F, M, 2]``, Cholesky factors ``[B, A, F, M, 2, 2]`` (lower triangular) and
    scene-level mixture logits ``[B, M]``, for the F future steps of a batch, in the batch's frame."""

    means: torch.Tensor  # [B, A, F, M, 2]
    scale_tril: torch.Tensor  # [B, A, F, M, 2, 2]
    logits: torch.Tensor  # [B, M]

    def __post_init__(self) -> None:
        B, A, F, M, two = self.means.shape
        if two != 2 or self.scale_tril.shape != (B, A, F, M, 2, 2) or self.logits.shape != (B, M):
            raise ValueError(f"inconsistent prediction shapes: means {tuple(self.means.shape)}, "
                             f"scale_tril {tuple(self.scale_tril.shape)}, logits {tuple(self.logits.shape)}")

    @property
    def num_modes(self) -> int:
        return self.means.shape[3]

    def __repr__(self) -> str:
        return shapes_repr(self)

    @property
    def probs(self) -> torch.Tensor:
        return self.logits.softmax(-1)  # [B, M]

    @property
    def covariance(self) -> torch.Tensor:
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)  # [B, A, F, M, 2, 2]

    def distribution(self) -> MixtureSameFamily:
        """The per-(agent, step) mixture as torch.distributions; batch shape ``[B, A, F]``, event 2."""
        B, A, F, M, _ = self.means.shape
        mix = Categorical(logits=self.logits[:, None, None, :].expand(B, A, F, M))
        return MixtureSameFamily(mix, MultivariateNormal(self.means, scale_tril=self.scale_tril))

    def most_likely_mode(self) -> torch.Tensor:
        """[B] index of the mode with the largest weight (the first one on ties)."""
        return self.logits.argmax(-1)

    def most_likely(self) -> torch.Tensor:
        """[B, A, F, 2] means of the most likely mode."""
        B, A, F, M, _ = self.means.shape
        idx = self.most_likely_mode()[:, None, None, None, None].expand(B, A, F, 1, 2)
        return self.means.gather(3, idx).squeeze(3)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """[n, B, A, F, 2] joint samples: one mode per scene and sample, then Gaussian noise."""
        B, A, F, M, _ = self.means.shape
        modes = torch.multinomial(self.probs, n, replacement=True, generator=generator).T  # [n, B]
        idx = modes[:, :, None, None, None, None].expand(n, B, A, F, 1, 2)
        mean = self.means.unsqueeze(0).expand(n, -1, -1, -1, -1, -1).gather(4, idx).squeeze(4)
        idx_l = modes[:, :, None, None, None, None, None].expand(n, B, A, F, 1, 2, 2)
        tril = self.scale_tril.unsqueeze(0).expand(n, -1, -1, -1, -1, -1, -1).gather(4, idx_l).squeeze(4)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + (tril @ eps.unsqueeze(-1)).squeeze(-1)

    def transformed(self, rotation: torch.Tensor, translation: torch.Tensor) -> Prediction:
        """The prediction in another frame: ``x' = R x + t`` with ``R`` ``[2, 2]`` or ``[B, 2, 2]`` and
        ``t`` ``[2]`` or ``[B, 2]``; covariances turn with ``R``."""
        R = rotation.to(self.means).expand(self.means.shape[0], 2, 2)[:, None, None, None]  # [B,1,1,1,2,2]
        t = translation.to(self.means).expand(self.means.shape[0], 2)[:, None, None, None]  # [B,1,1,1,2]
        means = (R @ self.means.unsqueeze(-1)).squeeze(-1) + t
        # R L is a square root of R Sigma R^T but not triangular; re-factorise
        cov = R @ self.covariance @ R.transpose(-1, -2)
        return Prediction(means, torch.linalg.cholesky(cov), self.logits)
