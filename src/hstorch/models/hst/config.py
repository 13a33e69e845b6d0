"""HST configuration: one documented dataclass, presets matching the authors' configs, and validation."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..._summary import did_you_mean

LAYER_KINDS = ("fsa", "scene", "mi", "mode")


@dataclass(frozen=True)
class HSTConfig:
    """Every field of the Human Scene Transformer (defaults: the authors' JRDB config)."""

    hidden: int = 128
    """Token width h of every agent-timestep token."""
    ff: int = 128
    """Hidden width of the feed-forward blocks."""
    heads: int = 4
    """Attention heads of every attention layer."""
    head_dim: int | None = None
    """Width of one attention head in the attention stack; None: hidden // heads."""
    feature_head_dim: int | None = None
    """Width of one head in the feature attention; None: hidden (the authors' key_dim = hidden)."""
    num_modes: int = 6
    """Modes M of the scene-level mixture."""
    dropout: float = 0.1
    """Dropout on the attention and feed-forward outputs."""
    attention_dropout: float | None = None
    """Dropout on the attention weights; None: the same as ``dropout`` (the authors). On a CPU it costs
    about 10x the attention time (benchmarks/train_speed.py)."""
    num_hist: int = 7
    """Observed steps H (the current one included); shorter histories are padded with 'missing'."""
    num_future: int = 12
    """Predicted steps F."""
    features: tuple[str, ...] = ("position", "keypoints")
    """Agent features from the feature registry (position, keypoints, head_yaw; computed from the positions:
    velocity, each step's displacement; acceleration, each step's change; track and track_velocity, the
    agent's positions relative to its last observed one and its steps, in its heading frame). Time is
    always added."""
    layers: tuple[str, ...] = ("fsa", "fsa", "mi", "fsa", "mode", "fsa", "mode")
    """The attention stack: fsa (full self-attention over agents x time), scene (cross-attention to the
    scene tokens), mi (multimodality induction, exactly once), mode (self-attention across modes)."""
    future_only_modes: bool = False
    """False (the authors): after multimodality induction every step's tokens go on through the stack,
    the history's as keys. True: only the future steps' tokens do (queries and keys), so the per-mode
    layers run on F instead of H + F steps; the history reaches them through the layers before
    multimodality induction. Cheaper by about (H + F) / F in the layers after it; not the paper's model."""
    norm_first: bool = False
    """False (the authors): post-LN layers in the attention stack, ``x = LN(x + f(x))``. True: pre-LN,
    ``x = x + f(LN(x))``, with one more LayerNorm before the prediction head, so the residual path from the
    feature attention to the head carries no normalisation (on ETH/UCY no better: docs/results.md). The stack's
    self-attention layers only (feature attention, self-alignment, multimodality induction and the scene
    cross-attention stay post-LN). Not the paper's model."""
    distance_bias: bool = False
    """False (the authors). True: the full self-attention layers before multimodality induction add to
    every score between two agents' tokens a learned function of the distance between the two agents' last
    observed positions (a few exponential decays, one weight each per head, zero at the start), so who is
    near whom is given, not inferred from the tokens. Needs ``attention='full'``. Not the paper's model."""
    attention: str = "full"
    """'full': each fsa layer attends over agents x time; 'factorized': each fsa layer becomes a time-axis
    then an agent-axis layer, as in Scene Transformer."""
    self_alignment: bool = True
    """Agent self-alignment after the feature attention (off for the Scene Transformer ablation)."""
    interaction: bool = True
    """False: every agent attends only to itself (the paper's no-interaction ablation)."""
    scene_encoder: str | None = None
    """None, 'points' (a point cloud, sinusoidally embedded) or 'grid' (an occupancy grid, conv encoder)."""
    scene_radius: float = 0.0
    """0: every static scene point. Metres: only the recording's static scene points (a map's) within this
    distance of the box around the agents' observed positions reach the model (``WindowSpec.scene_radius``;
    the Predictor's default ``scene_radius``), so that a building's map costs what a room's does."""
    scene_memory: float = 0.0
    """0: off. A cell size (m): the scene points are a memory of where people were seen before each window
    (``WindowSpec.memory_cell``; the datasets of training and evaluation are cut with it), for
    scene_encoder='points'."""
    scene_memory_points: int = 256
    """How many memory cells, the nearest to the scene's centre, each window gets."""
    scene_memory_flow: float = 0.0
    """0: off. With a scene memory, a look-ahead (s) that makes it a flow field
    (``WindowSpec.memory_flow``): ``scene_memory_points`` (cell, heading quadrant) units, each with the mean
    velocity of the people seen walking out of that cell that way; the point-cloud encoder adds an embedding
    of each unit's velocity to its cell's."""
    feature_id_dim: int = 8
    """Width of the one-hot feature id appended to every feature token."""
    pos_frequencies: int = 64
    """Sinusoid frequencies per position coordinate (geometric from pos_max_freq down to pos_min_freq)."""
    pos_max_freq: float = 4.0
    pos_min_freq: float = 1.0 / 16
    anchor: str = "origin"
    """What the head's mean is added to. 'origin': nothing, positions in the scene frame (the authors);
    'last': each agent's last observed position; 'velocity': the agent's constant-velocity extrapolation
    (the head learns the deviation from constant velocity)."""
    input_frame: str = "scene"
    """How the positions are turned before encoding. 'scene': not at all (the authors; their training
    rotates scenes at random so that the network learns every direction); 'canonical': the scene is turned
    so that the sum of the agents' last observed velocities points along x (with ``interaction=False``,
    each agent alone by its own velocity; not turned where nothing moves), and the predictions are turned
    back. A rotated input then gives the same encoding and rotated predictions, so the network need not
    learn each direction. Positions only (keypoints and head yaw are not turned yet)."""
    head_frame: str = "scene"
    """The frame the head's means and covariances are predicted in. 'scene': the scene frame (the
    authors); 'heading': each agent's heading frame, x along its last observed velocity (the direction
    of the last two observed positions; the scene frame where it has not moved), rotated back into the
    scene frame after the head. The modes then name deviations relative to the direction of travel
    ("veer left", "slow down") that every heading shares, where in the scene frame the network must learn
    to turn them with the agent."""
    heading_fallback: str = "none"
    """With ``head_frame='heading'``: the heading of an agent whose velocity is unknown (one observed
    position) or under 1e-4 m per step. 'none': the scene's x axis (1, 0). 'body': the facing of its last
    observed keypoint set in the history (the ground-plane normal of the left-to-right lines of the
    shoulders and of the hips, summed; needs the keypoints feature); 'head_yaw': its last observed head
    yaw (needs the head_yaw feature); 'pose': the body's facing where keypoints were seen, else the head
    yaw (needs both). Either way (1, 0) where the cue was never seen. A person who has just come into
    view then has modes turned with the body instead of pointing along x. Not the paper's model."""
    mode_anchors: bool = False
    """False (the authors): the modes differ only by their learned identifiers. True: mode k's mean is
    also offset by a fixed trajectory of its own (a buffer ``[F, M, 2]`` in the heading frame, in metres
    from the anchor), fitted before training as the k-means centres of the training futures' deviations
    from the anchor (``hstorch.train.anchors``), so the modes start spread over the ways people deviate
    from walking straight on; the head learns the offsets from them. Needs head_frame='heading' and an
    anchor ('last' or 'velocity'). Not the paper's model."""
    motion_prior: bool = False
    """False (the authors): off. True: a learned motion prior (``hstorch.models.hst.prior``): a small MLP
    of width ``prior_width`` on each agent's own observed history (in its heading frame) gives every mode a
    trajectory of its own per agent, added to the head's means in the heading frame; ``hst train`` fits it
    on the training split before the first step (``hstorch.train.prior``) and holds it fixed after, so the
    network learns each mode's correction for what one agent's history cannot tell. Needs
    head_frame='heading' and an anchor ('last' or 'velocity'); not with mode_anchors. Not the paper's
    model."""
    prior_width: int = 256
    """Width of the motion prior's two hidden layers."""
    prior_neighbours: int = 0
    """With a motion prior: how many of the agents nearest to each agent (at their last observed positions)
    its MLP also reads, each as its position and velocity relative to the agent's in the agent's heading
    frame (``hstorch.models.hst.prior``). 0: the agent's own history only."""
    prior_neighbours_max_seen: int | None = None
    """With ``prior_neighbours`` K > 0: the prior reads the neighbours only for agents with at most this many
    observed history steps (people just come into view, whose own track tells little); the others see
    zeros in their place, as with no neighbours. None: every agent reads them."""
    mode_spread: float = 1.0
    """The mode means' deviations from the anchor are multiplied by this after the head (covariances
    unchanged). 1: as trained. Chosen after training on a validation split (``hst calibrate``): a model
    trained for the NLL, or on sped-up copies of its data, can spread its modes wider or narrower than
    best-of-K scores best."""
    cov_scale: float | tuple[float, ...] = 1.0
    """Every mode's Cholesky factor is multiplied by this after the head (its covariance by the square;
    means and weights unchanged); a tuple of ``num_future`` numbers gives each future step its own. 1: as
    trained. Chosen after training on a validation split by the NLL (``hst calibrate``; ``--cov-per-step``
    for one per step): a model trained under augmentation (histories cut short) can be more or less
    certain than the agents a protocol scores call for, and more so at some steps than at others."""
    min_std: float = 1e-2
    """Lower bound of the Cholesky diagonal (m): keeps the NLL finite for any ground truth."""
    max_std: float = 1e2
    """Upper bound of the Cholesky diagonal and of the off-diagonal magnitude (m)."""
    grid_channels: int = 1
    """Channels of the occupancy grid for scene_encoder='grid'."""
    extra: dict[str, Any] = field(default_factory=dict, compare=False)
    """Free-form notes carried into checkpoints (not read by the model)."""

    def __post_init__(self) -> None:
        if isinstance(self.cov_scale, list):  # one per future step, as JSON or a caller writes it
            object.__setattr__(self, "cov_scale", tuple(self.cov_scale))
        validate(self)

    @property
    def num_steps(self) -> int:
        return self.num_hist + self.num_future

    @property
    def attn_dropout(self) -> float:
        return self.dropout if self.attention_dropout is None else self.attention_dropout

    @property
    def stack_head_dim(self) -> int:
        return self.head_dim or self.hidden // self.heads

    def replace(self, **changes: Any) -> HSTConfig:
        return from_dict({**to_dict(self), **changes})


def validate(c: HSTConfig) -> None:
    def bad(msg: str) -> None:
        raise ValueError(f"invalid HST config: {msg}")

    for name in ("hidden", "ff", "heads", "num_modes", "num_hist", "num_future", "pos_frequencies"):
        if not isinstance(getattr(c, name), int) or getattr(c, name) < 1:
            bad(f"{name} must be a positive integer, got {getattr(c, name)!r}")
    if c.head_dim is None and c.hidden % c.heads:
        bad(f"hidden ({c.hidden}) must be divisible by heads ({c.heads}), or set head_dim")
    if c.hidden <= c.feature_id_dim:
        bad(f"hidden ({c.hidden}) must exceed feature_id_dim ({c.feature_id_dim})")
    if c.scene_encoder == "points" and c.hidden % 4:
        bad("hidden must be divisible by 4 for the point-cloud encoder")
    if not 0 <= c.dropout < 1 or not 0 <= (c.attention_dropout or 0) < 1:
        bad(f"dropout and attention_dropout must be in [0, 1), got {c.dropout}, {c.attention_dropout}")
    unknown = [k for k in c.layers if k not in LAYER_KINDS]
    if unknown:
        bad(f"unknown layer kinds {unknown}; use {LAYER_KINDS}")
    if list(c.layers).count("mi") != 1:
        bad("the stack needs exactly one 'mi' (multimodality induction) layer")
    if "mode" in c.layers[: list(c.layers).index("mi")]:
        bad("'mode' layers must come after 'mi'")
    if ("scene" in c.layers) != (c.scene_encoder is not None):
        bad("a 'scene' layer needs scene_encoder, and scene_encoder needs a 'scene' layer")
    if c.scene_encoder is not None and not c.interaction:
        bad("the no-interaction ablation encodes every agent in its own frame and takes no scene encoder")
    if c.scene_encoder not in (None, "points", "grid"):
        bad(f"scene_encoder must be None, 'points' or 'grid', got {c.scene_encoder!r}")
    if c.anchor not in ("origin", "last", "velocity"):
        bad(f"anchor must be 'origin', 'last' or 'velocity', got {c.anchor!r}")
    if c.input_frame not in ("scene", "canonical"):
        bad(f"input_frame must be 'scene' or 'canonical', got {c.input_frame!r}")
    from .features import FEATURES  # late import: the registry imports this module

    frame_free = {n for n, f in FEATURES.items() if f.field == "positions"}  # turned, or in the agent's own frame
    if c.input_frame == "canonical" and (not set(c.features) <= frame_free or c.scene_encoder is not None):
        bad(f"input_frame='canonical' turns positions only: it takes features from {sorted(frame_free)} "
            "and no scene encoder")
    if c.head_frame not in ("scene", "heading"):
        bad(f"head_frame must be 'scene' or 'heading', got {c.head_frame!r}")
    cues = {"none": (), "body": ("keypoints",), "head_yaw": ("head_yaw",), "pose": ("keypoints", "head_yaw")}
    if c.heading_fallback not in cues:
        bad(f"heading_fallback must be one of {sorted(cues)}, got {c.heading_fallback!r}")
    elif c.heading_fallback != "none" and c.head_frame != "heading":
        bad("heading_fallback sets the heading frame of agents that have not moved: it needs head_frame='heading'")
    elif missing := [f for f in cues[c.heading_fallback] if f not in c.features]:
        bad(f"heading_fallback={c.heading_fallback!r} reads the {' and '.join(missing)} of the history: add "
            f"{' and '.join(repr(f) for f in missing)} to features")
    if c.mode_anchors and (c.head_frame != "heading" or c.anchor == "origin"):
        bad("mode_anchors are deviations from an anchor in the heading frame: they need head_frame='heading' "
            "and anchor='last' or 'velocity'")
    if c.motion_prior and (c.head_frame != "heading" or c.anchor == "origin" or c.mode_anchors):
        bad("motion_prior gives deviations from an anchor in the heading frame: it needs head_frame='heading', "
            "anchor='last' or 'velocity', and mode_anchors off")
    if c.prior_width < 1:
        bad(f"prior_width must be >= 1, got {c.prior_width!r}")
    if c.prior_neighbours < 0:
        bad(f"prior_neighbours must be >= 0, got {c.prior_neighbours!r}")
    if c.prior_neighbours_max_seen is not None and (
            c.prior_neighbours < 1 or not isinstance(c.prior_neighbours_max_seen, int)
            or not 1 <= c.prior_neighbours_max_seen <= c.num_hist):
        bad(f"prior_neighbours_max_seen must be None or an integer in 1..num_hist ({c.num_hist}), with "
            f"prior_neighbours > 0; got {c.prior_neighbours_max_seen!r} with prior_neighbours={c.prior_neighbours}")
    if not (isinstance(c.mode_spread, int | float) and c.mode_spread > 0):
        bad(f"mode_spread must be a positive number, got {c.mode_spread!r}")
    scales = c.cov_scale if isinstance(c.cov_scale, tuple) else (c.cov_scale,)
    if not all(isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s) and s > 0
               for s in scales) or (isinstance(c.cov_scale, tuple) and len(scales) != c.num_future):
        bad(f"cov_scale must be a positive number, or a tuple of num_future ({c.num_future}) positive numbers, "
            f"one per future step; got {c.cov_scale!r}")
    if c.mode_spread != 1 and c.anchor == "origin":
        bad("mode_spread scales deviations from an anchor: it needs anchor='last' or 'velocity'")
    if not (isinstance(c.scene_radius, int | float) and math.isfinite(c.scene_radius) and c.scene_radius >= 0):
        bad(f"scene_radius must be a number of metres >= 0 (0: every scene point), got {c.scene_radius!r}")
    if c.scene_memory < 0 or c.scene_memory_points < 1:
        bad("scene_memory must be >= 0 (0: off) and scene_memory_points >= 1")
    if c.scene_memory and c.scene_encoder != "points":
        bad("scene_memory gives the model scene points: it needs scene_encoder='points' and a 'scene' layer")
    if c.scene_memory_flow < 0 or (c.scene_memory_flow and not c.scene_memory):
        bad("scene_memory_flow must be >= 0 (0: off) and needs scene_memory > 0")
    if c.attention not in ("full", "factorized"):
        bad(f"attention must be 'full' or 'factorized', got {c.attention!r}")
    if c.distance_bias and c.attention != "full":
        bad("distance_bias biases the full self-attention: it needs attention='full'")
    unknown = [f for f in c.features if f not in FEATURES]
    if unknown or "position" not in c.features:
        bad(f"features must include 'position' and come from {sorted(FEATURES)}; got {list(c.features)}")
    if len(c.features) + 2 > c.feature_id_dim:  # position uses two ids, plus time
        bad(f"feature_id_dim ({c.feature_id_dim}) is too small for {len(c.features)} features")
    if not 0 < c.min_std < c.max_std:
        bad("need 0 < min_std < max_std")


def to_dict(c: HSTConfig) -> dict[str, Any]:
    d = dataclasses.asdict(c)
    d["features"], d["layers"] = list(c.features), list(c.layers)
    if isinstance(c.cov_scale, tuple):
        d["cov_scale"] = list(c.cov_scale)
    return d


def from_dict(d: dict[str, Any]) -> HSTConfig:
    names = {f.name for f in dataclasses.fields(HSTConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"invalid HST config: unknown keys {unknown}{did_you_mean(unknown, names)} (known keys: "
                         f"{sorted(names)})")
    d = dict(d)
    for k in ("features", "layers"):
        if k in d:
            d[k] = tuple(d[k])
    return HSTConfig(**d)


def cov_scales(c: HSTConfig) -> tuple[float, ...]:
    """``cov_scale`` as one number per future step."""
    return tuple(map(float, c.cov_scale)) if isinstance(c.cov_scale, tuple) else (float(c.cov_scale),) * c.num_future


def cov_level(c: HSTConfig) -> float:
    """The level of ``cov_scale``: the number, or the geometric mean of the per-step numbers."""
    if not isinstance(c.cov_scale, tuple):
        return float(c.cov_scale)
    return float(math.exp(sum(map(math.log, c.cov_scale)) / c.num_future))


PRESETS: dict[str, HSTConfig] = {
    # the authors' JRDB config: positions + keypoints, 6 modes
    "jrdb": HSTConfig(),
    # the JRDB challenge config: + point cloud, 4 modes
    "jrdb_challenge": HSTConfig(num_modes=4, scene_encoder="points",
                                layers=("fsa", "fsa", "scene", "mi", "fsa", "mode", "fsa", "mode")),
    # the authors' ETH/UCY config: positions only, 20 modes
    "eth_ucy": HSTConfig(hidden=64, ff=64, heads=4, num_modes=20, dropout=0.2, num_hist=8, num_future=12,
                         features=("position",)),
}

ABLATIONS: dict[str, dict[str, Any]] = {
    "scene_transformer": {"attention": "factorized", "self_alignment": False},
    "no_fsa": {"attention": "factorized"},
    "no_interaction": {"interaction": False},
}


def load_config(spec: str | Path, ablation: str | None = None, **overrides: Any) -> HSTConfig:
    """A preset name or a JSON file (a full config, or ``{"preset": NAME, ...overrides}``, optionally with
    a ``"train": {...}`` section for the trainer)."""
    if str(spec) in PRESETS:
        base = to_dict(PRESETS[str(spec)])
    else:
        path = Path(spec)
        if not path.is_file():
            raise ValueError(f"unknown config '{spec}': not a preset ({', '.join(PRESETS)}) nor a JSON file")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON: {e}") from e
        d = dict(d.get("model", d))  # a checkpoint's config.json holds the model config under "model"
        d.pop("train", None)  # a training section is the trainer's
        preset = d.pop("preset", None)
        if preset is not None and preset not in PRESETS:
            raise ValueError(f"{path}: unknown preset '{preset}'")
        base = {**(to_dict(PRESETS[preset]) if preset else {}), **d}
    if ablation:
        if ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation '{ablation}'; choose from {', '.join(ABLATIONS)}")
        base.update(ABLATIONS[ablation])
    base.update(overrides)
    return from_dict(base)
