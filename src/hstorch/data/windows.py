"""Windows: cut a recording into model-ready scenes of H observed + F future steps.

A window around current step ``c`` covers the grid steps ``c-H+1 .. c+F``. Its agents are every agent with
an observed position in the H history steps (the context); which of them are scored follows
:attr:`WindowSpec.score`. Construction is vectorised: each agent's row indices and cumulative presence
counts on its own span of steps, the agents one after another in one flat array (so memory and work grow
with the rows, not with agents x steps), no Python loop over agents or frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import pandas as pd

from .._summary import shapes_repr
from .schema import NUM_KEYPOINTS, Recording

ScoreRule = Literal["full", "future", "short"]


@dataclass(frozen=True)
class WindowSpec:
    """How to cut windows.

    num_hist: observed steps H, the current step included.
    num_future: predicted steps F.
    stride: steps between consecutive current steps (1: every frame is a possible current frame).
    score: which agents are scored. ``full``: present at all H+F steps (the ETH/UCY protocol).
        ``future``: observed at least once in the history and present at least once in the future
        (for tracks with gaps; missing future steps are masked out of the metrics). ``short``: present at
        all F future steps and observed at some but not all H history steps (people just come into view,
        or back; the agents ``full`` leaves out for their history).
    memory_cell: 0, or the cell size (m) of a scene memory: each window's ``scene_points`` (after any static
        ones) are the centres of the cells of a ``memory_cell`` grid where anyone was seen in the recording
        before the window's first step, the ``memory_points`` nearest to the mean of the agents' last
        observed positions. Only the past, as a robot that has watched the place would know it.
    memory_flow: 0, or (with a memory) a look-ahead in seconds: the memory becomes a flow field. Its units
        are (cell, heading quadrant) pairs: where people were seen walking out of a cell in one of four
        90-degree quadrants of direction, with their mean velocity up to the window's first step.
        ``scene_points`` are then ``[2 P, 2]``: the ``P = memory_points`` units' cell centres, nearest first,
        and after them the same centres moved by their mean velocity times ``memory_flow`` (arrow heads),
        both halves padded with NaN to ``P`` rows, so every transform of the points turns, moves, mirrors
        or stretches the arrows with the scene.
    scene_radius: 0 (every point), or metres: of the recording's static scene points (a map's), each window
        keeps those within ``scene_radius`` of the box around its agents' observed history positions
        (:func:`within_box`; the future is not looked at), as the Predictor does with the same radius.
    """

    num_hist: int = 8
    num_future: int = 12
    stride: int = 1
    score: ScoreRule = "full"
    memory_cell: float = 0.0
    memory_points: int = 256
    memory_flow: float = 0.0
    scene_radius: float = 0.0

    def __post_init__(self) -> None:
        if self.num_hist < 1 or self.num_future < 1 or self.stride < 1:
            raise ValueError(f"num_hist, num_future and stride must be >= 1, got {self}")
        if self.score not in ("full", "future", "short"):
            raise ValueError(f"score must be 'full', 'future' or 'short', got {self.score!r}")
        if self.memory_cell < 0 or self.memory_points < 1:
            raise ValueError(f"memory_cell must be >= 0 and memory_points >= 1, got {self}")
        if self.memory_flow < 0 or (self.memory_flow and not self.memory_cell):
            raise ValueError(f"memory_flow must be >= 0 and needs memory_cell > 0, got {self}")
        if not (self.scene_radius >= 0 and math.isfinite(self.scene_radius)):
            raise ValueError(f"scene_radius must be a number of metres >= 0 (0: every point), got {self.scene_radius}")

    def with_memory(self, cell: float, points: int, flow: float = 0.0) -> WindowSpec:
        """The same spec with a scene memory of ``cell``-metre cells, the ``points`` nearest (0: none), as a
        flow field with arrows ``flow`` seconds long if ``flow`` > 0."""
        return replace(self, memory_cell=float(cell), memory_points=int(points), memory_flow=float(flow))

    @property
    def num_steps(self) -> int:
        return self.num_hist + self.num_future


@dataclass
class Scene:
    """One window in numpy. ``T = num_hist + num_future``; NaN = missing."""

    positions: np.ndarray  # [A, T, 2] float32, metres
    score_mask: np.ndarray  # [A] bool, agents the protocol scores
    agent_ids: np.ndarray  # [A]
    num_hist: int
    dt: float
    keypoints: np.ndarray | None = None  # [A, T, 33, 3] float32, body-centred
    head_yaw: np.ndarray | None = None  # [A, T, 1] float32, radians
    scene_points: np.ndarray | None = None  # [P, 2] float32, static scene points (e.g. walls), metres
    robot: np.ndarray | None = None  # [T, 2] float32, the robot's position at each step (NaN = unknown)
    recording: str = ""
    timestamp: float = 0.0  # time of the current step (index num_hist - 1)

    @property
    def num_agents(self) -> int:
        return self.positions.shape[0]

    def __repr__(self) -> str:
        return shapes_repr(self)

    def take(self, agents: np.ndarray) -> Scene:
        """The same scene restricted to (and ordered by) ``agents``."""
        return replace(self, positions=self.positions[agents], score_mask=self.score_mask[agents],
                       agent_ids=self.agent_ids[agents],
                       keypoints=None if self.keypoints is None else self.keypoints[agents],
                       head_yaw=None if self.head_yaw is None else self.head_yaw[agents])


def frame_offset(xy: np.ndarray, cell: float = 0.0) -> np.ndarray:
    """``[2]`` float64: a round point near the median of positions ``xy`` ``[N, 2]`` (a multiple of 1024
    cells of ``cell`` metres, or of 1024 m), so that positions relative to it keep centimetres in float32;
    zero for data within about 500 m of the origin. A multiple of the cell keeps the scene memory's grid."""
    finite = xy[np.isfinite(xy).all(1)]
    if not len(finite):
        return np.zeros(2)
    unit = 1024.0 * (cell if cell > 0 else 1.0)
    return np.round(np.median(finite, 0) / unit) * unit


class WindowIndex:
    """All windows of one recording, as a compact index; :meth:`scene` gathers one on demand."""

    def __init__(self, rec: Recording, spec: WindowSpec) -> None:
        self.rec, self.spec = rec, spec
        tracks = rec.tracks
        n_rows = len(tracks)
        # far from the origin (UTM: 4e6 m) float32 keeps only 0.25-0.5 m: windows are cut in a frame shifted
        # by a round offset (0 for data within about 500 m of the origin), metrics do not change with it
        xy64 = tracks[["x", "y"]].to_numpy(np.float64)
        self.offset = frame_offset(xy64, spec.memory_cell)  # [2] float64: add to a scene's positions
        xy = (xy64 - self.offset).astype(np.float32)
        # features with a NaN row appended, so that row index -1 gathers "missing"
        self._xy = np.vstack([xy, np.full((1, 2), np.nan, np.float32)])
        kp = rec.keypoints()
        self._kp = None if kp is None else np.concatenate(
            [kp, np.full((1, NUM_KEYPOINTS, 3), np.nan, np.float32)])
        self._yaw = None if not rec.has_head_yaw else np.append(
            tracks["head_yaw"].to_numpy(np.float32), np.float32(np.nan))[:, None]
        self._t0 = float(tracks["timestamp"].min()) if n_rows else 0.0
        robot = rec.meta.get("robot") if isinstance(rec.meta, dict) else None

        codes, self.agent_ids = pd.factorize(tracks["agent_id"], sort=True)
        steps = rec.steps() if n_rows else np.zeros(0, np.int64)
        n_agents, n_steps = len(self.agent_ids), int(steps.max()) + 1 if n_rows else 0
        H, T = spec.num_hist, spec.num_steps
        # each agent's row indices on its own span of steps, with T empty steps either side, the agents one
        # after another in one flat array (-1 = no row): a day's log of a tracker that hands out a new id to
        # every person is thousands of ids, and an [agents, steps] table of it would not fit in memory
        span_first = np.full(n_agents, np.iinfo(np.int64).max)
        np.minimum.at(span_first, codes, steps)
        span_last = np.full(n_agents, -1, np.int64)
        np.maximum.at(span_last, codes, steps)
        self._base = np.zeros(n_agents + 1, np.int64)  # [N + 1] where each agent's cells begin
        np.cumsum(span_last - span_first + 1 + 2 * T, out=self._base[1:])
        # [N] where step 0 of each agent would be: step k is cell _cell0 + k (its first cell: step first - T)
        self._cell0 = self._base[:-1] - (span_first - T)
        cell = self._cell0[codes] + steps  # [R] each row's cell
        self._rows = np.full(max(int(self._base[-1]), T), -1, np.int32)  # [cells] row index (>= T: a view below)
        self._rows[cell] = np.arange(n_rows, dtype=np.int32)
        present = np.zeros(len(self._rows), bool)
        present[cell] = np.isfinite(xy).all(axis=1)
        # [cells - T + 1, T] a view: row c holds the rows of T steps from cell c on (no copy)
        self._row_windows = np.lib.stride_tricks.sliding_window_view(self._rows, T)
        self._robot = None  # [S, 2] the robot's position on the step grid, from recording.meta["robot"]
        if robot and n_rows:
            k = np.rint((np.asarray(robot["timestamp"], np.float64) - self._t0) / rec.dt).astype(np.int64)
            ok = (k >= 0) & (k < n_steps)
            self._robot = np.full((n_steps, 2), np.nan, np.float32)
            self._robot[k[ok]] = np.stack([np.asarray(robot["x"]), np.asarray(robot["y"])], -1)[ok] - self.offset
        points = rec.scene_points()  # [P, 2] static scene points (walls)
        self._points = None if points is None else (points - self.offset).astype(np.float32)

        self._memory = None  # ([C] first step each memory cell was visited, sorted; [C, 2] its centre)
        if spec.memory_cell > 0 and not spec.memory_flow and n_rows:  # a flow field replaces the plain memory
            ok = np.isfinite(xy).all(axis=1)
            cells = np.floor(xy[ok] / spec.memory_cell).astype(np.int64)  # [R, 2]
            keys, inv = np.unique(cells, axis=0, return_inverse=True)
            first = np.full(len(keys), np.iinfo(np.int64).max)
            np.minimum.at(first, inv.reshape(-1), steps[ok])
            order = np.argsort(first, kind="stable")
            self._memory = (first[order], ((keys[order] + 0.5) * spec.memory_cell).astype(np.float32))
        self._flow = None  # the flow-field memory (spec.memory_flow)
        if spec.memory_flow > 0 and n_rows:
            self._flow = _FlowMemory(self._xy, self._rows, self._base, self._cell0, n_steps, spec.memory_cell,
                                     float(rec.dt))

        stride = spec.stride
        starts = np.arange(0, max(n_steps - T + 1, 0), stride)  # first step of each window
        cum = np.zeros(len(present) + 1, np.int32)
        np.cumsum(present, out=cum[1:])
        # the (agent, window) pairs whose window overlaps the agent's span: the only ones it can be in
        lo = np.maximum(span_first - T + 1, 0)
        lo = -(-lo // stride) * stride  # [N] the first window start on the grid
        hi = np.minimum(span_last, int(starts[-1]) if len(starts) else -1)  # [N] the last (inclusive)
        count = np.where(hi >= lo, (hi - lo) // stride + 1, 0)
        agent = np.repeat(np.arange(n_agents), count)  # [P]
        start = lo[agent] + (np.arange(len(agent)) - np.repeat(np.cumsum(count) - count, count)) * stride  # [P]
        at = self._cell0[agent] + start  # [P] the window's first cell
        n_hist = cum[at + H] - cum[at]  # [P]
        n_future = cum[at + T] - cum[at + H]  # [P]
        context = n_hist > 0
        if spec.score == "full":
            scored = n_hist + n_future == T
        elif spec.score == "short":
            scored = context & (n_hist < H) & (n_future == T - H)
        else:
            scored = context & (n_future > 0)
        window = start // stride  # [P] index into starts
        keep = np.zeros(len(starts), bool)
        keep[window[scored]] = True  # windows with nothing to score are dropped
        self.starts = starts[keep]
        pick = context & keep[window]
        order = np.lexsort((agent[pick], window[pick]))  # CSR layout: windows in order, agents by id
        w_idx = (np.cumsum(keep) - 1)[window[pick][order]]
        self._agents = agent[pick][order].astype(np.int32)
        self._scored = scored[pick][order]
        self._offsets = np.zeros(len(self.starts) + 1, np.int64)
        np.cumsum(np.bincount(w_idx, minlength=len(self.starts)), out=self._offsets[1:])

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def num_scored(self) -> int:
        """Scored agent-windows over the whole recording."""
        return int(self._scored.sum())

    def timestamps(self) -> np.ndarray:
        """The time of each window's current step (s), as :meth:`scene` gives it."""
        return self._t0 + (self.starts + self.spec.num_hist - 1) * float(self.rec.dt)

    def agent_counts(self) -> np.ndarray:
        """Context agents of each window (for bucketing by size)."""
        return np.diff(self._offsets)

    @property
    def has_robot(self) -> bool:
        """Whether the recording carries the robot's path (``meta["robot"]``): each scene's ``robot``."""
        return self._robot is not None

    @property
    def has_scene_points(self) -> bool:
        """Whether its windows hold scene points: the recording's static ones or a scene memory's."""
        return self._points is not None or self._memory is not None or self._flow is not None

    def scene(self, i: int) -> Scene:
        lo, hi = self._offsets[i], self._offsets[i + 1]
        agents = self._agents[lo:hi]
        s = int(self.starts[i])
        rows = self._row_windows[self._cell0[agents] + s]  # [A, T]
        positions = self._xy[rows]
        points = None if self._points is None else (
            within_box(self._points, positions[:, :self.spec.num_hist], self.spec.scene_radius)
            if self.spec.scene_radius else self._points.copy())
        if self._flow is not None:
            if points is not None:
                raise ValueError(f"{self.rec.name}: a flow-field memory (memory_flow) cannot be combined with "
                                 "static scene points (meta scene_points)")
            points = self._flow.arrows(centre_of(positions, self.spec.num_hist), s, self.spec.memory_points,
                                       self.spec.memory_flow)
        elif self._memory is not None:
            points = self._remembered(positions, s) if points is None else \
                np.concatenate([points, self._remembered(positions, s)])
        return Scene(
            positions=positions,
            score_mask=self._scored[lo:hi].copy(),
            agent_ids=np.asarray(self.agent_ids[agents]),
            num_hist=self.spec.num_hist,
            dt=float(self.rec.dt),
            keypoints=None if self._kp is None else self._kp[rows],
            head_yaw=None if self._yaw is None else self._yaw[rows],
            robot=None if self._robot is None else self._robot[s:s + self.spec.num_steps].copy(),
            scene_points=points,
            recording=self.rec.name,
            timestamp=self._t0 + (s + self.spec.num_hist - 1) * float(self.rec.dt),
        )

    def _remembered(self, positions: np.ndarray, start: int) -> np.ndarray:
        """[P, 2] the memory cells visited before step ``start``, the nearest to the agents' mean last
        observed position first (at most ``memory_points``)."""
        first, centres = self._memory
        past = centres[:np.searchsorted(first, start, side="left")]
        return nearest_first(past, centre_of(positions, self.spec.num_hist), self.spec.memory_points)


def last_observed(positions: np.ndarray, num_hist: int) -> np.ndarray:
    """Each agent's last observed history position, ``[A, 2]`` (NaN for an agent never observed)."""
    hist = positions[:, :num_hist]  # [A, H, 2]
    seen = np.isfinite(hist).all(-1)  # [A, H]
    last = num_hist - 1 - np.argmax(seen[:, ::-1], axis=1)  # [A]
    out = hist[np.arange(len(hist)), last]
    out[~seen.any(1)] = np.nan
    return out


def centre_of(positions: np.ndarray, num_hist: int) -> np.ndarray:
    """[2] the mean of the agents' last observed history positions, in their dtype (the origin if nobody
    was observed)."""
    last = last_observed(positions, num_hist)
    if not np.isfinite(last).any():
        return np.zeros(2, positions.dtype)
    return np.nanmean(last, axis=0)


def within_box(points: np.ndarray, positions: np.ndarray, radius: float) -> np.ndarray:
    """The ``points`` ``[P, 2]`` within ``radius`` metres (along x and along y) of the box around the finite
    ``positions`` ``[..., 2]`` (none where no position is finite)."""
    flat = positions.reshape(-1, 2)
    flat = flat[np.isfinite(flat).all(1)]
    if not len(flat):
        return points[:0].copy()
    lo, hi = flat.min(0) - radius, flat.max(0) + radius
    return points[((points >= lo) & (points <= hi)).all(1)]


def nearest_order(points: np.ndarray, centre: np.ndarray, k: int) -> np.ndarray:
    """Indices of the (at most) ``k`` of ``points`` ``[N, 2]`` nearest to ``centre``, nearest first (stable on
    ties)."""
    d = ((points - centre) ** 2).sum(-1)
    pick = np.argsort(d, kind="stable") if len(points) <= k else np.argpartition(d, k - 1)[:k]
    return pick[np.argsort(d[pick], kind="stable")]


def nearest_first(points: np.ndarray, centre: np.ndarray, k: int) -> np.ndarray:
    """The (at most) ``k`` of ``points`` ``[N, 2]`` nearest to ``centre``, nearest first (stable on ties)."""
    return points[nearest_order(points, centre, k)]


QUADRANTS = 4
"""Heading bins of a flow-field memory: people crossing a cell in opposite directions keep separate arrows."""


def flow_arrows(centres: np.ndarray, velocity: np.ndarray, points: int, seconds: float) -> np.ndarray:
    """``[2 points, 2]``: ``centres`` and ``centres + velocity * seconds`` (``[N, 2]`` each, N <= points), each
    half padded with NaN to ``points`` rows."""
    out = np.full((2 * points, 2), np.nan, np.float32)
    n = len(centres)
    out[:n] = centres
    out[points:points + n] = centres + velocity * seconds
    return out


def heading_quadrant(velocity: np.ndarray) -> np.ndarray:
    """``[N]`` which of :data:`QUADRANTS` equal bins of direction each velocity ``[N, 2]`` points in."""
    q = np.floor((np.arctan2(velocity[:, 1], velocity[:, 0]) + np.pi) / (2 * np.pi / QUADRANTS)).astype(np.int64)
    return np.minimum(q, QUADRANTS - 1)


class _FlowMemory:
    """Per (cell, heading quadrant) unit, the running mean velocity of the people who walked out of that cell
    in that quadrant, queryable at any step: the velocity of a pair of consecutive observations counts from
    the step of its second one. Vectorised: one sort of all pairs and cumulative sums."""

    def __init__(self, xy: np.ndarray, rows: np.ndarray, base: np.ndarray, cell0: np.ndarray, n_steps: int,
                 cell: float, dt: float) -> None:
        # rows: each agent's row indices on its own span of steps, one agent after another (WindowIndex)
        a, b = rows[:-1], rows[1:]  # rows of consecutive cells (-1: none; agents end in empty cells)
        ok = (a >= 0) & (b >= 0)
        ok[ok] = np.isfinite(xy[a[ok]]).all(-1) & np.isfinite(xy[b[ok]]).all(-1)
        ra, rb = a[ok], b[ok]
        j = np.nonzero(ok)[0]
        agent = np.searchsorted(base, j, side="right") - 1
        step = j + 1 - cell0[agent]  # the step of each pair's second observation
        vel = (xy[rb] - xy[ra]).astype(np.float64) / dt  # [R, 2] m/s
        units = np.concatenate([np.floor(xy[ra] / cell).astype(np.int64), heading_quadrant(vel)[:, None]], 1)
        keys, unit = np.unique(units, axis=0, return_inverse=True)  # [U, 3], [R]
        unit = unit.reshape(-1)
        self._n_steps = n_steps = n_steps + 1
        order = np.lexsort((step, unit))  # by unit, then step
        self._key = unit[order] * n_steps + step[order]  # sorted
        self._csum = np.zeros((len(order) + 1, 2))
        np.cumsum(vel[order], axis=0, out=self._csum[1:])
        self._begin = np.searchsorted(self._key, np.arange(len(keys)) * n_steps)  # [U] each unit's first pair
        first = step[order][self._begin] if len(order) else np.zeros(0, np.int64)  # [U] step it becomes known
        self._units = np.argsort(first, kind="stable")  # unit ids, by the step each becomes known
        self._first = first[self._units]
        self._centres = ((keys[:, :2] + 0.5) * cell).astype(np.float32)  # [U, 2]

    def arrows(self, centre: np.ndarray, start: int, points: int, seconds: float) -> np.ndarray:
        """The flow field known before step ``start``, the ``points`` units nearest to ``centre``, as
        :func:`flow_arrows`."""
        known = self._units[:np.searchsorted(self._first, start, side="left")]  # [K] unit ids
        pick = known[nearest_order(self._centres[known], centre, points)]
        lo = self._begin[pick]
        hi = np.searchsorted(self._key, pick * self._n_steps + start, side="left")  # its pairs before start
        mean = (self._csum[hi] - self._csum[lo]) / (hi - lo)[:, None]
        return flow_arrows(self._centres[pick], mean.astype(np.float32), points, seconds)
