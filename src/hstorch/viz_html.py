"""A replay as one HTML page: every prediction of ``hst replay --html``, to scrub through, play, pan and zoom in
a browser. The page is self-contained (the data inline, nothing fetched, no server), so it can be mailed or
opened from a robot's disk. It draws what the replay GIF draws (history, what happened, the likeliest modes with
opacity by weight, the most likely one thick with its 1-sigma ellipses, the robot, the static scene), at every
prediction instead of 60 of them."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .data.schema import Recording
    from .deploy.predictor import Forecast


def ellipse_axes(cov: np.ndarray) -> np.ndarray:
    """``[..., 3]``: the 1-sigma ellipse of each 2-D covariance ``[..., 2, 2]`` as its semi-axes (major, minor)
    in metres and the major axis' angle from x in radians."""
    vals, vecs = np.linalg.eigh(cov)  # ascending
    major = vecs[..., :, 1]
    return np.stack([np.sqrt(np.maximum(vals[..., 1], 0)), np.sqrt(np.maximum(vals[..., 0], 0)),
                     np.arctan2(major[..., 1], major[..., 0])], -1)


def frame_record(f: Forecast, modes: int, robot: np.ndarray | None = None) -> dict:
    """One prediction as the page draws it: its time, the tracks' ids, the ``modes`` likeliest modes (their
    indices in the forecast, the most likely first) and their weights, each track's means of those modes
    ``[A, K, F, 2]`` and the most likely mode's 1-sigma ellipse at every step ``[A, F, 3]``
    (:func:`ellipse_axes`), and where the robot was."""
    order = np.argsort(-f.weights, kind="stable")[:modes]
    best = order[:1]
    return {"t": round(float(f.timestamp), 6), "ids": [str(i) for i in f.track_ids],
            "modes": order.tolist(), "w": np.round(f.weights[order], 5).tolist(),
            "m": np.round(f.means[:, :, order].transpose(0, 2, 1, 3), 3).tolist(),  # [A, K, F, 2]
            "e": np.round(ellipse_axes(f.covariances[:, :, best][:, :, 0]), 4).tolist(),  # [A, F, 3]
            "r": None if robot is None else np.round(robot, 3).tolist()}


def write_replay_html(recording: Recording, frames: Sequence[dict], path: str | Path, num_hist: int = 8,
                      dt: float = 0.4, horizon: float = 4.8) -> Path:
    """The page of ``frames`` (:func:`frame_record` of each prediction shown) over ``recording``'s tracks (their
    history over ``num_hist`` steps of ``dt`` seconds, and what they did over the ``horizon`` in seconds)."""
    from matplotlib import colormaps  # (here: a replay without a page, or a robot's process, need not load it)
    from matplotlib.colors import to_hex

    palette = [to_hex(c) for c in colormaps["tab10"].colors]  # the GIF's colours for the tracks
    df = recording.tracks[np.isfinite(recording.tracks["x"]) & np.isfinite(recording.tracks["y"])]
    tracks = {}
    for k, (agent, g) in enumerate(df.groupby("agent_id", sort=False)):
        rows = g.sort_values("timestamp")[["timestamp", "x", "y"]].to_numpy()
        tracks[str(agent)] = {"c": palette[k % 10], "p": np.round(rows, 3).tolist()}
    # the view opens on where people were (and the robot): a forecast of someone long unseen can run far off
    pts = [df[["x", "y"]].to_numpy()] + [np.asarray(f["r"], float).reshape(1, 2) for f in frames if f["r"] is not None]
    if not len(df):  # nobody seen: the forecasts, if any
        pts += [np.asarray(m, float).reshape(-1, 2) for f in frames for m in f["m"] if len(m)]
    pts = np.concatenate(pts) if sum(map(len, pts)) else np.zeros((1, 2))
    from .viz import scene_points_shown

    (x0, y0), (x1, y1) = pts.min(0), pts.max(0)
    # the walls around where people were, and as far again beyond (at least 5 m) for a view zoomed out
    walls = scene_points_shown(recording, ((x0, x1), (y0, y1)), margin=max(5.0, x1 - x0, y1 - y0))
    data = {"name": recording.name, "dt": float(dt), "num_hist": int(num_hist), "horizon": float(horizon),
            "bounds": [float(x0), float(x1), float(y0), float(y1)],
            "tracks": tracks, "frames": list(frames),
            "walls": [] if walls is None else np.round(walls, 2).tolist()}  # [P, 2] the static scene
    text = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    title = recording.name.replace("&", "&amp;").replace("<", "&lt;")
    head, tail = PAGE.split("{data}")  # (a name or id holding "{data}" stays as it is)
    path.write_text(head.replace("{title}", title) + text + tail, encoding="utf-8")
    return path


PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>hst replay: {title}</title>
<style>
html, body { height: 100%; }
body { font: 13px sans-serif; margin: 0; display: flex; flex-direction: column; overflow: hidden; }
#bar { padding: 6px 8px; display: flex; gap: 12px; align-items: center; flex-wrap: wrap;
       border-bottom: 1px solid #ddd; }
#slider { flex: 1; min-width: 200px; }
#map { display: block; width: 100%; flex: 1; min-height: 0; cursor: grab; }
#key { color: #555; }
#tip { position: fixed; display: none; background: #fffffe; border: 1px solid #999; padding: 3px 6px;
       pointer-events: none; font-size: 12px; }
</style></head>
<body>
<div id="bar">
  <button id="play">play</button>
  <select id="speed"><option value="1">x1</option><option value="2">x2</option><option value="4">x4</option></select>
  <input id="slider" type="range" min="0" value="0">
  <span id="label"></span>
  <label><input id="modes" type="checkbox" checked> modes</label>
  <label><input id="ellipses" type="checkbox" checked> 1-sigma</label>
  <label><input id="truth" type="checkbox" checked> what happened</label>
  <label id="walls-box"><input id="walls" type="checkbox" checked> walls</label>
  <button id="fit">fit</button>
  <span id="key">solid: history; dashed grey: what happened; thin: modes (opacity by weight); thick: most likely<span
  id="walls-key">; grey squares: walls</span>.
  Arrows step, space plays, wheel zooms, drag pans, a pointer on a person names them; #N in the address
  opens prediction N.</span>
</div>
<canvas id="map"></canvas>
<div id="tip"></div>
<script id="data" type="application/json">{data}</script>
<script>
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
const el = (id) => document.getElementById(id);
const canvas = el("map"), ctx = canvas.getContext("2d");
const view = { cx: 0, cy: 0, s: 10 };  // the map's centre (m) and pixels per metre
let frame = 0, timer = null;

function pathAt(track, t0, t1) {  // a track's positions with t0 <= t <= t1
  return track.p.filter((p) => p[0] >= t0 && p[0] <= t1).map((p) => [p[1], p[2]]);
}

function frameShapes(k, opts) {  // what frame k shows, in metres
  const f = D.frames[k], shapes = [], eps = 1e-6;
  f.ids.forEach((id, a) => {
    const track = D.tracks[id], color = track ? track.c : "#777777";
    if (track) {
      const past = pathAt(track, f.t - (D.num_hist - 1) * D.dt - eps, f.t + eps);
      if (past.length) {
        shapes.push({ kind: "line", pts: past, color, width: 2, alpha: 1 });
        shapes.push({ kind: "dot", pts: [past[past.length - 1]], color, alpha: 1 });
      }
      const future = opts.truth ? pathAt(track, f.t - eps, f.t + D.horizon + eps) : [];
      if (future.length) shapes.push({ kind: "line", pts: future, color: "#666666", width: 1, alpha: 1, dash: true });
    }
    if (opts.modes) {
      f.m[a].forEach((mode, m) => shapes.push(
        { kind: "line", pts: mode, color, width: 0.7, alpha: 0.15 + 0.6 * f.w[m] / f.w[0] }));
    }
    shapes.push({ kind: "line", pts: f.m[a][0], color, width: 2.5, alpha: 1 });
    if (opts.ellipses) {
      for (let s = 2; s < f.e[a].length; s += 3) {
        shapes.push({ kind: "ellipse", pts: [f.m[a][0][s]], axes: f.e[a][s], color, alpha: 0.12 });
      }
    }
  });
  if (f.r) shapes.push({ kind: "robot", pts: [f.r], color: "#000000", alpha: 1 });
  return shapes;
}

function trackAt(k, sx, sy, radius = 12) {  // the person drawn nearest the screen point sx, sy, if that near
  const f = D.frames[k], eps = 1e-6;
  let best = null, nearest = radius;
  f.ids.forEach((id, a) => {
    const track = D.tracks[id];
    const past = track ? pathAt(track, f.t - (D.num_hist - 1) * D.dt - eps, f.t + eps) : [];
    const seen = track ? track.p.filter((p) => p[0] <= f.t + eps) : [];
    const at = past.length ? past[past.length - 1] : f.m[a][0][0];
    const [x, y] = toScreen(at), d = Math.hypot(x - sx, y - sy);
    if (d < nearest) {
      nearest = d;
      best = { id, ago: seen.length ? f.t - seen[seen.length - 1][0] : null, mode: f.modes[0], weight: f.w[0] };
    }
  });
  return best;
}

function toScreen(p) {
  return [canvas.width / 2 + (p[0] - view.cx) * view.s, canvas.height / 2 - (p[1] - view.cy) * view.s];
}

function fit() {
  const [x0, x1, y0, y1] = D.bounds;
  view.cx = (x0 + x1) / 2;
  view.cy = (y0 + y1) / 2;
  view.s = 0.95 * Math.min(canvas.width / Math.max(x1 - x0, 1), canvas.height / Math.max(y1 - y0, 1));
}

function drawGrid() {  // a line every 1, 2, 5, 10, ... m: about 80 pixels apart
  const raw = 80 / view.s, mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((m) => m >= raw);
  const [x0, y1] = [view.cx - canvas.width / 2 / view.s, view.cy + canvas.height / 2 / view.s];
  const [x1, y0] = [view.cx + canvas.width / 2 / view.s, view.cy - canvas.height / 2 / view.s];
  ctx.strokeStyle = "#e4e4e4"; ctx.lineWidth = 1; ctx.fillStyle = "#999999"; ctx.setLineDash([]);
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
    const [sx] = toScreen([x, 0]);
    ctx.beginPath(); ctx.moveTo(sx, 0); ctx.lineTo(sx, canvas.height); ctx.stroke();
    if (sx > 40) ctx.fillText(x.toFixed(step < 1 ? 1 : 0) + " m", sx + 2, canvas.height - 4);  // clear of y's
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
    const [, sy] = toScreen([0, y]);
    ctx.beginPath(); ctx.moveTo(0, sy); ctx.lineTo(canvas.width, sy); ctx.stroke();
    if (sy < canvas.height - 16) ctx.fillText(y.toFixed(step < 1 ? 1 : 0) + " m", 2, sy - 2);  // clear of x's
  }
}

function drawWalls() {  // the static scene: a grey square per point, at least a pixel
  if (!el("walls").checked) return 0;
  const side = Math.max(1, 0.05 * view.s);
  ctx.globalAlpha = 1; ctx.fillStyle = "#a8a8a8";
  for (const p of D.walls) {
    const [x, y] = toScreen(p);
    if (x >= -side && y >= -side && x <= canvas.width + side && y <= canvas.height + side) {
      ctx.fillRect(x - side / 2, y - side / 2, side, side);
    }
  }
  return D.walls.length;
}

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  drawGrid();
  drawWalls();
  const opts = { modes: el("modes").checked, ellipses: el("ellipses").checked, truth: el("truth").checked };
  const shapes = frameShapes(frame, opts);
  for (const sh of shapes) {
    ctx.globalAlpha = sh.alpha; ctx.strokeStyle = sh.color; ctx.fillStyle = sh.color;
    const [x, y] = toScreen(sh.pts[0]);
    if (sh.kind === "line") {
      ctx.lineWidth = sh.width; ctx.setLineDash(sh.dash ? [5, 4] : []);
      ctx.beginPath(); ctx.moveTo(x, y);
      for (const p of sh.pts.slice(1)) ctx.lineTo(...toScreen(p));
      ctx.stroke();
    } else if (sh.kind === "dot") {
      ctx.beginPath(); ctx.arc(x, y, 4, 0, 2 * Math.PI); ctx.fill();
    } else if (sh.kind === "ellipse") {
      ctx.beginPath();
      const [rx, ry] = [Math.max(sh.axes[0] * view.s, 0.5), Math.max(sh.axes[1] * view.s, 0.5)];
      ctx.ellipse(x, y, rx, ry, -sh.axes[2], 0, 2 * Math.PI);  // y up on the map, down on the screen
      ctx.fill();
    } else if (sh.kind === "robot") {
      ctx.fillRect(x - 5, y - 5, 10, 10);
    }
  }
  ctx.globalAlpha = 1; ctx.setLineDash([]);
  const f = D.frames[frame];
  el("label").textContent = `${D.name}  t = ${f.t.toFixed(2)} s  ${f.ids.length} track(s)  ` +
    `prediction ${frame + 1} / ${D.frames.length}`;
  el("slider").value = String(frame);
  return shapes.length;
}

function show(k) {
  frame = Math.max(0, Math.min(D.frames.length - 1, k));
  draw();
  if (typeof history !== "undefined" && history.replaceState) history.replaceState(null, "", "#" + (frame + 1));
}

function play() {
  if (timer !== null) { clearTimeout(timer); timer = null; el("play").textContent = "play"; return; }
  el("play").textContent = "pause";
  const tick = () => {
    if (frame + 1 >= D.frames.length) { timer = null; el("play").textContent = "play"; return; }
    const gap = (D.frames[frame + 1].t - D.frames[frame].t) * 1000 / Number(el("speed").value);
    show(frame + 1);
    timer = setTimeout(tick, Math.max(30, gap));
  };
  timer = setTimeout(tick, 0);
}

function resize() {
  canvas.width = canvas.clientWidth || 900;
  canvas.height = canvas.clientHeight || 600;
}

function init() {
  resize(); fit();
  el("slider").max = String(D.frames.length - 1);
  el("slider").addEventListener("input", (e) => show(Number(e.target.value)));
  el("play").addEventListener("click", play);
  el("fit").addEventListener("click", () => { fit(); draw(); });
  for (const id of ["modes", "ellipses", "truth", "walls"]) el(id).addEventListener("change", draw);
  if (!D.walls.length) {  // no static scene: no box or key for it
    el("walls-box").style.display = "none";
    el("walls-key").style.display = "none";
  }
  window.addEventListener("resize", () => { resize(); draw(); });
  window.addEventListener("keydown", (e) => {
    if (e.key === "ArrowRight") show(frame + 1);
    else if (e.key === "ArrowLeft") show(frame - 1);
    else if (e.key === " ") { e.preventDefault(); play(); }
  });
  canvas.addEventListener("wheel", (e) => {  // zoom about the pointer
    e.preventDefault();
    const before = [view.cx + (e.offsetX - canvas.width / 2) / view.s,
                    view.cy - (e.offsetY - canvas.height / 2) / view.s];
    view.s *= Math.exp(-e.deltaY * 0.001);
    view.cx = before[0] - (e.offsetX - canvas.width / 2) / view.s;
    view.cy = before[1] + (e.offsetY - canvas.height / 2) / view.s;
    draw();
  }, { passive: false });
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { drag = null; });
  canvas.addEventListener("mousemove", (e) => {  // who is under the pointer
    const who = drag ? null : trackAt(frame, e.offsetX, e.offsetY), tip = el("tip");
    tip.style.display = who ? "block" : "none";
    if (!who) return;
    tip.style.left = `${e.clientX + 12}px`; tip.style.top = `${e.clientY + 12}px`;
    tip.textContent = `track ${who.id}: ` + (who.ago === null ? "not seen yet" : who.ago < 1e-6 ? "seen now" :
      `last seen ${who.ago.toFixed(1)} s ago`) + `; most likely mode ${who.mode} (weight ${who.weight.toFixed(2)})`;
  });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    view.cx -= (e.clientX - drag[0]) / view.s; view.cy += (e.clientY - drag[1]) / view.s;
    drag = [e.clientX, e.clientY]; draw();
  });
  const asked = typeof location !== "undefined" ? /^#(\d+)$/.exec(location.hash) : null;  // #N: prediction N
  if (D.frames.length) show(asked ? Number(asked[1]) - 1 : 0);
}

globalThis.hstReplay = { D, frameShapes, draw, drawWalls, show, toScreen, trackAt, view };
init();
</script>
</body></html>
"""
