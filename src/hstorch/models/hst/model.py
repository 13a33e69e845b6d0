"""The Human Scene Transformer (Salzmann et al., RA-L 2023, Figure 3).

    features -> feature attention -> agent self-alignment -> [FSA | scene XA | MI | mode SA]* -> head

Shapes: B scenes, A agents, T = H + F steps, K feature tokens, M modes, h hidden width, P scene tokens.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from ...data.dataset import SceneBatch
from ...pose.skeleton import HIPS, SHOULDERS
from ...prediction import Prediction
from ..baselines import velocity_state
from ..registry import register_model
from .alignment import AgentSelfAlignment
from .attention import DistanceBias, FactorizedSelfAttention, FullSelfAttention, ModeSelfAttention
from .config import HSTConfig, load_config
from .features import FeatureAttention, FeatureEncoder
from .head import PredictionHead, rotate_gaussians
from .layers import BakedLinear, MultiHeadAttention
from .multimodality import MultimodalityInduction
from .prior import MotionPrior
from .scene import GridEncoder, PointCloudEncoder, SceneCrossAttention


class HumanSceneTransformer(nn.Module):
    def __init__(self, cfg: HSTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_modes = cfg.num_modes
        # seconds per step of the data the weights were trained on (set by load_model from the file; None for
        # a fresh model): forward() refuses a batch of other steps, which would be predicted wrong in silence
        self.dt: float | None = None
        self.encoder = FeatureEncoder(cfg)
        self.feature_attention = FeatureAttention(cfg)
        self.self_alignment = AgentSelfAlignment(cfg) if cfg.self_alignment else None
        self.scene_encoder = {"points": PointCloudEncoder, "grid": GridEncoder}[cfg.scene_encoder](cfg) \
            if cfg.scene_encoder else None
        fsa = FullSelfAttention if cfg.attention == "full" else FactorizedSelfAttention
        blocks = {"fsa": fsa, "scene": SceneCrossAttention, "mi": MultimodalityInduction, "mode": ModeSelfAttention}
        self.kinds = list(cfg.layers)
        # the last layer that needs every step's tokens; after it only the future steps go on
        self.last_global = self.kinds.index("mi") if cfg.future_only_modes else \
            max(i for i, k in enumerate(self.kinds) if k in ("fsa", "mi"))
        self.stack = nn.ModuleList([blocks[k](cfg) for k in self.kinds])
        self.distance_bias = DistanceBias(cfg) if cfg.distance_bias else None
        # pre-LN stacks leave the residual stream unnormalised: one LayerNorm before the head
        self.final_norm = nn.LayerNorm(cfg.hidden) if cfg.norm_first else None
        self.head = PredictionHead(cfg)
        self.prior = MotionPrior(cfg) if cfg.motion_prior else None  # each agent's own fan of modes

    # ------------------------------------------------------------------------------------------------
    def forward(self, batch: SceneBatch) -> Prediction:
        """A prediction of the ``cfg.num_future`` steps after the batch's history, in the batch's frame."""
        if self.dt is not None and not math.isclose(batch.dt, self.dt, rel_tol=1e-6):
            raise ValueError(f"the batch's steps are {batch.dt:.6g} s; this model was trained on steps of "
                             f"{self.dt:.6g} s, and its predictions at other steps would be wrong: resample the "
                             f"recordings first (hstorch.data.resample.to_grid(recording, {self.dt:.6g})), or "
                             "set model.dt = None to run it anyway")
        motion = self.motion(batch)  # last observed position, velocity, steps ahead: [B, A, 2] x2, [B, A, F]
        inputs, present, observed, agent_mask, origin, turn = self.prepare(batch, motion)
        T = self.cfg.num_steps

        # input embedding and feature attention
        tokens, token_mask = self.encoder(inputs, present, T)  # [B, A, T, K, h], [B, A, T, K]
        x = self.feature_attention(tokens, token_mask)  # [B, A, T, h]

        # agent self-alignment: future tokens learn whose they are
        if self.self_alignment is not None:
            x = self.self_alignment(x, observed)  # [B, A, T, h]

        # the attention stack; one mode until multimodality induction. After the last layer that needs
        # every step's tokens (an FSA, or MI; MI itself with cfg.future_only_modes), only the future
        # tokens go on.
        x = x.unsqueeze(3)  # [B, A, T, 1, h]
        H = self.cfg.num_hist
        scene = self.encode_scene(batch, origin[:, 0]) if self.scene_encoder is not None else None
        logits, masks = None, {}  # attention masks, built once per shape for this pass
        # who is near whom, for the self-attention before multimodality induction (cfg.distance_bias)
        near = self.distance_bias(motion[0]) if self.distance_bias is not None else None  # [B, heads, A, A]
        for i, (kind, block) in enumerate(zip(self.kinds, self.stack, strict=True)):
            if kind == "mi":
                x, logits = block(x, agent_mask)  # [B, A, T, M, h], [B, M]
                if i == self.last_global:
                    x = x[:, :, H:]  # [B, A, F, M, h]
            elif kind == "scene":
                x = block(x, *scene)  # [B, A, T|F, M, h]
            elif kind == "fsa":
                extra = {"bias": near} if near is not None and logits is None else {}  # before MI only
                x = block(x, agent_mask, H if i == self.last_global else 0, masks, **extra)  # [B, A, T|F, M, h]
            else:
                x = block(x, agent_mask)  # [B, A, T|F, M, h]

        # prediction head on the future steps
        if x.shape[2] == self.cfg.num_steps:
            x = x[:, :, H:]
        if self.final_norm is not None:
            x = self.final_norm(x)
        mean, tril = self.head(x)  # [B, A, F, M, 2], [B, A, F, M, 2, 2]
        if self.cfg.head_frame == "heading":  # out of each agent's heading frame
            direction = self.heading(batch, motion=motion)  # [B, A, 2]
            if self.prior is not None:  # each mode's trajectory from the agent's history (and neighbours)
                mean = mean + self.prior(self.own_history(batch), motion[0], direction, motion[1])  # [B, A, F, M, 2]
            mean, tril = rotate_gaussians(mean, tril, direction)
        elif turn is not None:  # out of the canonical frame the inputs were turned into
            mean, tril = rotate_gaussians(mean, tril, turn)
        if self.cfg.mode_spread != 1:  # the deviations from the anchor, as calibrated on validation
            mean = mean * self.cfg.mode_spread
        if self.cfg.cov_scale != 1:  # every mode's covariance, as calibrated on validation
            tril = tril * cov_factor(self.cfg, tril)
        mean = mean + self.anchor(batch, origin, motion).float()[:, :, :, None]  # back to the caller's frame
        return Prediction(mean, tril, logits.float())

    # ------------------------------------------------------------------------------------------------
    def prepare(self, batch: SceneBatch, motion: tuple[torch.Tensor, ...] | None = None):  # noqa: ANN201
        """Inputs zero-filled where missing or hidden, presence masks and the scene origin (``motion``:
        :meth:`motion`'s result, computed here when not given).

        Returns inputs and present (dicts by feature, ``[B, A, T, ...]`` / ``[B, A, T]``), observed
        ``[B, A, T]`` (any feature seen), agent_mask ``[B, A]`` (a position seen in the history),
        origin ``[B, A, 2]`` (the frame each agent is encoded in: the mean of the agents' last observed
        positions, or with ``interaction=False`` the agent's own), and with ``input_frame='canonical'`` turn
        ``[B, A, 2]``, the direction (cos, sin) of that frame's x axis (else None).
        """
        cfg = self.cfg
        H, T = cfg.num_hist, cfg.num_steps
        dtype = self.dtype
        raw = {"positions": batch.positions, "keypoints": batch.keypoints, "head_yaw": batch.head_yaw}

        def history(t: torch.Tensor) -> torch.Tensor:
            """The last H history steps, left-padded with NaN to H, then NaN for the F future steps."""
            h = t[:, :, max(batch.num_hist - H, 0):batch.num_hist]
            pad_front = H - h.shape[2]
            shape = (*h.shape[:2], T - h.shape[2], *h.shape[3:])
            nan = torch.full(shape, float("nan"), dtype=h.dtype, device=h.device)
            return torch.cat([nan[:, :, :pad_front], h, nan[:, :, pad_front:]], 2)

        pos = history(batch.positions)  # [B, A, T, 2]
        agent_mask = torch.isfinite(pos).all(-1).any(-1)  # [B, A]
        if motion is None:
            motion = self.motion(batch)
        last = torch.nan_to_num(motion[0])  # [B, A, 2] the last observed positions
        if cfg.interaction:  # one scene frame: the mean of the agents' last observed positions
            w = agent_mask.to(last.dtype)[..., None]
            origin = ((last * w).sum(1) / w.sum(1).clamp(min=1))[:, None].expand_as(last)  # [B, A, 2]
        else:  # every agent alone, in its own frame
            origin = last
        turn = None
        if cfg.input_frame == "canonical":  # x along the summed last velocities (each agent's own, alone)
            vel = self.heading(batch, unit=False, motion=motion)  # [B, A, 2]
            if cfg.interaction:
                vel = (vel * agent_mask[..., None]).sum(1, keepdim=True).expand_as(vel)
            turn = unit_or_east(vel)  # [B, A, 2]

        feats = self.encoder.features
        own_heading = self.heading(batch, motion=motion) if any(f.frame == "heading" for f in feats.values()) \
            else None  # [B, A, 2]
        def into_frame(v: torch.Tensor, x_axis: torch.Tensor) -> torch.Tensor:
            """[B, A, T, 2] turned by minus the angle of ``x_axis`` ([B, A, 2], unit): [x, y] R."""
            c, sn = x_axis[:, :, None, :1], x_axis[:, :, None, 1:]
            return torch.cat([c * v[..., :1] + sn * v[..., 1:], c * v[..., 1:] - sn * v[..., :1]], -1)

        inputs, present = {}, {}
        for name, enc in feats.items():
            value = raw[enc.field]
            if value is None:  # the batch lacks this feature: missing everywhere
                shape = {"keypoints": (33, 3), "head_yaw": (1,)}[name]
                value = torch.full((*pos.shape[:2], batch.positions.shape[2], *shape), float("nan"),
                                   device=pos.device)
            v = history(value)
            if enc.field == "positions":
                if enc.frame == "heading":  # the agent's own path, in its heading frame
                    v = into_frame(v - last[:, :, None], own_heading)
                else:
                    v = v - origin[:, :, None]
                    if turn is not None:
                        v = into_frame(v, turn)
                for _ in range(enc.differences):  # the step from the step before: NaN at the first
                    v = torch.cat([torch.full_like(v[:, :, :1], float("nan")), v[:, :, 1:] - v[:, :, :-1]], 2)
            p = enc.present(v)  # [B, A, T]
            v = torch.where(p.view(*p.shape, *([1] * (v.dim() - 3))), v, torch.zeros_like(v))
            inputs[name] = v if enc.field == "positions" else v.to(dtype)  # positions: float32 into the sinusoids
            present[name] = p
        observed = torch.stack(list(present.values()), 0).any(0)  # [B, A, T]
        return inputs, present, observed, agent_mask, origin, turn

    def motion(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each agent's constant-velocity state over the model's history: last observed position
        ``[B, A, 2]`` (NaN where never observed), velocity per step ``[B, A, 2]`` and steps ahead of that
        position for each future step ``[B, A, F]`` (``velocity_state``). One forward computes it once for
        the anchor, the heading frame and the canonical input frame."""
        return velocity_state(self.own_history(batch), self.cfg.num_future)

    def own_history(self, batch: SceneBatch) -> torch.Tensor:
        """``[B, A, H, 2]`` the last ``cfg.num_hist`` observed positions of the batch, a shorter history
        left-padded with NaN (missing) to H."""
        h = batch.history()[:, :, -self.cfg.num_hist:]  # [B, A, <=H, 2]
        short = self.cfg.num_hist - h.shape[2]
        if short:
            h = torch.cat([torch.full((*h.shape[:2], short, 2), float("nan"), dtype=h.dtype, device=h.device), h], 2)
        return h

    def anchor(self, batch: SceneBatch, origin: torch.Tensor | None = None,
               motion: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """[B, A, F, 2] what the head's means are added to (``cfg.anchor``), in the caller's frame
        (``origin``: :meth:`prepare`'s, computed here when needed and not given; ``motion``: :meth:`motion`'s
        result, computed here when not given)."""
        F = self.cfg.num_future
        if self.cfg.anchor == "velocity":
            p_last, vel, ahead = motion if motion is not None else self.motion(batch)
            out = p_last[:, :, None] + vel[:, :, None] * ahead[..., None]
        elif self.cfg.anchor == "last":
            p_last = motion[0] if motion is not None else self.motion(batch)[0]
            out = p_last[:, :, None].expand(-1, -1, F, -1)
        else:
            if origin is None:
                origin = self.prepare(batch, motion)[4]
            return origin[:, :, None].expand(-1, -1, F, -1)
        return torch.nan_to_num(out)

    def heading(self, batch: SceneBatch, unit: bool = True,
                motion: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """[B, A, 2] each agent's direction of travel (cos, sin): its last observed velocity, normalised;
        where that is under 1e-4 m per step or unknown, the pose cue of ``cfg.heading_fallback`` seen last in
        the history, else (1, 0). ``unit=False``: the velocity itself (0 where unknown). ``motion``:
        :meth:`motion`'s result, computed here when not given."""
        vel = (motion if motion is not None else self.motion(batch))[1].float()  # [B, A, 2]
        vel = torch.nan_to_num(vel)
        if not unit:
            return vel
        direction = unit_or_east(vel)  # [B, A, 2]
        if self.cfg.heading_fallback != "none":
            start, stop = max(batch.num_hist - self.cfg.num_hist, 0), batch.num_hist  # the model's history only
            kp = batch.keypoints[:, :, start:stop] if batch.keypoints is not None else None
            yaw = batch.head_yaw[:, :, start:stop] if batch.head_yaw is not None else None
            cue, seen = pose_heading(kp, yaw, self.cfg.heading_fallback, vel)  # [B, A, 2], [B, A]
            still = torch.linalg.vector_norm(vel, dim=-1) <= 1e-4  # [B, A] the velocity tells no direction
            direction = torch.where((still & seen)[..., None], cue, direction)
        return direction

    def encode_scene(self, batch: SceneBatch, origin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dtype = self.dtype
        if isinstance(self.scene_encoder, PointCloudEncoder):
            if batch.scene_points is None:
                raise ValueError("this model needs scene_points [B, P, 2] in the batch")
            tokens, mask = self.scene_encoder(batch.scene_points, origin)
        else:
            if batch.grid is None or batch.grid_origin is None:
                raise ValueError("this model needs grid [B, C, H, W] and grid_origin [B, 2] in the batch")
            tokens, mask = self.scene_encoder(batch.grid.to(dtype), batch.grid_origin, batch.grid_resolution, origin)
        return tokens.to(dtype), mask

    # ------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def forecast(self, batch: SceneBatch) -> Prediction:
        """The Forecaster interface: eval mode, no gradients, ``batch.num_future`` steps (all of the
        model's steps when the batch holds history only). A model in training mode is switched to eval
        mode for the call and back; a model in eval mode runs as it is (so a block the caller put back in
        training mode, e.g. dropout for Monte Carlo samples, stays so)."""
        if self.training:  # switched only then: walking the modules costs about 0.4 ms per call
            modes = [m.training for m in self.modules()]
            self.eval()
            try:
                pred = self(batch)
            finally:
                for m, mode in zip(self.modules(), modes, strict=True):
                    m.training = mode  # each module's own mode back
        else:
            pred = self(batch)
        F = batch.num_future or self.cfg.num_future
        if F > self.cfg.num_future:
            raise ValueError(f"the batch asks for {F} future steps; this model predicts {self.cfg.num_future}")
        return Prediction(pred.means[:, :, :F], pred.scale_tril[:, :, :F], pred.logits)

    def baked(self) -> HumanSceneTransformer:
        """An inference-only copy with every weight that inference derives from the parameters computed
        once: linear layers stored transposed (:class:`~.layers.BakedLinear`), the attention projections
        stacked or folded (:meth:`~.layers.MultiHeadAttention.bake`). The same function as the model's
        eval mode; an export of it holds those weights as constants instead of rebuilding them per call.
        It has no parameters (buffers only), so it cannot be trained. Bake after ``to_bfloat16``."""
        m = copy.deepcopy(self).eval()
        for mod in list(m.modules()):
            for name, child in list(mod.named_children()):
                if type(child) is nn.Linear:
                    setattr(mod, name, BakedLinear.from_linear(child))
        queries = {id(m.feature_attention.attn): m.feature_attention.query.view(1, -1)}  # learned queries
        queries.update({id(b.logit_attn): b.modes for b in m.stack if isinstance(b, MultimodalityInduction)})
        for mod in m.modules():
            if isinstance(mod, MultiHeadAttention):
                mod.bake(queries.get(id(mod)))
        for name, p in list(m.named_parameters()):  # the rest (queries, LayerNorms, ...) as buffers
            owner, _, attr = name.rpartition(".")
            mod = m.get_submodule(owner)
            delattr(mod, attr)
            mod.register_buffer(attr, p.detach())
        return m

    def to_bfloat16(self) -> HumanSceneTransformer:
        """For inference on CPUs with bf16 matrix units: every weight in bfloat16 except the prediction
        head's and the motion prior's, so positions, sinusoid frequencies, the mode anchors and the predicted
        metres stay float32. In place; returns the model. (Not for training: the optimiser would update bf16
        weights.)"""
        keep = {n: b for n, b in self.named_buffers() if n.split(".")[-1] in ("freqs", "mode_anchors")}
        self.bfloat16()
        self.head.float()
        if self.prior is not None:
            self.prior.float()
        for name, buf in keep.items():  # the float32 originals, not bf16 roundings
            owner, _, attr = name.rpartition(".")
            setattr(self.get_submodule(owner), attr, buf)
        return self

    @property
    def dtype(self) -> torch.dtype:
        """The float type the model computes in (its LayerNorm weights': also right after int8 dynamic
        quantisation of the linear layers)."""
        return self.feature_attention.norm.weight.dtype

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def cov_factor(cfg: HSTConfig, tril: torch.Tensor) -> float | torch.Tensor:
    """What ``cfg.cov_scale`` multiplies the Cholesky factors ``tril`` ``[B, A, F, M, 2, 2]`` by: the number,
    or one per future step as ``[F, 1, 1, 1]``."""
    if not isinstance(cfg.cov_scale, tuple):
        return cfg.cov_scale
    return tril.new_tensor(cfg.cov_scale).view(-1, 1, 1, 1)


def pose_heading(keypoints: torch.Tensor | None, head_yaw: torch.Tensor | None, cue: str,
                 like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The direction (cos, sin) ``[B, A, 2]`` a pose cue gives at the last step it was seen in ``keypoints``
    ``[B, A, H, 33, 3]`` / ``head_yaw`` ``[B, A, H, 1]`` (either may be None: never seen), and where it was
    seen ``[B, A]`` (float32, on the device of ``like`` ``[B, A, 2]``). ``cue``: 'body' (the facing of the
    shoulders and hips: the ground-plane normal of their left-to-right lines, summed), 'head_yaw', or 'pose'
    (body, else head yaw). A keypoint set counts as seen only where all of it is, as for the keypoints
    feature."""
    dirs: list[tuple[torch.Tensor, torch.Tensor]] = []  # per cue in order of preference: [B, A, H, 2], [B, A, H]
    if cue in ("body", "pose") and keypoints is not None:
        whole = torch.isfinite(keypoints).flatten(-2).all(-1)  # [B, A, H]
        kp = torch.nan_to_num(keypoints[..., :2].float())  # [B, A, H, 33, 2]
        across = (kp[..., SHOULDERS[0], :] - kp[..., SHOULDERS[1], :]
                  + kp[..., HIPS[0], :] - kp[..., HIPS[1], :])  # [B, A, H, 2] left minus right
        facing = torch.stack([across[..., 1], -across[..., 0]], -1)  # turned -90 degrees: forward
        norm = torch.linalg.vector_norm(facing, dim=-1, keepdim=True)  # [B, A, H, 1]
        dirs.append((facing / norm.clamp(min=1e-4), whole & (norm[..., 0] > 1e-4)))
    if cue in ("head_yaw", "pose") and head_yaw is not None:
        yaw = head_yaw.float()  # [B, A, H, 1]
        seen = torch.isfinite(yaw[..., 0])  # [B, A, H]
        yaw = torch.nan_to_num(yaw)
        dirs.append((torch.cat([yaw.cos(), yaw.sin()], -1), seen))
    out = torch.zeros_like(like, dtype=torch.float32)  # [B, A, 2]
    found = torch.zeros(like.shape[:2], dtype=torch.bool, device=like.device)  # [B, A]
    for d, seen in reversed(dirs):  # the preferred cue last, so it wins where seen
        H = seen.shape[2]
        t = torch.arange(H, device=seen.device).expand_as(seen)
        last = torch.where(seen, t, -1).max(-1).values  # [B, A] the last step it was seen, -1 never
        at = d.gather(2, last.clamp(min=0)[..., None, None].expand(*last.shape, 1, 2)).squeeze(2)  # [B, A, 2]
        out = torch.where((last >= 0)[..., None], at, out)
        found = found | (last >= 0)
    return out, found


def unit_or_east(v: torch.Tensor) -> torch.Tensor:
    """``v`` ``[..., 2]`` scaled to unit length; (1, 0) where it is shorter than 1e-4."""
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    east = torch.cat([torch.ones_like(norm), torch.zeros_like(norm)], -1)
    return torch.where(norm > 1e-4, v / norm.clamp(min=1e-4), east)


@register_model("hst")
def create_hst(config: str | HSTConfig = "eth_ucy", pretrained: str | None = None,
               **overrides: object) -> HumanSceneTransformer:
    """An HST from a preset or config file, or with ``pretrained=NAME`` the shipped weights of that name."""
    if pretrained:
        from .pretrained import load_pretrained

        return load_pretrained(pretrained)
    cfg = config if isinstance(config, HSTConfig) else load_config(config, **overrides)
    return HumanSceneTransformer(cfg)
