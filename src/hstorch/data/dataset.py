"""A ``torch.utils.data.Dataset`` of windows and the collation of scenes into padded batches."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from numbers import Integral, Real

import numpy as np
import torch
from torch.utils.data import Dataset, Subset

from .._summary import count, shapes_repr
from .schema import NUM_KEYPOINTS, Recording
from .transforms import Transform
from .windows import Scene, WindowIndex, WindowSpec


@dataclass
class SceneBatch:
    """A padded batch of scenes. ``T = num_hist + num_future``; NaN = missing; padding agents are all NaN.

    The future steps of ``positions`` are ground truth: a model must only look at ``history()``.
    """

    positions: torch.Tensor  # [B, A, T, 2] metres
    score_mask: torch.Tensor  # [B, A] bool: agents to score
    num_hist: int
    dt: float
    keypoints: torch.Tensor | None = None  # [B, A, T, 33, 3]
    head_yaw: torch.Tensor | None = None  # [B, A, T, 1] radians
    scene_points: torch.Tensor | None = None  # [B, P, 2] metres, NaN = padding (e.g. walls at the current step)
    grid: torch.Tensor | None = None  # [B, C, H, W] occupancy, row = y, column = x
    grid_origin: torch.Tensor | None = None  # [B, 2] xy of the corner of grid cell (0, 0)
    grid_resolution: float = 0.1  # metres per grid cell

    @property
    def num_future(self) -> int:
        return self.positions.shape[2] - self.num_hist

    def __post_init__(self) -> None:
        if torch.jit.is_tracing() or torch.compiler.is_compiling():  # an export: shapes are the tracer's
            return
        self.validate()

    def validate(self) -> None:
        """Refuse tensors of the wrong shape, naming the field: a model fed a ``[B, A, T, 3]`` position
        or 17 keypoints would otherwise fail deep inside, or not at all."""
        p = self.positions
        if not isinstance(p, torch.Tensor) or p.dim() != 4 or p.shape[-1] != 2 or not p.is_floating_point():
            got = f"{tuple(p.shape)} {p.dtype}" if isinstance(p, torch.Tensor) else type(p).__name__
            raise ValueError(f"SceneBatch.positions: want a float tensor [B, A, T, 2] (metres), got {got}")
        B, A, T = p.shape[:3]
        m = self.score_mask
        if not isinstance(m, torch.Tensor) or tuple(m.shape) != (B, A) or m.dtype != torch.bool:
            got = f"{tuple(m.shape)} {m.dtype}" if isinstance(m, torch.Tensor) else type(m).__name__
            raise ValueError(f"SceneBatch.score_mask: want a bool tensor [B, A] = {[B, A]}, got {got}")
        if isinstance(self.num_hist, bool) or not isinstance(self.num_hist, Integral) or not 1 <= self.num_hist <= T:
            raise ValueError(f"SceneBatch.num_hist: want an int from 1 to the {T} steps of positions, "
                             f"got {self.num_hist!r}")
        if isinstance(self.dt, bool) or not (isinstance(self.dt, Real) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"SceneBatch.dt: want a positive number of seconds per step, got {self.dt!r}")
        wants = {"keypoints": (B, A, T, NUM_KEYPOINTS, 3), "head_yaw": (B, A, T, 1)}
        for name, want in wants.items():
            v = getattr(self, name)
            if v is not None and (not isinstance(v, torch.Tensor) or tuple(v.shape) != want):
                got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
                raise ValueError(f"SceneBatch.{name}: want {list(want)} (the positions' [B, A, T]"
                                 f"{', 33 BlazePose keypoints, xyz' if name == 'keypoints' else ', radians'}), "
                                 f"got {got}")
        sp = self.scene_points
        if sp is not None and (not isinstance(sp, torch.Tensor) or sp.dim() != 3 or sp.shape[0] != B
                               or sp.shape[-1] != 2):
            got = tuple(sp.shape) if isinstance(sp, torch.Tensor) else type(sp).__name__
            raise ValueError(f"SceneBatch.scene_points: want [B={B}, P, 2] (metres), got {got}")
        g = self.grid
        if g is not None and (not isinstance(g, torch.Tensor) or g.dim() != 4 or g.shape[0] != B):
            got = tuple(g.shape) if isinstance(g, torch.Tensor) else type(g).__name__
            raise ValueError(f"SceneBatch.grid: want [B={B}, C, H, W], got {got}")
        go = self.grid_origin
        if go is not None and (not isinstance(go, torch.Tensor) or tuple(go.shape) != (B, 2)):
            got = tuple(go.shape) if isinstance(go, torch.Tensor) else type(go).__name__
            raise ValueError(f"SceneBatch.grid_origin: want [B={B}, 2] (metres), got {got}")

    def __repr__(self) -> str:
        return shapes_repr(self)

    @property
    def agent_mask(self) -> torch.Tensor:
        """[B, A] bool: real agents (not padding): observed at least once in the history."""
        return torch.isfinite(self.history()).all(-1).any(-1)

    def history(self) -> torch.Tensor:
        return self.positions[:, :, : self.num_hist]  # [B, A, H, 2]

    def future(self) -> torch.Tensor:
        return self.positions[:, :, self.num_hist:]  # [B, A, F, 2]

    def future_mask(self) -> torch.Tensor:
        """[B, A, F] bool: future steps that count in a metric (scored agent and ground truth present)."""
        return torch.isfinite(self.future()).all(-1) & self.score_mask[..., None]

    def without_pose(self) -> SceneBatch:
        """The same scenes with no keypoints or head yaw (a model that reads them sees them missing everywhere)."""
        return replace(self, keypoints=None, head_yaw=None)

    def to(self, device: torch.device | str) -> SceneBatch:
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in moved.items():
            if isinstance(v, torch.Tensor):
                moved[k] = v.to(device)
        return SceneBatch(**moved)


def _pad(arrays: list[np.ndarray], num_agents: int, fill: float | bool) -> np.ndarray:
    first = arrays[0]
    out = np.full((len(arrays), num_agents, *first.shape[1:]), fill, dtype=first.dtype)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


def collate_scenes(scenes: Sequence[Scene]) -> SceneBatch:
    """Stack scenes, padding each to the largest agent count with all-NaN agents (never scored)."""
    if not scenes:
        raise ValueError("cannot collate an empty list of scenes")
    num_hist, dt, T = scenes[0].num_hist, scenes[0].dt, scenes[0].positions.shape[1]
    for s in scenes:
        if s.num_hist != num_hist or s.positions.shape[1] != T or not np.isclose(s.dt, dt):
            raise ValueError("all scenes of a batch need the same num_hist, number of steps and dt")
    A = max(s.num_agents for s in scenes)
    P = max((len(s.scene_points) for s in scenes if s.scene_points is not None), default=0)
    if any(s.scene_points is not None for s in scenes):
        P = max(P, 1)  # scenes with no point yet (an empty scene memory) still give the model a padded set

    def optional(name: str, shape: tuple[int, ...]) -> torch.Tensor | None:
        if all(getattr(s, name) is None for s in scenes):
            return None
        arrs = [getattr(s, name) if getattr(s, name) is not None else
                np.full((s.num_agents, T, *shape), np.nan, np.float32) for s in scenes]
        return torch.from_numpy(_pad(arrs, A, np.nan))

    return SceneBatch(
        positions=torch.from_numpy(_pad([s.positions for s in scenes], A, np.nan)),
        score_mask=torch.from_numpy(_pad([s.score_mask for s in scenes], A, False)),
        num_hist=num_hist,
        dt=float(dt),
        keypoints=optional("keypoints", (NUM_KEYPOINTS, 3)),
        head_yaw=optional("head_yaw", (1,)),
        scene_points=None if not P else torch.from_numpy(_pad(
            [s.scene_points if s.scene_points is not None else np.zeros((0, 2), np.float32) for s in scenes],
            P, np.nan)),
    )


def require_scene_points(cfg: object, *datasets: WindowDataset | Subset | None) -> None:
    """For a model config that reads scene points (``scene_encoder='points'``): ValueError naming the
    recordings of ``datasets`` (a :class:`WindowDataset` or a ``Subset`` of one) whose windows hold none,
    neither static points (``meta["scene_points"]``) nor a scene memory's. A batch of such windows alone has no
    ``scene_points`` for the model to read, so training or scoring would stop at it, or run on without the
    walls elsewhere."""
    if getattr(cfg, "scene_encoder", None) != "points":
        return
    missing: set[str] = set()
    for ds in datasets:
        base = ds.dataset if isinstance(ds, Subset) else ds
        if not isinstance(base, WindowDataset):
            continue
        used = range(len(base.indices)) if not isinstance(ds, Subset) else np.unique(
            np.searchsorted(base._cum, np.asarray(ds.indices, dtype=np.int64), side="right") - 1)
        recs = [base.indices[r].rec for r in used if len(base.indices[r]) and not base.indices[r].has_scene_points]
        missing |= {r.name if not r.source or str(r.source) == r.name else f"{r.name} ({r.source})" for r in recs}
    if missing:
        names = sorted(missing)
        shown = ", ".join(names[:5]) + (f", ... ({len(names)} in all)" if len(names) > 5 else "")
        raise ValueError(f"this model reads static scene points (HSTConfig.scene_encoder='points'), and these "
                         f"recordings hold none (meta scene_points): {shown}. Give each its walls or map "
                         "(hst data convert LOGS --out DIR --scene-points FILE; for ROS bags that recorded the map, "
                         "--map-topic /map: hst data info BAG names its topic), or use a model without a scene "
                         "encoder")


class WindowDataset(Dataset):
    """Windows of several recordings as one dataset of :class:`Scene` items.

    ``transform`` gets a random generator seeded by ``(seed, epoch, index)``: an item's augmentation
    depends only on those three, whatever the worker, the batch order or a resume.
    """

    def __init__(self, recordings: Sequence[Recording], spec: WindowSpec, transform: Transform | None = None,
                 seed: int = 0) -> None:
        self.spec, self.transform, self.seed, self.epoch = spec, transform, seed, 0
        self.indices = [WindowIndex(r, spec) for r in recordings]
        self._cum = np.cumsum([0] + [len(ix) for ix in self.indices])
        dts = [float(r.dt) for r in recordings if len(r.tracks)]
        if len({round(d, 9) for d in dts}) > 1:
            raise ValueError(f"recordings of one dataset need one dt; got {sorted({round(d, 9) for d in dts})} (put "
                             "them on one grid: --resample DT, or hstorch.data.resample.to_grid)")
        self.dt: float | None = dts[0] if dts else None
        """Seconds per step (None for a dataset of empty recordings): the first recording's, to its last digit
        (rounded, a 1/3 s step inferred as 0.333333333334 read as another grid than its own files')."""

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __repr__(self) -> str:
        dt = "" if self.dt is None else f", dt {self.dt:g} s"
        return (f"WindowDataset({count(len(self.indices), 'recording')}, {count(len(self), 'window')}, "
                f"{count(self.num_scored, 'scored agent')}, {self.spec.num_hist} observed -> {self.spec.num_future} "
                f"predicted{dt}"
                + (", augmented" if self.transform is not None else "") + ")")

    def __len__(self) -> int:
        return int(self._cum[-1])

    @property
    def num_scored(self) -> int:
        return sum(ix.num_scored for ix in self.indices)

    def windows_of(self, r: int) -> range:
        """The indices of recording ``r``'s windows in this dataset."""
        return range(int(self._cum[r]), int(self._cum[r + 1]))

    def find(self, recording: str, timestamp: float) -> int:
        """The index of the window of ``recording`` (a :class:`Recording`'s name, as ``hst eval
        --per-agent`` writes it) whose current step is at ``timestamp`` seconds (within half a step)."""
        names = [ix.rec.name for ix in self.indices]
        if recording not in names:
            shown = ", ".join(names[:8]) + (f", ... ({len(names)} in all)" if len(names) > 8 else "")
            raise KeyError(f"no recording {recording!r} here (recordings: {shown or 'none'})")
        r = names.index(recording)
        times = self.indices[r].timestamps()  # [windows]
        if not len(times):
            raise KeyError(f"recording {recording!r} has no window here")
        k = int(np.argmin(np.abs(times - timestamp)))
        if abs(times[k] - timestamp) > 0.5 * float(self.indices[r].rec.dt):
            near = ", ".join(f"{t:g}" for t in times[max(k - 2, 0):k + 3])
            raise KeyError(f"recording {recording!r} has no window at {timestamp:g} s (its windows' current "
                           f"steps nearest to it: {near} s; {times[0]:g} .. {times[-1]:g} in all)")
        return int(self._cum[r]) + k

    def agent_counts(self) -> np.ndarray:
        return np.concatenate([ix.agent_counts() for ix in self.indices]) if self.indices else np.zeros(0)

    def scene(self, i: int) -> Scene:
        """Window ``i`` without any transform."""
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} out of range [0, {len(self)})")
        r = int(np.searchsorted(self._cum, i, side="right") - 1)
        return self.indices[r].scene(i - int(self._cum[r]))

    def __getitem__(self, i: int) -> Scene:
        scene = self.scene(i)
        if self.transform is not None:
            scene = self.transform(scene, np.random.default_rng([self.seed, self.epoch, i]))
        return scene
