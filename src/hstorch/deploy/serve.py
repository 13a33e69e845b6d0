"""The :class:`~hstorch.deploy.predictor.Predictor` behind a line protocol, for a robot stack in any language
(``hst serve``): one JSON object per line in, one per line out, over stdin/stdout or a TCP connection.

In, one line per frame::

    {"timestamp": 12.3, "detections": {"7": [1.5, 2.0], "8": {"position": [0.2, 4.1], "head_yaw": 0.3,
     "keypoints": [[x, y, z], ... 33 of them]}}, "robot_pose": [x, y, yaw]}

``detections`` maps each track id to its position ``[x, y]`` (metres) or to an object with ``position`` and
optionally ``keypoints`` (33 x 3, BlazePose order, null where unseen) and ``head_yaw`` (radians);
``robot_pose`` (detections in the robot's frame, the pose in a fixed one) or ``robot_position`` (detections
in a fixed frame) are optional, as in :meth:`Predictor.update`; ``"predict": false`` adds the frame without
a forecast. ``"plan": {"path": [[x, y], ...], "radius": 0.6}`` adds the chance of each person, and of
anyone, coming within ``radius`` of the robot on that path at each future step
(:meth:`Forecast.collision_probability`; ``path`` at the forecast's steps, ``[x, y]`` for a robot standing
still, a list of such paths for candidates, or positions at the plan's own ``"times"``).
``{"reset": true}`` forgets every track. ``{"scene_points": [[x, y], ...]}`` (alone on its
line) sets the static scene points of a model with a point-cloud scene encoder
(:meth:`Predictor.set_scene_points`; ``null`` clears them), answered with their number.

Out, one line per line in::

    {"timestamp": 12.3, "times": [12.7, ...], "weights": [...], "tracks": {"7": {"most_likely": [[x, y], ...],
     "means": [[[x, y], ... per mode], ... per step], "cov": [[[xx, xy, yy], ... per mode], ... per step],
     "last_seen": 12.3}}, "ms": 3.1}

With a plan, also ``"collision": {"radius": 0.6, "anyone": [...], "worst": 0.03, "tracks": {"7": [...]}}``
(per future step; a list per path for several; null at steps the plan does not reach; all the modes count,
whatever ``modes``; ``"mapped": true`` where ``hst serve --collision-map`` maps them). ``weights`` are the
mixture's (shared by the scene), in the order of the modes of ``means`` and ``cov``; with ``modes`` set, the K
most likely only (their weights as predicted, not renormalised). A line that cannot be used gets ``{"line": N,
"error": "..."}`` (and its ``timestamp`` where it has one); the predictor's state is as it was before that
line, and the next line is read.
"""

from __future__ import annotations

import json
import math
import socketserver
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import orjson

from ..eval.collision import check_radius
from .predictor import Forecast, Predictor
from .risk import robot_paths

DIGITS = 4
"""Decimals of the numbers written (0.1 mm, 0.1 ms)."""


def _round(a: np.ndarray) -> np.ndarray:
    """``a`` rounded to :data:`DIGITS`, refused where a number is not finite (JSON holds none)."""
    a = np.round(np.asarray(a, dtype=np.float64), DIGITS)
    if not np.isfinite(a).all():
        raise ValueError("the forecast holds a value that is not finite")
    return a


def forecast_message(forecast: Forecast, modes: int | None = None, covariances: bool = True) -> dict[str, Any]:
    """``forecast`` as the JSON object of a line out (``modes``: the K most likely modes only), its arrays
    as numpy arrays (orjson writes them as nested lists)."""
    keep = forecast.likeliest_modes(modes)
    means = _round(forecast.means[:, :, keep])  # [A, F, K, 2]
    likely = _round(forecast.most_likely)  # [A, F, 2]
    seen = np.round(np.asarray(forecast.last_seen, dtype=np.float64), 6).tolist()  # [A]
    cov = None
    if covariances:
        c = forecast.covariances[:, :, keep]  # [A, F, K, 2, 2]
        cov = _round(np.stack([c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]], -1))  # [A, F, K, 3]: xx, xy, yy
    tracks = {}
    for a, track_id in enumerate(forecast.track_ids):
        tracks[str(track_id)] = {"most_likely": likely[a], "means": means[a], "last_seen": seen[a],
                                 **({"cov": cov[a]} if cov is not None else {})}
    return {"timestamp": forecast.timestamp, "times": _round(forecast.times),
            "weights": _round(forecast.weights[keep]), "tracks": tracks}


PROBABILITY_DIGITS = 6
"""Decimals of the collision probabilities written (one in a million)."""


def read_plan(plan: object, predictor: Predictor, stamp: float) -> tuple[np.ndarray, float, np.ndarray | None]:
    """A line's ``plan`` (``path``, ``radius``, optionally ``times``) as arrays, checked against the
    forecast the frame at ``stamp`` will get before that frame is added (a bad plan changes nothing)."""
    if not isinstance(plan, dict):
        raise ValueError(f"'plan' must be an object {{\"path\": [[x, y], ...], \"radius\": metres}}, got "
                         f"{type(plan).__name__}")
    unknown = set(plan) - {"path", "radius", "times"}
    if unknown:
        raise ValueError(f"plan: unknown field(s) {', '.join(sorted(map(repr, unknown)))} (known: path, radius, "
                         "times)")
    for key in ("path", "radius"):
        if key not in plan:
            raise ValueError(f"plan: no '{key}'")
    try:
        check_radius(plan["radius"])
    except ValueError:
        raise ValueError(f"plan: 'radius' must be a positive number of metres, got {json.dumps(plan['radius'])}"
                         ) from None
    if predictor.collision_map is not None:
        try:
            predictor.collision_map.coefficients(float(plan["radius"]))
        except ValueError as e:
            raise ValueError(f"plan: {e}") from None
    path = _numbers(plan["path"], "plan: path")
    times = _numbers(plan["times"], "plan: times") if plan.get("times") is not None else None
    steps = stamp + predictor.dt * np.arange(1, predictor.num_future + 1)
    try:
        robot_paths(steps, path, times)
    except ValueError as e:
        raise ValueError(f"plan: {e}") from None
    return path, float(plan["radius"]), times


def collision_message(forecast: Forecast, path: np.ndarray, radius: float, times: np.ndarray | None
                      ) -> dict[str, Any]:
    """The ``collision`` field of a line out: ``path`` scored against ``forecast`` (NaN, a step the plan
    does not reach, written as null)."""
    risk = forecast.collision_probability(path, radius, times)
    r = PROBABILITY_DIGITS
    per_track = np.round(np.moveaxis(risk.per_track, -2, 0), r)  # [A, (N,) F]
    return {"radius": risk.radius, "anyone": np.round(risk.anyone, r), "worst": np.round(risk.worst, r),
            "tracks": {str(i): per_track[a] for a, i in enumerate(risk.track_ids)},
            **({"mapped": True} if risk.mapped else {})}


def _detections(raw: object) -> dict[str, Any]:
    """A line's ``detections`` as :meth:`Predictor.update` takes them (lists made arrays, null keypoints NaN)."""
    if not isinstance(raw, dict):
        raise ValueError(f"'detections' must be an object {{track_id: [x, y] or {{position, ...}}}}, got "
                         f"{type(raw).__name__}")
    out: dict[str, Any] = {}
    for track_id, value in raw.items():
        if isinstance(value, dict):
            unknown = set(value) - {"position", "keypoints", "head_yaw"}
            if unknown:
                raise ValueError(f"track {track_id!r}: unknown field(s) {', '.join(sorted(map(repr, unknown)))} "
                                 "(known: position, keypoints, head_yaw)")
            if "position" not in value:
                raise ValueError(f"track {track_id!r}: no 'position'")
            d: dict[str, Any] = {"position": _numbers(value["position"], f"track {track_id!r}: position")}
            if value.get("keypoints") is not None:
                d["keypoints"] = _numbers(value["keypoints"], f"track {track_id!r}: keypoints")
            if value.get("head_yaw") is not None:
                d["head_yaw"] = _numbers(value["head_yaw"], f"track {track_id!r}: head_yaw")
            out[track_id] = d
        else:
            out[track_id] = _numbers(value, f"track {track_id!r}: position")
    return out


def _numbers(value: object, what: str) -> np.ndarray:
    """``value`` (a number or nested lists of them, null for unknown) as a float array."""
    def nan_for_null(v: object) -> object:
        return math.nan if v is None else [nan_for_null(x) for x in v] if isinstance(v, list) else v

    try:
        return np.asarray(nan_for_null(value), dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: numbers expected, got {json.dumps(value)[:80]}") from None


def _once_each(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object whose keys are all different (``json.loads`` would keep the last of two silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"{key!r} appears twice in one object (a track detected twice in one frame?)")
        out[key] = value
    return out


def handle_line(predictor: Predictor, line: str, number: int, modes: int | None = None,
                covariances: bool = True) -> dict[str, Any] | None:
    """The answer to one line in (None for a blank line)."""
    if not line.strip():
        return None
    try:
        msg = json.loads(line, object_pairs_hook=_once_each)
    except json.JSONDecodeError as e:
        return {"line": number, "error": f"not JSON: {e}"}
    except ValueError as e:  # a key twice in one object (a track detected twice in one frame)
        return {"line": number, "error": str(e)}
    if not isinstance(msg, dict):
        return {"line": number, "error": f"a line must be a JSON object, got {type(msg).__name__}"}
    stamp = msg.get("timestamp")
    answer: dict[str, Any] = {"line": number, **({"timestamp": stamp} if stamp is not None else {})}
    if msg.get("reset"):
        predictor.reset()
        return {**answer, "reset": True}
    if "scene_points" in msg:
        if set(msg) - {"scene_points", "timestamp"}:
            return {**answer, "error": "a scene_points line sets the static scene points and holds no frame: "
                                       "send the detections on a line of their own"}
        try:
            predictor.set_scene_points(msg["scene_points"])
        except ValueError as e:
            return {**answer, "error": str(e)}
        held = predictor.scene_points
        return {**answer, "scene_points": 0 if held is None else len(held)}
    unknown = set(msg) - {"timestamp", "detections", "robot_pose", "robot_position", "predict", "plan"}
    try:
        if unknown:
            raise ValueError(f"unknown field(s) {', '.join(sorted(map(repr, unknown)))} (known: timestamp, "
                             "detections, robot_pose, robot_position, predict, plan, reset, scene_points)")
        if "plan" in msg and msg.get("predict", True) is False:
            raise ValueError("a plan is scored against the frame's forecast: leave out \"predict\": false")
        if stamp is None:
            raise ValueError("no 'timestamp' (seconds)")
        if not isinstance(stamp, int | float) or isinstance(stamp, bool):
            raise ValueError(f"'timestamp' must be a number of seconds, got {json.dumps(stamp)}")
        plan = read_plan(msg["plan"], predictor, float(stamp)) if "plan" in msg else None
        start = time.perf_counter()
        predictor.update(float(stamp), _detections(msg.get("detections", {})),
                         robot_position=msg.get("robot_position"), robot_pose=msg.get("robot_pose"))
        if msg.get("predict", True) is False:
            return {**answer, "ok": True}
        forecast = predictor.predict()
        out = forecast_message(forecast, modes, covariances)
        if plan is not None:
            out["collision"] = collision_message(forecast, *plan)
        out["ms"] = round((time.perf_counter() - start) * 1e3, 1)
        return {"line": number, **out}
    except (ValueError, TypeError, RuntimeError) as e:  # DetectionError is a ValueError
        return {**answer, "error": str(e)}


def serve_lines(predictor: Predictor, lines: Iterable[str], write: Callable[[str], None], modes: int | None = None,
                covariances: bool = True) -> int:
    """Answer every line of ``lines`` through ``write`` (a line of JSON each, newline included); the number
    of lines answered with an error."""
    errors = 0
    for number, line in enumerate(lines, 1):
        answer = handle_line(predictor, line, number, modes, covariances)
        if answer is None:
            continue
        errors += "error" in answer
        write(orjson.dumps(answer, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_APPEND_NEWLINE).decode())
    return errors


def tcp_server(make_predictor: Callable[[], Predictor], host: str, port: int, modes: int | None = None,
               covariances: bool = True) -> socketserver.TCPServer:
    """A TCP server that answers each connection's lines with a Predictor of its own (``make_predictor()``),
    each connection in a thread of its own, so that a second client (a planner beside a viewer) is not
    kept waiting by the first; ``port`` 0 picks a free one (``server.server_address``). Run it with
    ``serve_forever()``."""

    class Handler(socketserver.StreamRequestHandler):
        def handle(self) -> None:
            predictor = make_predictor()

            def write(text: str) -> None:
                self.wfile.write(text.encode())
                self.wfile.flush()

            serve_lines(predictor, (raw.decode("utf-8", "replace") for raw in self.rfile), write, modes, covariances)

    class Server(socketserver.ThreadingTCPServer):
        allow_reuse_address = True  # a restarted server takes its port back at once
        daemon_threads = True  # a client still connected does not keep the process from ending

    return Server((host, port), Handler)
