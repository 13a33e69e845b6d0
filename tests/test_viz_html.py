"""hst replay --html: the page's data are the replay's predictions, and its script draws them (run in Node
where there is one)."""

import json
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.viz_html import ellipse_axes


def page_data(path):
    text = path.read_text(encoding="utf-8")
    start = text.index('<script id="data" type="application/json">') + len('<script id="data" type="application/json">')
    return json.loads(text[start:text.index("</script>", start)].replace("<\\/", "</"))


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 5.0), st.floats(0.01, 5.0), st.floats(-3.1, 3.1))
def test_an_ellipse_gives_back_its_covariance(major, minor, angle):
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    a, b = max(major, minor), min(major, minor)
    cov = rot @ np.diag([a * a, b * b]) @ rot.T
    got = ellipse_axes(cov)
    assert got[0] == pytest.approx(a, rel=1e-6) and got[1] == pytest.approx(b, rel=1e-5, abs=1e-7)
    c2, s2 = np.cos(got[2]), np.sin(got[2])
    rot2 = np.array([[c2, -s2], [s2, c2]])
    np.testing.assert_allclose(rot2 @ np.diag([got[0] ** 2, got[1] ** 2]) @ rot2.T, cov, atol=1e-9 + 1e-6 * a * a)


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """A replay of a small scene with the robot's path and walls (one along y = 3 m, a point 500 m off), its page of
    at most 5 predictions of 3 modes."""
    from hstorch.cli import main
    from hstorch.data.synthetic import make_demo_recording

    tmp = tmp_path_factory.mktemp("html")
    rec = make_demo_recording(num_agents=4, num_steps=14, seed=1)
    t = rec.tracks["timestamp"]
    rec.meta = {**(rec.meta or {}), "robot": {"timestamp": [float(t.min()), float(t.max())], "x": [-3.0, 5.0],
                                             "y": [1.0, 1.0]},
                "scene_points": {"x": [*np.arange(-1.0, 15.0, 0.25).tolist(), 500.0], "y": [3.0] * 64 + [500.0]}}
    rec.to_parquet(tmp / "rec.parquet")
    out = tmp / "replay"
    assert main(["replay", "--recording", str(tmp / "rec.parquet"), "--pretrained", "eth_ucy-zara1", "--out",
                 str(out), "--gif-frames", "0", "--html", "--html-frames", "5", "--modes", "3"]) == 0
    return rec, out


def test_the_page_holds_the_predictions_of_the_replay(replayed):
    from hstorch.data.readers import read_recording

    rec, out = replayed
    table = pd.read_parquet(out / "predictions.parquet")
    data = page_data(out / "replay.html")
    times = sorted(table["timestamp"].unique())
    assert len(data["frames"]) == 5 and [f["t"] for f in data["frames"]] == pytest.approx(
        [times[i] for i in np.linspace(0, len(times) - 1, 5).astype(int)])  # evenly spaced, first and last
    assert data["num_hist"] == 8 and data["dt"] == pytest.approx(0.4) and data["horizon"] == pytest.approx(4.8)
    read = read_recording(out.parent / "rec.parquet")
    for agent, g in read.tracks.groupby("agent_id"):  # every track's whole path
        np.testing.assert_allclose(data["tracks"][str(agent)]["p"], g[["timestamp", "x", "y"]].to_numpy(), atol=1e-3)
    for f in data["frames"]:
        rows = table[np.isclose(table["timestamp"], f["t"])]
        assert sorted(f["ids"]) == sorted(map(str, rows["agent_id"].unique()))
        assert len(f["modes"]) == 3 and set(f["modes"]) == set(rows["mode"])  # --modes 3: the table's modes
        w = rows.drop_duplicates("mode").set_index("mode")["weight"]
        assert f["w"] == pytest.approx([w[m] for m in f["modes"]], abs=1e-5) and f["w"] == sorted(f["w"], reverse=True)
        for a, agent in enumerate(f["ids"]):
            mine = rows[rows["agent_id"].astype(str) == agent]
            for k, m in enumerate(f["modes"]):
                xy = mine[mine["mode"] == m].sort_values("step")[["mean_x", "mean_y"]].to_numpy()
                np.testing.assert_allclose(f["m"][a][k], xy, atol=1e-3)
            best = mine[mine["most_likely"]].sort_values("step")
            cov = np.stack([best[["cov_xx", "cov_xy"]].to_numpy(), best[["cov_xy", "cov_yy"]].to_numpy()], 1)
            np.testing.assert_allclose(f["e"][a], ellipse_axes(cov), atol=2e-3)
        robot = np.interp(f["t"], rec.meta["robot"]["timestamp"], rec.meta["robot"]["x"])
        assert f["r"] == pytest.approx([robot, 1.0], abs=1e-3)


def test_the_page_holds_the_walls_near_the_people(replayed, tmp_path):
    """The static scene near where people were goes on the page (a point 500 m off does not); a recording
    without one gives none."""
    from hstorch.viz_html import write_replay_html

    rec, out = replayed
    data = page_data(out / "replay.html")
    walls = np.asarray(data["walls"])
    np.testing.assert_allclose(walls, np.stack([np.arange(-1.0, 15.0, 0.25), np.full(64, 3.0)], -1), atol=0.03)
    bare = rec.__class__(rec.tracks, rec.dt, name="bare")
    assert page_data(write_replay_html(bare, data["frames"], tmp_path / "bare.html"))["walls"] == []


def test_a_replay_without_html_removes_an_earlier_page(replayed, tmp_path):
    from hstorch.cli import main

    _, out = replayed
    again = tmp_path / "again"
    shutil.copytree(out, again)
    assert main(["replay", "--recording", str(out.parent / "rec.parquet"), "--pretrained", "eth_ucy-zara1",
                 "--out", str(again), "--gif-frames", "0"]) == 0
    assert not (again / "replay.html").exists()


NODE_HARNESS = r"""
const fs = require("fs"), vm = require("vm");
const html = fs.readFileSync(process.argv[2], "utf8");
const scripts = [...html.matchAll(/<script([^>]*)>([\s\S]*?)<\/script>/g)];
const data = scripts.find((m) => m[1].includes('id="data"'))[2];
const code = scripts.find((m) => !m[1].includes("id=")) [2];
const calls = [];
const ctx = new Proxy({}, { get: (t, k) => (k in t ? t[k] : (...a) => calls.push([k, ...a])),
                            set: (t, k, v) => { t[k] = v; return true; } });
const elements = {};
const element = (id) => elements[id] || (elements[id] = {
  id, textContent: id === "data" ? data : "", value: "1", checked: true, max: "", clientWidth: 800, clientHeight: 600,
  width: 0, height: 0, style: {}, addEventListener: () => {}, getContext: () => ctx });
const addresses = [];
const sandbox = { document: { getElementById: element }, window: { addEventListener: () => {} }, setTimeout,
                  clearTimeout, console, location: { hash: "#3" },
                  history: { replaceState: (s, t, url) => addresses.push(url) } };
sandbox.globalThis = sandbox;
vm.createContext(sandbox);
vm.runInContext(code, sandbox);
const R = sandbox.hstReplay;
const out = { frames: [], opened: elements.label.textContent, addresses };
for (let k = 0; k < R.D.frames.length; k++) {
  calls.length = 0;
  R.show(k);
  out.frames.push({ all: R.frameShapes(k, { modes: true, ellipses: true, truth: true }),
                    bare: R.frameShapes(k, { modes: false, ellipses: false, truth: false }),
                    strokes: calls.filter((c) => c[0] === "stroke").length,
                    fills: calls.filter((c) => c[0] === "fill" || c[0] === "fillRect").length,
                    label: elements.label.textContent });
}
out.screen = R.toScreen([R.view.cx, R.view.cy]);
out.view = { cx: R.view.cx, cy: R.view.cy, s: R.view.s };
calls.length = 0;
out.walls = [R.drawWalls(), calls.filter((c) => c[0] === "fillRect").map((c) => c.slice(1))];
elements.walls.checked = false;
calls.length = 0;
out.wallsOff = [R.drawWalls(), calls.filter((c) => c[0] === "fillRect").length];
out.hover = R.D.frames.map((f, k) => f.ids.map((id) => {  // a pointer 3 px off each person drawn, and far off
  const track = R.D.tracks[id], past = track.p.filter((p) => p[0] <= f.t + 1e-6 && p[0] >= f.t - 2.8 - 1e-6);
  if (!past.length) return null;
  const [x, y] = R.toScreen([past[past.length - 1][1], past[past.length - 1][2]]);
  return [id, R.trackAt(k, x + 3, y - 2), R.trackAt(k, x + 300, y + 300)];
}));
console.log(JSON.stringify(out));
"""


@pytest.mark.skipif(shutil.which("node") is None, reason="no node here: the page's script is not run")
def test_the_pages_script_draws_each_prediction(replayed, tmp_path):
    """The page's own script, run in Node with a stand-in for the browser: each frame draws every track's
    history over the model's 8 steps, what it did next, its 3 modes (opacity by weight), the most likely
    one thick with ellipses at steps 3, 6, 9 and 12, and the robot; the toggles leave them out; #N in the
    address opens prediction N, and the address follows the frame shown."""
    _, out = replayed
    harness = tmp_path / "harness.js"
    harness.write_text(NODE_HARNESS)
    run = subprocess.run(["node", str(harness), str(out / "replay.html")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    drawn = json.loads(run.stdout)
    data = page_data(out / "replay.html")
    assert drawn["screen"] == [400, 300]  # the view's centre at the canvas' centre
    for f, got in zip(data["frames"], drawn["frames"], strict=True):
        shapes, A = got["all"], len(f["ids"])
        lines = [s for s in shapes if s["kind"] == "line"]
        thick = [s for s in lines if s["width"] == 2.5]
        assert [s["pts"] for s in thick] == [f["m"][a][0] for a in range(A)]  # the most likely mode, each track
        thin = [s for s in lines if s["width"] == 0.7]
        assert len(thin) == 3 * A
        assert [s["alpha"] for s in thin[:3]] == pytest.approx([0.15 + 0.6 * w / f["w"][0] for w in f["w"]])
        ellipses = [s for s in shapes if s["kind"] == "ellipse"]
        assert [s["pts"][0] for s in ellipses] == [f["m"][a][0][s] for a in range(A) for s in (2, 5, 8, 11)]
        for agent in f["ids"]:  # the history: the track's positions over the last 8 steps
            p = np.asarray(data["tracks"][agent]["p"])
            past = p[(p[:, 0] <= f["t"] + 1e-6) & (p[:, 0] >= f["t"] - 7 * 0.4 - 1e-6), 1:]
            hist = [s for s in lines if s["width"] == 2 and s["color"] == data["tracks"][agent]["c"]]
            assert any(np.allclose(s["pts"], past) for s in hist)
        assert sum(s["kind"] == "robot" for s in shapes) == 1 and shapes[-1]["pts"][0] == f["r"]
        assert len(got["bare"]) < len(shapes)
        assert not any(s["kind"] == "ellipse" or s.get("dash") or s.get("width") == 0.7 for s in got["bare"])
        assert got["strokes"] >= len(lines) and got["fills"] >= len(ellipses) + 1
        assert f"{len(f['ids'])} track(s)" in got["label"] and f"{f['t']:.2f} s" in got["label"]
    for f, hovers in zip(data["frames"], drawn["hover"], strict=True):  # a pointer on a person names them
        for agent, near, far in filter(None, hovers):
            p = np.asarray(data["tracks"][agent]["p"])
            seen = p[p[:, 0] <= f["t"] + 1e-6]
            if near["id"] == agent:  # (or another drawn within 3 px of them)
                assert near["ago"] == pytest.approx(f["t"] - seen[-1, 0], abs=1e-6) and near["mode"] == f["modes"][0]
            assert far is None
        assert any(near["id"] == agent for agent, near, _ in filter(None, hovers))
    # the walls: a grey square at each point on the canvas (800 x 600), none with the box unchecked
    v, walls = drawn["view"], np.asarray(data["walls"])
    sx, sy = 400 + (walls[:, 0] - v["cx"]) * v["s"], 300 - (walls[:, 1] - v["cy"]) * v["s"]
    side = max(1.0, 0.05 * v["s"])
    seen = (sx >= -side) & (sy >= -side) & (sx <= 800 + side) & (sy <= 600 + side)
    count, rects = drawn["walls"]
    assert count == len(walls) and 0 < seen.sum() == len(rects)
    np.testing.assert_allclose(np.asarray(rects)[:, :2] + side / 2, np.stack([sx, sy], -1)[seen], atol=1e-6)
    assert drawn["wallsOff"] == [0, 0]
    assert "prediction 3 / 5" in drawn["opened"]  # #3 in the address
    assert drawn["addresses"] == ["#3", "#1", "#2", "#3", "#4", "#5"]  # the address follows the slider
