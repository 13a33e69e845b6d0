"""A synthetic crowd with pose cues, seen by a robot: ``hst data synth``.

People walk through a hall, seen by a robot that stands in it. Every assumption that generates the data:

* **Layout.** A 20 m x 14 m hall (walls as line segments) with three doors in its outer walls and two
  partition walls. The partitions make blind corners: people who walk round them come into view close
  to the robot. The robot stands still at one of a few stations (chosen per recording). With
  ``CrowdConfig(random_hall=True)`` (``hst data synth --halls random``) every recording has a hall of its
  own random shape instead (:func:`random_hall`: size, doors, partitions, stops, stations).
* **Motion** (simulated at 15 Hz, written at ``dt``). Each person enters through a door or from behind a
  partition, walks a shortest path round the walls (a visibility graph over the wall corners) to a stop
  point, waits there 1-6 s, and then walks to an exit door. Walking is a social-force model: a pull to
  the personal preferred speed (0.8-1.6 m/s) towards the next path corner with a relaxation time of 0.5 s,
  exponential repulsion from other people and from walls (not from the robot, unless
  ``CrowdConfig.robot_repulsion``). People also stop at random (1-4 s, about once every 50 s) and start
  again.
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
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd

from ..pose.skeleton import head_yaw_from_keypoints, walking_skeleton
from .schema import KEYPOINT_COLUMNS, Recording
from .transforms import wrap_angle

Segment = tuple[tuple[float, float], tuple[float, float]]
Point = tuple[float, float]

LOOK_BEFORE_GO_S = 0.6  # a standing person looks where they will go this long before setting off


# --- geometry -----------------------------------------------------------------------------------------
def _segments_array(segments: tuple[Segment, ...] | list[Segment]) -> np.ndarray:
    return np.asarray(segments, np.float64).reshape(-1, 2, 2)  # [S, 2, 2]


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _crossings(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Whether segment p[i] -> q[i] ([N, 2] each) crosses wall j ([S, 2, 2]): ``[N, S]`` bool."""
    p, q = np.atleast_2d(p)[:, None], np.atleast_2d(q)[:, None]  # [N, 1, 2]
    a, b = walls[None, :, 0], walls[None, :, 1]  # [1, S, 2]
    d1, d2 = _cross(b - a, p - a), _cross(b - a, q - a)
    d3, d4 = _cross(q - p, a - p), _cross(q - p, b - p)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def _edges(polygon: tuple[Point, ...] | np.ndarray) -> list[Segment]:
    """A closed polygon's edges, its corners in order."""
    k = len(polygon)
    return [(tuple(map(float, polygon[i])), tuple(map(float, polygon[(i + 1) % k]))) for i in range(k)]


def _closest_on_walls(p: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For points [N, 2]: the vector from the nearest wall point to each point [N, S, 2] and its length."""
    a, b = walls[None, :, 0], walls[None, :, 1]
    d = b - a
    t = np.clip(((p[:, None] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    diff = p[:, None] - (a + t[..., None] * d)
    return diff, np.linalg.norm(diff, axis=-1)


@dataclass(frozen=True)
class Door:
    """A gap in the hall's outline: its centre, the unit normal pointing into the hall, its half width."""

    centre: Point
    normal: Point
    half_width: float = 0.8


@dataclass(frozen=True)
class Hall:
    """A rectangular hall from (0, 0) to (width, height): doors in its outline, partition walls inside (as
    segments; an end that does not touch the outline is free, and people walk round it), and the points
    where people appear out of the robot's sight, where they stop, and where the robot may stand; and
    ``obstacles``, closed convex polygons standing free in it (pillars, furniture: ``--halls cluttered``)."""

    width: float
    height: float
    doors: tuple[Door, ...]
    partitions: tuple[Segment, ...]
    hidden_spawns: tuple[Point, ...]
    stops: tuple[Point, ...]
    robot_stations: tuple[Point, ...]
    obstacles: tuple[tuple[Point, ...], ...] = ()  # each a convex polygon's corners, in order

    def outline(self) -> list[Segment]:
        """The hall's outline with the door gaps cut out."""
        corners = [(0.0, 0.0), (self.width, 0.0), (self.width, self.height), (0.0, self.height)]
        walls: list[Segment] = []
        for i in range(4):
            a, b = np.array(corners[i]), np.array(corners[(i + 1) % 4])
            d = b - a
            cuts = []
            for door in self.doors:
                c = np.array(door.centre)
                t = float(np.dot(c - a, d) / np.dot(d, d))
                if 0 < t < 1 and np.linalg.norm(a + t * d - c) < 1e-9:
                    half = door.half_width / np.linalg.norm(d)
                    cuts.append((t - half, t + half))
            ts = [0.0] + [x for cut in sorted(cuts) for x in cut] + [1.0]
            for t0, t1 in zip(ts[::2], ts[1::2], strict=True):
                walls.append((tuple(a + t0 * d), tuple(a + t1 * d)))
        return walls

    @cached_property
    def walls(self) -> tuple[Segment, ...]:
        return (*self.outline(), *self.partitions, *(e for poly in self.obstacles for e in _edges(poly)))

    @cached_property
    def wall_array(self) -> np.ndarray:
        return _segments_array(self.walls)  # [S, 2, 2]

    def on_outline(self, p: np.ndarray, tol: float = 1e-6) -> bool:
        x, y = float(p[0]), float(p[1])
        return min(abs(x), abs(y), abs(x - self.width), abs(y - self.height)) < tol

    @cached_property
    def nodes(self) -> np.ndarray:
        """Path nodes ``[K, 2]``: points just off the free ends of the partitions (0.6 m out and to each side)
        and off each obstacle's corners (0.6 m out from its centre: a straight line between two neighbouring
        ones keeps clear of a convex obstacle's edge)."""
        nodes = []
        for poly in self.obstacles:
            corners = np.array(poly, float)
            out = corners - corners.mean(0)
            nodes += list(corners + 0.6 * out / np.linalg.norm(out, axis=1, keepdims=True))
        for (a, b) in self.partitions:
            a, b = np.array(a, float), np.array(b, float)
            for end, other in ((b, a), (a, b)):
                if self.on_outline(end):
                    continue
                u = (end - other) / np.linalg.norm(end - other)
                n = np.array([-u[1], u[0]])
                nodes += [end + 0.6 * u + 0.6 * n, end + 0.6 * u - 0.6 * n]
        return np.array(nodes).reshape(-1, 2)

    def crosses(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Whether each segment p[i] -> q[i] ([N, 2] each) crosses a wall: ``[N]`` bool."""
        return _crossings(p, q, self.wall_array).any(-1)

    def clearance(self, p: np.ndarray) -> np.ndarray:
        """The distance of each point [N, 2] to the nearest wall: ``[N]``."""
        return _closest_on_walls(np.atleast_2d(p), self.wall_array)[1].min(-1)

    def clear(self, p: np.ndarray, q: np.ndarray, margin: float = 0.35) -> bool:
        """A walkable straight line from p to q: it crosses no wall, nor passes closer than ``margin`` to one."""
        if self.crosses(p[None], q[None])[0]:
            return False
        k = int(np.linalg.norm(q - p) / 0.2)
        if k < 2:
            return True
        inner = p + np.linspace(0, 1, k + 1)[1:-1, None] * (q - p)
        return bool(self.clearance(inner).min() > margin)

    @cached_property
    def _node_lines(self) -> dict[tuple[int, int], bool]:
        """Which straight lines between two of :attr:`nodes` are :meth:`clear` (indices as in
        :meth:`shortest_path`'s points), filled as paths ask: the graph between the nodes is the hall's own."""
        return {}

    def shortest_path(self, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray] | None:
        """Corners to walk through from ``start`` to ``goal`` (goal included), on the visibility graph over
        :attr:`nodes`; None where the goal cannot be reached."""
        pts = [np.asarray(start, float), np.asarray(goal, float), *self.nodes]
        n = len(pts)
        known = self._node_lines  # (node, node): clear, the same for every path through this hall

        def clear(i: int, j: int) -> bool:
            if i < 2 or j < 2:
                return self.clear(pts[i], pts[j])
            if (i, j) not in known:
                known[i, j] = self.clear(pts[i], pts[j])
            return known[i, j]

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
                if j != i and clear(i, j):
                    nd = d + float(np.linalg.norm(pts[j] - pts[i]))
                    if nd < dist[j]:
                        dist[j], prev[j] = nd, i
                        heapq.heappush(heap, (nd, j))
        if prev[1] < 0:
            return None
        path, j = [], 1
        while j > 0:
            path.append(pts[j])
            j = prev[j]
        return path[::-1]

    def wall_points(self, spacing: float = 0.25) -> np.ndarray:
        """The walls as a point cloud ``[P, 2]``."""
        out = []
        for (a, b) in self.walls:
            a, b = np.array(a), np.array(b)
            k = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
            out.append(a + np.linspace(0, 1, k + 1)[:, None] * (b - a))
        return np.unique(np.round(np.concatenate(out), 6), axis=0).astype(np.float32)

    def entry(self, door: Door) -> np.ndarray:
        return np.array(door.centre) + 0.3 * np.array(door.normal)

    def exit_point(self, door: Door) -> np.ndarray:
        return np.array(door.centre) - 0.4 * np.array(door.normal)  # just outside

    def unreachable(self) -> list[str]:
        """What people could not walk to: every stop from every door and hidden spawn, every door from every stop
        (an empty list for a hall people can use)."""
        bad = []
        starts = [(f"door {i}", self.entry(d)) for i, d in enumerate(self.doors)]
        starts += [(f"hidden spawn {i}", np.array(s)) for i, s in enumerate(self.hidden_spawns)]
        for k, stop in enumerate(self.stops):
            stop = np.array(stop)
            bad += [f"stop {k} from {name}" for name, s in starts if self.shortest_path(s, stop) is None]
            bad += [f"door {i} from stop {k}" for i, d in enumerate(self.doors)
                    if self.shortest_path(stop, self.exit_point(d)) is None]
        return bad

    def to_meta(self) -> dict:
        meta = {"width": self.width, "height": self.height,
                "doors": [[*d.centre, *d.normal, d.half_width] for d in self.doors],
                "partitions": [[*a, *b] for a, b in self.partitions],
                "hidden_spawns": [list(p) for p in self.hidden_spawns], "stops": [list(p) for p in self.stops],
                "robot_stations": [list(p) for p in self.robot_stations]}
        if self.obstacles:  # (only where there are: the halls written before them stay the same to the bit)
            meta["obstacles"] = [[list(c) for c in poly] for poly in self.obstacles]
        return meta

    @classmethod
    def from_meta(cls, m: dict) -> Hall:
        return cls(float(m["width"]), float(m["height"]),
                   tuple(Door((d[0], d[1]), (d[2], d[3]), d[4]) for d in m["doors"]),
                   tuple(((p[0], p[1]), (p[2], p[3])) for p in m["partitions"]),
                   tuple((p[0], p[1]) for p in m["hidden_spawns"]), tuple((p[0], p[1]) for p in m["stops"]),
                   tuple((p[0], p[1]) for p in m["robot_stations"]),
                   tuple(tuple((c[0], c[1]) for c in poly) for poly in m.get("obstacles", ())))


HALL = Hall(  # the benchmark's hall: 20 m x 14 m, three doors, two partitions with blind corners
    width=20.0, height=14.0,
    doors=(Door((0.0, 7.0), (1.0, 0.0)), Door((5.0, 14.0), (0.0, -1.0)), Door((20.0, 3.0), (-1.0, 0.0))),
    partitions=(((7.0, 0.0), (7.0, 5.0)), ((13.0, 14.0), (13.0, 8.5))),
    hidden_spawns=((4.0, 1.5), (16.5, 12.0)),  # behind the partitions
    stops=((3.0, 11.5), (10.0, 12.5), (17.5, 8.0), (11.0, 2.0), (4.5, 4.0), (16.0, 5.0)),
    robot_stations=((10.0, 6.5), (9.0, 4.0), (11.5, 8.0)),
)


def _draw_obstacles(rng: np.random.Generator, w: float, h: float, walls: list[Segment],
                    doors: list[Door]) -> list[tuple[Point, ...]]:
    """Pillars and furniture for a cluttered hall: 2-5 round pillars (octagons of 0.25-0.5 m radius) and 1-3
    tables or shelves (rectangles 1-2.5 m by 0.6-1.2 m, at any angle), each 1.2 m or more from every wall,
    from each other and from the outline, and 2.5 m from the doors, so that people walk between them; a
    draw that finds no room is left out. Narrower than 2 m, none holds a point 1 m from its edges, so no
    stop, station or hidden spawn (:func:`_draw_hall`) falls inside one."""
    kinds = ["pillar"] * int(rng.integers(2, 6)) + ["table"] * int(rng.integers(1, 4))
    placed: list[tuple[Point, ...]] = []
    door_centres = np.array([d.centre for d in doors])
    for kind in kinds:
        for _ in range(30):
            c = np.array([rng.uniform(2.0, w - 2.0), rng.uniform(2.0, h - 2.0)])
            if kind == "pillar":
                r = float(rng.uniform(0.25, 0.5))
                ang = np.arange(8) * np.pi / 4 + np.pi / 8
                corners = c + r * np.stack([np.cos(ang), np.sin(ang)], 1)
            else:
                half = np.array([rng.uniform(0.5, 1.25), rng.uniform(0.3, 0.6)])
                a = float(rng.uniform(0, np.pi))
                rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                corners = c + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half) @ rot.T
            edges = _segments_array(_edges(corners))
            others = _segments_array([*walls, *(e for q in placed for e in _edges(q))])
            inside = corners.min() >= 1.2 and (w - corners[:, 0]).min() >= 1.2 and (h - corners[:, 1]).min() >= 1.2
            # 1.2 m from everything else: segments that do not cross are nearest at an end of one of them
            if (inside and np.hypot(*(door_centres[:, None] - corners[None]).transpose(2, 0, 1)).min() >= 2.5
                    and (not len(others) or (not _crossings(edges[:, 0], edges[:, 1], others).any() and min(
                        _closest_on_walls(corners, others)[1].min(),
                        _closest_on_walls(others.reshape(-1, 2), edges)[1].min()) >= 1.2))):
                placed.append(tuple((float(x), float(y)) for x, y in corners))
                break
    return placed


def _draw_hall(rng: np.random.Generator, clutter: bool = False) -> Hall | None:
    """One try of :func:`random_hall`: a hall, or None where the draw is unusable."""
    w, h = float(rng.uniform(12, 28)), float(rng.uniform(10, 18))
    sides = [((0.0, 0.0), (w, 0.0), (0.0, 1.0)), ((w, 0.0), (w, h), (-1.0, 0.0)),
             ((w, h), (0.0, h), (0.0, -1.0)), ((0.0, h), (0.0, 0.0), (1.0, 0.0))]  # start, end, inward normal
    on_side: list[list[float]] = [[] for _ in sides]  # where doors and partitions meet each side (metres along)

    def place(side: int, gap: float) -> float | None:
        (a, b, _n) = sides[side]
        length = float(np.hypot(b[0] - a[0], b[1] - a[1]))
        for _ in range(20):
            s = float(rng.uniform(1.5, length - 1.5))
            if all(abs(s - o) > gap for o in on_side[side]):
                on_side[side].append(s)
                return s
        return None

    def at(side: int, s: float) -> np.ndarray:
        (a, b, _n) = sides[side]
        a, b = np.array(a), np.array(b)
        return a + (b - a) * s / np.linalg.norm(b - a)

    doors = []
    for side in rng.choice(4, size=int(rng.integers(2, 5)), replace=True):
        if (s := place(int(side), 3.0)) is not None:
            doors.append(Door(tuple(float(v) for v in at(int(side), s)), sides[int(side)][2],
                              float(rng.uniform(0.6, 1.0))))
    if len(doors) < 2:
        return None
    partitions: list[Segment] = []
    for _ in range(int(rng.integers(1, 4))):
        side = int(rng.integers(4))
        if (s := place(side, 3.0)) is None:
            continue
        a, n = at(side, s), np.array(sides[side][2])
        across = w if n[0] != 0 else h
        b = a + n * across * float(rng.uniform(1 / 3, 2 / 3))
        partitions.append((tuple(float(v) for v in a), tuple(float(v) for v in b)))
    if rng.random() < 0.5:  # a free-standing wall (a counter, a row of shelves)
        c = np.array([rng.uniform(0.3 * w, 0.7 * w), rng.uniform(0.3 * h, 0.7 * h)])
        half = float(rng.uniform(1.0, 2.5)) * (np.array([1.0, 0.0]) if rng.random() < 0.5 else np.array([0.0, 1.0]))
        ends = np.stack([c - half, c + half])
        if min(ends.min(), (w - ends[:, 0]).min(), (h - ends[:, 1]).min()) >= 2.0:  # room to walk round it
            partitions.append((tuple(float(v) for v in ends[0]), tuple(float(v) for v in ends[1])))
    segs = _segments_array(partitions)
    if len(partitions) > 1 and any(_crossings(segs[i, 0], segs[i, 1], np.delete(segs, i, 0)).any()
                                   or _closest_on_walls(segs[i], np.delete(segs, i, 0))[1].min() < 2.0
                                   for i in range(len(partitions))):
        return None  # walls that cross or leave less than 2 m to walk between them
    obstacles = tuple(_draw_obstacles(rng, w, h, partitions, doors)) if clutter else ()
    draft = Hall(w, h, tuple(doors), tuple(partitions), (), (), (), obstacles)

    door_centres = np.array([d.centre for d in doors])

    def free_points(k: int, clearance: float, ok=lambda p: True) -> list[Point]:
        """Up to k points at least ``clearance`` from the walls, 3 m from the doors and 2 m from each other."""
        pts: list[Point] = []
        for _ in range(400):
            p = np.array([rng.uniform(0.5, w - 0.5), rng.uniform(0.5, h - 0.5)])
            if (draft.clearance(p)[0] > clearance and np.hypot(*(door_centres - p).T).min() > 3.0 and ok(p)
                    and all(np.hypot(*(p - q)) > 2.0 for q in pts)):
                pts.append((float(p[0]), float(p[1])))
                if len(pts) == k:
                    break
        return pts

    stations = free_points(3, 1.5, lambda p: 0.25 * w < p[0] < 0.75 * w and 0.25 * h < p[1] < 0.75 * h)
    stops = free_points(6, 1.0)
    if len(stations) < 3 or len(stops) < 6:
        return None
    hidden = free_points(2, 1.0, lambda p: bool(draft.crosses(np.array(stations), np.repeat(p[None], 3, 0)).all()))
    hall = Hall(w, h, tuple(doors), tuple(partitions), tuple(hidden), tuple(stops), tuple(stations), obstacles)
    return None if hall.unreachable() else hall


def random_hall(rng: np.random.Generator, max_tries: int = 200, clutter: bool = False) -> Hall:
    """A hall of random shape: 12-28 m by 10-18 m, 2-4 doors, 1-3 partitions that reach in from the outline
    (a third of the way to two thirds across), at most one free-standing wall, six stops, three robot
    stations and up to two hidden spawns (points no station sees), drawn again until every stop and door
    can be walked to (:meth:`Hall.unreachable`); with ``clutter``, pillars and furniture too
    (:func:`_draw_obstacles`; without, the draws are those of the halls written before it)."""
    for _ in range(max_tries):
        if (hall := _draw_hall(rng, clutter)) is not None:
            return hall
    raise RuntimeError(f"random_hall: no usable hall in {max_tries} tries")


def segments_intersect(p: np.ndarray, q: np.ndarray, walls: np.ndarray | None = None) -> np.ndarray:
    """Whether each segment p[i] -> q[i] ([N, 2] each) crosses any wall (``[S, 2, 2]``; the benchmark hall's
    by default): ``[N]`` bool."""
    return _crossings(p, q, HALL.wall_array if walls is None else walls).any(-1)


def shortest_path(start: np.ndarray, goal: np.ndarray, hall: Hall = HALL) -> list[np.ndarray]:
    """Corners to walk through from ``start`` to ``goal`` in ``hall`` (goal included; the goal alone where
    it cannot be reached)."""
    return hall.shortest_path(start, goal) or [np.asarray(goal, float)]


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
    random_hall: bool = False
    """Each recording in a hall of its own random shape (:func:`random_hall`, drawn from the recording's seed)
    instead of the benchmark's hall."""
    clutter: bool = False
    """With ``random_hall``: pillars and furniture stand in each hall too (``hst data synth --halls
    cluttered``): round and slanted walls, where the benchmark's are straight and axis-aligned."""
    robot_repulsion: float = 0.0
    """How strongly people keep out of the standing robot's way: the strength of its exponential repulsion,
    of the same form as a person's (2.0, the people's own: the robot taken for one more person to walk
    round; 0, the benchmark's: they walk as if it were not there)."""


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


# --- simulation -----------------------------------------------------------------------------------------
class CrowdSimulator:
    """One recording's worth of people; :meth:`run` returns a :class:`~hstorch.data.schema.Recording`."""

    def __init__(self, cfg: CrowdConfig, seed: int) -> None:
        self.cfg, self.seed = cfg, seed
        self.rng = np.random.default_rng(seed)
        if cfg.clutter and not cfg.random_hall:
            raise ValueError("CrowdConfig.clutter is for random halls (random_hall=True): the benchmark's hall "
                             "stays as its data were made")
        self.hall = random_hall(np.random.default_rng([seed, 1]), clutter=cfg.clutter) if cfg.random_hall else HALL
        stations = self.hall.robot_stations
        self.robot = np.array(stations[int(self.rng.integers(len(stations)))], float)
        self.people: list[_Person] = []
        self.next_id = 0

    # spawning and planning
    def _spawn(self) -> None:
        rng = self.rng
        hall = self.hall
        doors = hall.doors
        spawns = hall.hidden_spawns
        if spawns and rng.random() < self.cfg.hidden_spawn_share:
            start = np.array(spawns[int(rng.integers(len(spawns)))]) + rng.normal(0, 0.3, 2)
            entry = None
        else:
            entry = int(rng.integers(len(doors)))
            door = doors[entry]
            along = np.array([-door.normal[1], door.normal[0]])
            start = hall.entry(door) + rng.uniform(-0.6, 0.6) * door.half_width * along
        planned = np.array(hall.stops[int(rng.integers(len(hall.stops)))])
        stop = planned + rng.normal(0, 0.4, 2)
        exits = [i for i in range(len(doors)) if i != entry]
        exit_pt = hall.exit_point(doors[exits[int(rng.integers(len(exits)))]])
        path = hall.shortest_path(start, stop)
        if path is None:  # the stop's jitter took it too near a wall: the stop itself (reachable by construction)
            stop = planned
            path = shortest_path(start, stop, hall)
        p = _Person(self.next_id, start, path, speed_pref=float(rng.uniform(0.8, 1.6)),
                    height=float(rng.uniform(1.55, 1.95)), phase=float(rng.uniform(0, 2 * np.pi)))
        p.exit_path = shortest_path(stop, exit_pt, hall)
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
        if cfg.robot_repulsion:  # the robot, where people keep out of its way as they do of each other's
            dr = pos - self.robot  # [N, 2]
            rr = np.linalg.norm(dr, axis=-1)
            nr = dr / np.maximum(rr, 1e-9)[:, None]
            ahead_r = 0.5 + 0.5 * np.clip(-(nr * heading).sum(-1), 0, 1)
            force += (cfg.robot_repulsion * np.exp((0.6 - rr) / 0.3) * ahead_r)[:, None] * nr
        # walls
        diff, dist = _closest_on_walls(pos, self.hall.wall_array)  # [N, S, 2], [N, S]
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
            if not (-1.0 <= p.pos[0] <= self.hall.width + 1.0 and -1.0 <= p.pos[1] <= self.hall.height + 1.0):
                p.done = True
            elif self.cfg.random_hall and self._pushed_out(p):
                p.done = True

    def _pushed_out(self, p: _Person, margin: float = 0.2) -> bool:
        """Outside the hall while the next corner is inside it: pushed out through a door by the crowd (they
        would slide along the outside of the wall), so they leave. Random halls only: the benchmark's hall
        keeps the rule its data were made with (out of sight and done 1 m outside), so they stay the same."""
        h = self.hall
        x, y = p.pos
        if -margin <= x <= h.width + margin and -margin <= y <= h.height + margin:
            return False
        gx, gy = p.path[0] if p.path else p.pos
        return bool(0 <= gx <= h.width and 0 <= gy <= h.height)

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
        seen = (rng_m <= cfg.sensor_range) & ~self.hall.crosses(np.repeat(self.robot[None], len(pos), 0), pos)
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
        pts = self.hall.wall_points()
        meta = {
            "generator": "hstorch.data.crowd", "seed": self.seed, "config": asdict(self.cfg),
            "robot": {"timestamp": t.tolist(), "x": [float(self.robot[0])] * n_frames,
                      "y": [float(self.robot[1])] * n_frames},
            "scene_points": {"x": pts[:, 0].tolist(), "y": pts[:, 1].tolist()},
            "hall": self.hall.to_meta(),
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
