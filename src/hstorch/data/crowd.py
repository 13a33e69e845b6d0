"""A synthetic crowd with pose cues, seen by a robot: ``hst data synth``.

People walk through a hall, seen by a robot that stands in it. Every assumption that generates the data:

* **Layout.** A 20 m x 14 m hall (walls as line segments) with three doors in its outer walls and two
  partition walls. The partitions make blind corners: people who walk round them come into view close
  to the robot. The robot stands still at one of a few stations (chosen per recording).
* **Motion** (simulated at 15 Hz, written at ``dt``). Each person enters through a door or from behind a
  partition, walks a shortest path round the walls (a visibility graph over the wall corners) to a stop
  point, waits there 1-6 s, and then walks to an exit door. Walking is a social-force model: a pull to
  the personal preferred speed (0.8-1.6 m/s) towards the next path corner with a relaxation time of 0.5 s,
  exponential repulsion from other people and from walls. People also stop at random (1-4 s, about once
  every 50 s) and start again.
* **Intent shows in the body.** The body turns towards the walking direction with a lag of about 0.3 s.
  The head looks at a point about 1.5 s ahead on the person's path, so it turns before the body does at
  corners and before setting off after a stop (people look, wait about 0.6 s, then go). The skeleton
  (:func:`hstorch.pose.skeleton.walking_skeleton`) has legs and arms that swing with a gait phase, a
  stride and a forward lean that grow with speed.
* **What the robot sees.** A person is observed when within ``sensor_range`` of the robot with a clear
  line of sight (walls and other people, 0.25 m wide, occlude). Positions get 3 cm Gaussian noise.
  The pose estimator succeeds with probability 0.85 - 0.06 m^-1 x distance (at least 0.05; about half of
  the agent-timesteps within 7 m, as in the authors' JRDB data); then the whole skeleton turns about z
  by a Gaussian error of 5 deg + 1 deg per metre of distance (monocular pose is least sure of its
  orientation) and every keypoint gets Gaussian noise of 1 cm + 0.3 cm per metre. Head yaw is derived
  from the noisy keypoints (ears to eyes), so it is missing where they are.
* **Scene.** The walls are also given as a point cloud (points every 0.25 m) in ``meta["scene_points"]``,
  the robot's position in ``meta["robot"]``.

Deterministic by seed. The ground truth (noise-free positions, body and head yaw, phase, intent) travels
in the recording's meta for analysis.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..pose.skeleton import head_yaw_from_keypoints, walking_skeleton
from .schema import KEYPOINT_COLUMNS, Recording
from .transforms import wrap_angle

Segment = tuple[tuple[float, float], tuple[float, float]]

HALL_W, HALL_H = 20.0, 14.0
DOORS = {  # door centre, inward normal, half width
    "west": ((0.0, 7.0), (1.0, 0.0), 0.8),
    "north": ((5.0, 14.0), (0.0, -1.0), 0.8),
    "east": ((20.0, 3.0), (-1.0, 0.0), 0.8),
}
PARTITIONS: tuple[Segment, ...] = (((7.0, 0.0), (7.0, 5.0)), ((13.0, 14.0), (13.0, 8.5)))
# spawn points behind the partitions (blind corners) and where people stop
HIDDEN_SPAWNS = ((4.0, 1.5), (16.5, 12.0))
STOPS = ((3.0, 11.5), (10.0, 12.5), (17.5, 8.0), (11.0, 2.0), (4.5, 4.0), (16.0, 5.0))
ROBOT_STATIONS = ((10.0, 6.5), (9.0, 4.0), (11.5, 8.0))
LOOK_BEFORE_GO_S = 0.6  # a standing person looks where they will go this long before setting off


def _outer_walls() -> list[Segment]:
    """The hall's outline with the door gaps cut out."""
    corners = [(0.0, 0.0), (HALL_W, 0.0), (HALL_W, HALL_H), (0.0, HALL_H)]
    walls: list[Segment] = []
    for i in range(4):
        a, b = np.array(corners[i]), np.array(corners[(i + 1) % 4])
        cuts = []
        for (c, _n, hw) in DOORS.values():
            c = np.array(c)
            d = b - a
            t = float(np.dot(c - a, d) / np.dot(d, d))
            if 0 < t < 1 and np.linalg.norm(a + t * d - c) < 1e-9:
                half = hw / np.linalg.norm(d)
                cuts.append((t - half, t + half))
        ts = [0.0] + [x for cut in sorted(cuts) for x in cut] + [1.0]
        for t0, t1 in zip(ts[::2], ts[1::2], strict=True):
            walls.append((tuple(a + t0 * (b - a)), tuple(a + t1 * (b - a))))
    return walls


WALLS: tuple[Segment, ...] = (*_outer_walls(), *PARTITIONS)


@dataclass(frozen=True)
class CrowdConfig:
    """Generator settings (the defaults make the benchmark of ``hst data synth``)."""

    dt: float = 1.0 / 3.0
    """Seconds between written frames (3 Hz, as the authors' JRDB)."""
    duration_s: float = 180.0
    """Length of one recording."""
    sim_hz: float = 15.0
    """Simulation rate."""
    spawn_rate: float = 0.4
    """New people per second (Poisson)."""
    hidden_spawn_share: float = 0.35
    """Share of people who start behind a partition instead of at a door."""
    max_people: int = 16
    sensor_range: float = 12.0
    position_noise: float = 0.03
    keypoint_noise: float = 0.01
    keypoint_noise_per_m: float = 0.003
    keypoint_yaw_noise_deg: float = 5.0
    keypoint_yaw_noise_deg_per_m: float = 1.0
    pose_success_at_0m: float = 0.85
    pose_success_drop_per_m: float = 0.06
    random_stop_rate: float = 0.02
    """Random stops per second of walking."""
    head_lookahead_s: float = 1.5
    occluder_radius: float = 0.25


@dataclass
class _Person:
    pid: int
    pos: np.ndarray
    path: list[np.ndarray]  # corners still to reach; the last one is the current goal
    speed_pref: float
    height: float
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    body_yaw: float = 0.0
    phase: float = 0.0
    wait: float = 0.0  # seconds left standing
    look_first: float = 0.0  # seconds left looking before setting off
    exit_path: list[np.ndarray] | None = None
    done: bool = False


# --- geometry -----------------------------------------------------------------------------------------
def _segments_array(segments: tuple[Segment, ...] | list[Segment]) -> np.ndarray:
    return np.asarray(segments, np.float64)  # [S, 2, 2]


_WALL_ARR = _segments_array(WALLS)


def segments_intersect(p: np.ndarray, q: np.ndarray, walls: np.ndarray = _WALL_ARR) -> np.ndarray:
    """Whether each segment p[i] -> q[i] ([N, 2] each) crosses any wall ([S, 2, 2]): ``[N]`` bool."""
    p, q = np.atleast_2d(p)[:, None], np.atleast_2d(q)[:, None]  # [N, 1, 2]
    a, b = walls[None, :, 0], walls[None, :, 1]  # [1, S, 2]

    def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    d1, d2 = cross(b - a, p - a), cross(b - a, q - a)
    d3, d4 = cross(q - p, a - p), cross(q - p, b - p)
    return ((d1 * d2 < 0) & (d3 * d4 < 0)).any(-1)


def _closest_on_walls(p: np.ndarray, walls: np.ndarray = _WALL_ARR) -> tuple[np.ndarray, np.ndarray]:
    """For points [N, 2]: the vector from the nearest wall point to each point [N, S, 2] and its length."""
    a, b = walls[None, :, 0], walls[None, :, 1]
    d = b - a
    t = np.clip(((p[:, None] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    diff = p[:, None] - (a + t[..., None] * d)
    return diff, np.linalg.norm(diff, axis=-1)


def _corner_nodes(clearance: float = 0.6) -> np.ndarray:
    """Path nodes: points just off the free ends of the partitions."""
    nodes = []
    for (a, b) in PARTITIONS:
        a, b = np.array(a), np.array(b)
        u = (b - a) / np.linalg.norm(b - a)
        n = np.array([-u[1], u[0]])
        nodes += [b + clearance * u + clearance * n, b + clearance * u - clearance * n]
    return np.array(nodes)


_NODES = _corner_nodes()


def _clear(p: np.ndarray, q: np.ndarray, margin: float = 0.35) -> bool:
    """A walkable straight line from p to q: it crosses no wall, nor passes closer than ``margin`` to one."""
    if segments_intersect(p[None], q[None])[0]:
        return False
    k = int(np.linalg.norm(q - p) / 0.2)
    if k < 2:
        return True
    inner = p + np.linspace(0, 1, k + 1)[1:-1, None] * (q - p)
    return bool(_closest_on_walls(inner)[1].min() > margin)


def shortest_path(start: np.ndarray, goal: np.ndarray) -> list[np.ndarray]:
    """Corners to walk through from ``start`` to ``goal`` (goal included), on the visibility graph."""
    pts = [np.asarray(start, float), np.asarray(goal, float), *_NODES]
    n = len(pts)
    dist = [math.inf] * n
    prev = [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        if i == 1:
            break
        for j in range(1, n):
            if j != i and _clear(pts[i], pts[j]):
                nd = d + float(np.linalg.norm(pts[j] - pts[i]))
                if nd < dist[j]:
                    dist[j], prev[j] = nd, i
                    heapq.heappush(heap, (nd, j))
    if prev[1] < 0:
        return [pts[1]]
    path, j = [], 1
    while j > 0:
        path.append(pts[j])
        j = prev[j]
    return path[::-1]


def wall_points(spacing: float = 0.25) -> np.ndarray:
    """The walls as a point cloud ``[P, 2]``."""
    out = []
    for (a, b) in WALLS:
        a, b = np.array(a), np.array(b)
        k = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
        out.append(a + np.linspace(0, 1, k + 1)[:, None] * (b - a))
    return np.unique(np.round(np.concatenate(out), 6), axis=0).astype(np.float32)


# --- simulation -----------------------------------------------------------------------------------------
class CrowdSimulator:
    """One recording's worth of people; :meth:`run` returns a :class:`~hstorch.data.schema.Recording`."""

    def __init__(self, cfg: CrowdConfig, seed: int) -> None:
        self.cfg, self.seed = cfg, seed
        self.rng = np.random.default_rng(seed)
        self.robot = np.array(ROBOT_STATIONS[int(self.rng.integers(len(ROBOT_STATIONS)))], float)
        self.people: list[_Person] = []
        self.next_id = 0

    # spawning and planning
    def _spawn(self) -> None:
        rng = self.rng
        doors = list(DOORS.values())
        if rng.random() < self.cfg.hidden_spawn_share:
            start = np.array(HIDDEN_SPAWNS[int(rng.integers(len(HIDDEN_SPAWNS)))]) + rng.normal(0, 0.3, 2)
            entry = None
        else:
            entry = int(rng.integers(len(doors)))
            (c, n, hw) = doors[entry]
            along = np.array([-n[1], n[0]])
            start = np.array(c) + 0.3 * np.array(n) + rng.uniform(-0.6, 0.6) * hw * along
        stop = np.array(STOPS[int(rng.integers(len(STOPS)))]) + rng.normal(0, 0.4, 2)
        exits = [i for i in range(len(doors)) if i != entry]
        (c, n, _hw) = doors[exits[int(rng.integers(len(exits)))]]
        exit_pt = np.array(c) - 0.4 * np.array(n)  # just outside
        path = shortest_path(start, stop)
        p = _Person(self.next_id, start, path, speed_pref=float(rng.uniform(0.8, 1.6)),
                    height=float(rng.uniform(1.55, 1.95)), phase=float(rng.uniform(0, 2 * np.pi)))
        p.exit_path = shortest_path(stop, exit_pt)
        first = path[0] - start
        p.body_yaw = float(np.arctan2(first[1], first[0]))
        p.vel = 0.6 * p.speed_pref * np.array([np.cos(p.body_yaw), np.sin(p.body_yaw)])
        self.next_id += 1
        self.people.append(p)

    def _look_target(self, p: _Person) -> np.ndarray:
        """The point about ``head_lookahead_s`` ahead along the person's remaining path."""
        budget = self.cfg.head_lookahead_s * p.speed_pref
        pts = [p.pos, *p.path]
        if p.wait > 0 and p.look_first <= 0:  # standing and not yet about to go: look where the body points
            return p.pos + np.array([np.cos(p.body_yaw), np.sin(p.body_yaw)])
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            seg = float(np.linalg.norm(b - a))
            if seg >= budget:
                return a + (b - a) * (budget / max(seg, 1e-9))
            budget -= seg
        return pts[-1] if len(pts) > 1 else p.pos + np.array([np.cos(p.body_yaw), np.sin(p.body_yaw)])

    def _step(self, h: float) -> None:
        cfg, rng = self.cfg, self.rng
        live = [p for p in self.people if not p.done]
        if not live:
            return
        desired = np.zeros((len(live), 2))
        for i, p in enumerate(live):  # per-person intent: scalar logic
            if p.wait > 0:  # standing: count down; look where to go shortly before setting off
                p.wait -= h
                if 0 < p.wait <= LOOK_BEFORE_GO_S and p.look_first <= 0:
                    p.look_first = p.wait
                p.look_first -= h
                continue
            to = p.path[0] - p.pos
            dist = math.hypot(to[0], to[1])
            if dist < (0.45 if len(p.path) == 1 else 0.6):
                p.path.pop(0)
                if not p.path:
                    if p.exit_path is None:  # out through the exit door
                        p.done = True
                        continue
                    p.path, p.exit_path = p.exit_path, None
                    p.wait, p.look_first = float(rng.uniform(1.0, 6.0)), 0.0
                    continue
                to = p.path[0] - p.pos
                dist = math.hypot(to[0], to[1])
            if rng.random() < cfg.random_stop_rate * h:
                p.wait, p.look_first = float(rng.uniform(1.0, 4.0)), 0.0
                continue
            slow = min(1.0, dist / 1.2) if len(p.path) == 1 and p.exit_path is not None else 1.0
            desired[i] = p.speed_pref * max(slow, 0.25) * to / max(dist, 1e-9)
        pos = np.array([p.pos for p in live])  # [N, 2]
        vel = np.array([p.vel for p in live])  # [N, 2]
        force = (desired - vel) / 0.5
        # other people: exponential repulsion, stronger from those ahead
        d = pos[:, None] - pos[None]  # [N, N, 2]
        r = np.linalg.norm(d, axis=-1)
        np.fill_diagonal(r, np.inf)
        n = d / np.maximum(r, 1e-9)[..., None]
        heading = vel / np.maximum(np.linalg.norm(vel, axis=-1, keepdims=True), 1e-6)
        ahead = 0.5 + 0.5 * np.clip(-(n * heading[:, None]).sum(-1), 0, 1)
        force += ((2.0 * np.exp((0.6 - r) / 0.3) * ahead)[..., None] * n).sum(1)
        # walls
        diff, dist = _closest_on_walls(pos)  # [N, S, 2], [N, S]
        force += ((3.0 * np.exp((0.3 - dist) / 0.15))[..., None] * diff / np.maximum(dist, 1e-9)[..., None]).sum(1)
        vel = vel + h * force
        spd = np.linalg.norm(vel, axis=-1)
        cap = 1.3 * np.array([p.speed_pref for p in live])
        vel *= np.minimum(1.0, cap / np.maximum(spd, 1e-9))[:, None]
        standing = np.array([p.wait > 0 for p in live])
        vel[standing & (spd < 0.05)] = 0.0
        pos = pos + h * vel
        spd = np.linalg.norm(vel, axis=-1)
        for i, p in enumerate(live):
            p.pos, p.vel = pos[i], vel[i]
            if spd[i] > 0.15:  # the body follows the walking direction with a lag
                want = math.atan2(vel[i, 1], vel[i, 0])
                p.body_yaw = float(wrap_angle(p.body_yaw + wrap_angle(want - p.body_yaw) * min(1.0, h / 0.3)))
                stride = 0.7 + 0.45 * spd[i]  # metres per gait cycle (two steps)
                p.phase = float((p.phase + 2 * np.pi * spd[i] * h / stride) % (2 * np.pi))
            if not (-1.0 <= p.pos[0] <= HALL_W + 1.0 and -1.0 <= p.pos[1] <= HALL_H + 1.0):
                p.done = True

    def _head_yaw(self, p: _Person) -> float:
        tgt = self._look_target(p) - p.pos
        want = math.atan2(tgt[1], tgt[0]) if np.linalg.norm(tgt) > 1e-6 else p.body_yaw
        rel = float(np.clip(wrap_angle(want - p.body_yaw), -1.2, 1.2))  # the neck turns at most ~70 degrees
        return float(wrap_angle(p.body_yaw + rel))

    def _visible(self, pos: np.ndarray) -> np.ndarray:
        """[N, 2] true positions -> [N] seen by the robot (range, walls, people in between)."""
        if len(pos) == 0:
            return np.zeros(0, bool)
        cfg = self.cfg
        rel = pos - self.robot
        rng_m = np.linalg.norm(rel, axis=1)
        seen = (rng_m <= cfg.sensor_range) & ~segments_intersect(np.repeat(self.robot[None], len(pos), 0), pos)
        # occlusion by other people: someone nearer to the robot lies within the occluder radius of the ray
        u = rel / np.maximum(rng_m, 1e-9)[:, None]
        along = rel @ u.T  # [occluder j, target i] projection of j onto the ray to i
        perp = np.abs(rel[:, None, 0] * u[None, :, 1] - rel[:, None, 1] * u[None, :, 0])
        blocks = (along > 0.3) & (along < rng_m[None] - 0.3) & (perp < cfg.occluder_radius)
        np.fill_diagonal(blocks, False)
        return seen & ~blocks.any(0)

    def run(self, name: str = "crowd") -> Recording:
        cfg, rng = self.cfg, self.rng
        sub = max(int(round(cfg.sim_hz * cfg.dt)), 1)
        h = cfg.dt / sub
        n_frames = int(round(cfg.duration_s / cfg.dt))
        warmup = int(round(20.0 / cfg.dt))  # let the hall fill before recording
        rows, truth = [], []
        for k in range(-warmup, n_frames):
            for _ in range(sub):
                if rng.random() < cfg.spawn_rate * h and sum(not p.done for p in self.people) < cfg.max_people:
                    self._spawn()
                self._step(h)
            self.people = [p for p in self.people if not p.done]
            if k < 0 or not self.people:
                continue
            pos = np.array([p.pos for p in self.people])
            seen = self._visible(pos)
            for p, s in zip(self.people, seen, strict=True):
                hy = self._head_yaw(p)
                spd = float(np.linalg.norm(p.vel))
                truth.append((k, p.pid, p.pos[0], p.pos[1], p.body_yaw, hy, spd, p.wait > 0, bool(s)))
                if s:  # a snapshot: the person object moves on
                    rows.append((k, p.pid, p.pos[0], p.pos[1], p.body_yaw, hy, spd, p.phase, p.height))
        return self._to_recording(rows, truth, n_frames, name)

    def _to_recording(self, rows: list, truth: list, n_frames: int, name: str) -> Recording:
        cfg, rng = self.cfg, self.rng
        n = len(rows)
        a = np.array(rows, np.float64).reshape(n, 9)
        frame, pid = a[:, 0].astype(np.int64), a[:, 1].astype(np.int64)
        true_xy, body, head, spd, phase, height = a[:, 2:4], a[:, 4], a[:, 5], a[:, 6], a[:, 7], a[:, 8]
        kp = walking_skeleton(body, head, phase, spd, height) if n else np.zeros((0, 33, 3))
        dist = np.linalg.norm(true_xy - self.robot, axis=1) if n else np.zeros(0)
        ok = rng.random(n) < np.clip(cfg.pose_success_at_0m - cfg.pose_success_drop_per_m * dist, 0.05, 1.0)
        # the whole skeleton turns by a small error about z (monocular pose), then every keypoint jitters
        yaw_err = np.radians(cfg.keypoint_yaw_noise_deg + cfg.keypoint_yaw_noise_deg_per_m * dist) * rng.normal(size=n)
        c, s = np.cos(yaw_err)[:, None], np.sin(yaw_err)[:, None]
        kp = np.stack([c * kp[..., 0] - s * kp[..., 1], s * kp[..., 0] + c * kp[..., 1], kp[..., 2]], -1)
        sigma = cfg.keypoint_noise + cfg.keypoint_noise_per_m * dist
        kp = kp + rng.normal(size=kp.shape) * sigma[:, None, None]
        kp[~ok] = np.nan
        xy = true_xy + rng.normal(0, cfg.position_noise, true_xy.shape)
        table = pd.DataFrame({"timestamp": frame * cfg.dt, "frame": frame, "agent_id": pid,
                              "x": xy[:, 0], "y": xy[:, 1],
                              "head_yaw": head_yaw_from_keypoints(kp).astype(np.float64)})
        table = pd.concat([table, pd.DataFrame(kp.reshape(n, -1).astype(np.float32), columns=list(KEYPOINT_COLUMNS))],
                          axis=1).sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)
        t = np.arange(n_frames) * cfg.dt
        tr = np.array(truth, dtype=object) if truth else np.zeros((0, 9), object)
        pts = wall_points()
        meta = {
            "generator": "hstorch.data.crowd", "seed": self.seed, "config": asdict(self.cfg),
            "robot": {"timestamp": t.tolist(), "x": [float(self.robot[0])] * n_frames,
                      "y": [float(self.robot[1])] * n_frames},
            "scene_points": {"x": pts[:, 0].tolist(), "y": pts[:, 1].tolist()},
            "truth": {key: tr[:, i].astype(dtype).tolist() for i, (key, dtype) in enumerate(
                [("frame", int), ("agent_id", int), ("x", float), ("y", float), ("body_yaw", float),
                 ("head_yaw", float), ("speed", float), ("standing", bool), ("visible", bool)])},
        }
        return Recording(table, dt=cfg.dt, name=name, source="hstorch.data.crowd", meta=meta)


def make_crowd_recording(seed: int = 0, cfg: CrowdConfig | None = None, name: str | None = None) -> Recording:
    """One synthetic recording (deterministic by seed)."""
    return CrowdSimulator(cfg or CrowdConfig(), seed).run(name or f"crowd-{seed}")


SPLITS = {"train": 10, "val": 3, "test": 3}


def write_benchmark(out: str | Path, seed: int = 0, cfg: CrowdConfig | None = None,
                    splits: dict[str, int] | None = None, progress: bool = True) -> dict[str, list[Path]]:
    """The synthetic benchmark: ``out/<split>/crowd-<seed>.parquet`` (10/3/3 recordings of 3 min by default),
    each recording from its own seed derived from ``seed``."""
    from tqdm import tqdm

    out = Path(out)
    splits = splits or SPLITS
    seeds = np.random.SeedSequence(seed).generate_state(sum(splits.values())).tolist()
    written: dict[str, list[Path]] = {}
    jobs = [(s, i) for s, n in splits.items() for i in range(n)]
    for (split, i), rec_seed in tqdm(list(zip(jobs, seeds, strict=True)), desc="synth", unit="recording",
                                     disable=not progress):
        rec = make_crowd_recording(int(rec_seed), cfg, name=f"{split}-{i:02d}")
        written.setdefault(split, []).append(rec.to_parquet(out / split / f"{split}-{i:02d}.parquet"))
    return written


# --- the benchmark protocol ----------------------------------------------------------------------------
def load_split(root: str | Path, split: str) -> list[Recording]:
    """The recordings of ``split`` (train, val or test) that :func:`write_benchmark` wrote under ``root``.

    The benchmark uses the JRDB protocol (:mod:`hstorch.data.jrdb_protocol`): dt = 1/3 s, 7 observed and
    12 predicted steps, agents within 7 m of the robot at some step of a window."""
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}'; choose {', '.join(SPLITS)}")
    files = sorted(Path(root).glob(f"{split}/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no {split}/*.parquet; write the benchmark with "
                                f"`hst data synth --out {root}`")
    return [Recording.from_parquet(f) for f in files]
