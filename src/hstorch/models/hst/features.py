"""Input embedding (Figure 3, blue box): one encoder per agent feature, and the feature attention that
merges them into one agent-timestep token with a learned query.

A feature is one small class in the ``FEATURES`` registry: it names the batch field it reads, says where it
is present, and turns it into one or more tokens of width ``hidden - feature_id_dim``.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import HSTConfig
from .layers import Dropout, FeedForward, MultiHeadAttention


def sinusoidal(x: torch.Tensor, freqs: torch.Tensor) -> torch.Tensor:
    """``[..., 2 * len(freqs)]``: sin(f x) || cos(f x) for every frequency."""
    arg = x.unsqueeze(-1) * freqs
    return torch.cat([arg.sin(), arg.cos()], -1)


def weight_dtype(layer: nn.Module) -> torch.dtype:
    """The float type a linear layer takes (float32 for a dynamically quantised one)."""
    w = getattr(layer, "weight", None)
    return w.dtype if isinstance(w, torch.Tensor) else torch.float32


def geometric_frequencies(n: int, high: float, low: float) -> torch.Tensor:
    return torch.tensor([high * (low / high) ** (i / max(n - 1, 1)) for i in range(n)])


class Feature(nn.Module):
    """Base class: ``tokens(values) -> [B, A, T, n_tokens, width]`` and ``present(values) -> [B, A, T]``."""

    n_tokens = 1
    field = ""
    frame = "scene"
    """Features of the positions: 'scene', in the frame the model encodes (the scene's, or the canonical
    one), or 'heading', each agent's own path in its heading frame."""
    differences = 0
    """Features of the positions: backward differences taken along time (1: each step, 2: its change)."""

    def __init__(self, cfg: HSTConfig, width: int) -> None:
        super().__init__()
        self.width = width

    @staticmethod
    def present(values: torch.Tensor) -> torch.Tensor:
        return torch.isfinite(values).all(-1)


FEATURES: dict[str, type[Feature]] = {}


def register_feature(name: str):  # noqa: ANN201
    def deco(cls: type[Feature]) -> type[Feature]:
        FEATURES[name] = cls
        return cls
    return deco


@register_feature("position")
class PositionFeature(Feature):
    """x and y: one token per coordinate, a 2 * pos_frequencies sinusoid each, then a linear map."""

    n_tokens = 2
    field = "positions"

    def __init__(self, cfg: HSTConfig, width: int) -> None:
        super().__init__(cfg, width)
        self.register_buffer("freqs", geometric_frequencies(cfg.pos_frequencies, cfg.pos_max_freq,
                                                            cfg.pos_min_freq), persistent=False)
        self.proj = nn.ModuleList([nn.Linear(2 * cfg.pos_frequencies, width) for _ in range(2)])

    def forward(self, values: torch.Tensor) -> torch.Tensor:  # [B, A, T, 2]
        # float32 sinusoids whatever the weights' type: metres times 4 rad/m need the precision
        emb = sinusoidal(values.float(), self.freqs.float()).to(weight_dtype(self.proj[0]))  # [B, A, T, 2, 2F]
        return torch.stack([self.proj[i](emb[..., i, :]) for i in range(2)], -2)  # [B, A, T, 2, w]


class PlaneVectorFeature(Feature):
    """A 2-D vector the model derives from the positions: both coordinates as 32-frequency sinusoids
    (``high`` rad/m down to ``low``), then one linear map; one token."""

    field = "positions"
    high, low = 16.0, 0.25

    def __init__(self, cfg: HSTConfig, width: int) -> None:
        super().__init__(cfg, width)
        self.register_buffer("freqs", geometric_frequencies(32, self.high, self.low), persistent=False)
        self.proj = nn.Linear(4 * 32, width)

    def forward(self, values: torch.Tensor) -> torch.Tensor:  # [B, A, T, 2]
        emb = sinusoidal(values.float(), self.freqs.float()).flatten(-2)  # [B, A, T, 128]
        return self.proj(emb.to(weight_dtype(self.proj))).unsqueeze(-2)  # [B, A, T, 1, w]


@register_feature("velocity")
class VelocityFeature(PlaneVectorFeature):
    """Each step's displacement from the step before (metres per step; absent where either step is), in
    the encoded frame: 16 rad/m down to 1/4. Not in the authors' configs, where the network has to
    difference the position tokens itself."""

    differences = 1


@register_feature("acceleration")
class AccelerationFeature(PlaneVectorFeature):
    """Each step's change from the step before (metres per step per step; absent unless three steps in a
    row are observed), in the encoded frame: 32 rad/m down to 1/2, for changes of centimetres. Ours, not
    the authors'."""

    differences = 2
    high, low = 32.0, 0.5


@register_feature("track")
class TrackFeature(PlaneVectorFeature):
    """Each observed position relative to the agent's last observed one, in the agent's heading frame (x
    along its last observed step): the agent's own path, the same whatever its place and direction in the
    scene. 8 rad/m down to 1/16 (a history spans up to about 15 m). Ours, not the authors'."""

    frame = "heading"
    high, low = 8.0, 1.0 / 16


@register_feature("track_velocity")
class TrackVelocityFeature(PlaneVectorFeature):
    """Each step's displacement from the step before in the agent's heading frame (absent where either step
    is): speed and turning, the same for every direction of travel. Ours, not the authors'."""

    frame, differences = "heading", 1


@register_feature("keypoints")
class KeypointFeature(Feature):
    """The 33 x 3 keypoints, flattened: Dense + ReLU, one token."""

    field = "keypoints"

    def __init__(self, cfg: HSTConfig, width: int) -> None:
        super().__init__(cfg, width)
        self.proj = nn.Sequential(nn.Linear(99, width), nn.ReLU())

    @staticmethod
    def present(values: torch.Tensor) -> torch.Tensor:  # [B, A, T, 33, 3]
        return torch.isfinite(values).flatten(-2).all(-1)

    def forward(self, values: torch.Tensor) -> torch.Tensor:
        return self.proj(values.flatten(-2)).unsqueeze(-2)  # [B, A, T, 1, w]


@register_feature("head_yaw")
class HeadYawFeature(Feature):
    """Head orientation: (sin, cos) of the yaw, Dense + ReLU, one token."""

    field = "head_yaw"

    def __init__(self, cfg: HSTConfig, width: int) -> None:
        super().__init__(cfg, width)
        self.proj = nn.Sequential(nn.Linear(2, width), nn.ReLU())

    def forward(self, values: torch.Tensor) -> torch.Tensor:  # [B, A, T, 1]
        return self.proj(torch.cat([values.sin(), values.cos()], -1)).unsqueeze(-2)


class TimeFeature(nn.Module):
    """The step index, sinusoidally embedded, then linear: one token, always present."""

    def __init__(self, cfg: HSTConfig, width: int) -> None:
        super().__init__()
        self.register_buffer("freqs", geometric_frequencies(16, 1.0, 1.0 / 64), persistent=False)
        self.proj = nn.Linear(32, width)

    def forward(self, num_steps: int) -> torch.Tensor:
        t = torch.arange(num_steps, dtype=torch.float32, device=self.freqs.device)
        return self.proj(sinusoidal(t, self.freqs.float()).to(weight_dtype(self.proj)))  # [T, w]


class FeatureEncoder(nn.Module):
    """All feature tokens of every agent-timestep with their one-hot feature id, and where they are present."""

    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.id_dim = cfg.feature_id_dim
        width = cfg.hidden - cfg.feature_id_dim
        self.features = nn.ModuleDict({name: FEATURES[name](cfg, width) for name in cfg.features})
        self.time = TimeFeature(cfg, width)

    def forward(self, inputs: dict[str, torch.Tensor], present: dict[str, torch.Tensor], num_steps: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """inputs: zero-filled features ``[B, A, T, ...]``; present: ``[B, A, T]`` per feature.

        Returns tokens ``[B, A, T, K, hidden]`` and their presence ``[B, A, T, K]``.
        """
        toks, masks = [], []
        for name, enc in self.features.items():
            t = enc(inputs[name])  # [B, A, T, n, w]
            toks.append(t)
            masks.append(present[name].unsqueeze(-1).expand(*t.shape[:-1]))
        B, A, T = toks[0].shape[:3]
        toks.append(self.time(num_steps).expand(B, A, T, -1).unsqueeze(-2))  # [B, A, T, 1, w]
        masks.append(torch.ones(B, A, T, 1, dtype=torch.bool, device=toks[0].device))
        tokens = torch.cat(toks, -2)  # [B, A, T, K, w]
        ids = torch.eye(self.id_dim, dtype=tokens.dtype, device=tokens.device)[: tokens.shape[-2]]  # [K, 8]
        tokens = torch.cat([tokens, ids.expand(B, A, T, -1, -1)], -1)  # [B, A, T, K, hidden]
        return tokens, torch.cat(masks, -1)


class FeatureAttention(nn.Module):
    """A learned query attends over the feature tokens of each agent-timestep (masked by presence);
    then ``LN(y + dropout(FF(y)))``."""

    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.empty(1, 1, cfg.hidden).uniform_(-1, 1))
        self.attn = MultiHeadAttention(cfg.hidden, cfg.heads, cfg.feature_head_dim or cfg.hidden, cfg.attn_dropout)
        self.ff = FeedForward(cfg.hidden, cfg.ff)
        self.drop = Dropout(cfg.dropout)
        self.norm = nn.LayerNorm(cfg.hidden)

    def forward(self, tokens: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        B, A, T, K, h = tokens.shape
        kv = tokens.reshape(B * A * T, K, h)
        y = self.attn.learned_query(self.query.view(1, h), kv, present.reshape(B * A * T, 1, K))  # [BAT, 1, h]
        y = self.norm(y + self.drop(self.ff(y)))
        return y.view(B, A, T, h)


__all__ = ["FEATURES", "Feature", "FeatureAttention", "FeatureEncoder", "register_feature",
           "sinusoidal"]
