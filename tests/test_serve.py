"""hst serve: the Predictor behind a JSON-lines protocol (stdin/stdout or TCP)."""

import io
import json
import socket
import threading

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch import create_model
from hstorch.cli import main
from hstorch.deploy.predictor import Predictor
from hstorch.deploy.serve import forecast_message, serve_lines, tcp_server

# person 8's head yaw reaches models that do not read it: the Predictor says so once, as it should
pytestmark = pytest.mark.filterwarnings("ignore:this model reads position")


def predictor(modes: int = 20) -> Predictor:
    return Predictor(create_model("constant-velocity-sampled", num_modes=modes), dt=0.4, num_hist=8, num_future=12)


def frames(n: int = 5) -> list[dict]:
    """Two people walking, one frame every 0.4 s."""
    return [{"timestamp": 0.4 * k, "detections": {"7": [0.5 * k, 0.0], "8": {"position": [3.0, 1.0 + 0.3 * k],
                                                                            "head_yaw": 1.57}}} for k in range(n)]


def answers(p: Predictor, lines: list[str], **kw) -> list[dict]:
    out: list[str] = []
    serve_lines(p, lines, out.append, **kw)
    assert all(o.endswith("\n") and "\n" not in o[:-1] for o in out)  # one line each
    return [json.loads(o) for o in out]


def test_each_frame_gets_the_predictors_own_forecast():
    got = answers(predictor(), [json.dumps(f) for f in frames()])
    ref = predictor()
    for f in frames():
        ref.update(f["timestamp"], {k: v if isinstance(v, list) else v["position"] for k, v in f["detections"].items()})
    want = ref.predict()
    last = got[-1]
    assert [a["line"] for a in got] == [1, 2, 3, 4, 5] and last["timestamp"] == pytest.approx(1.6)
    assert set(last["tracks"]) == {"7", "8"} and last["ms"] >= 0
    np.testing.assert_allclose(last["times"], want.times, atol=1e-4)
    np.testing.assert_allclose(last["weights"], want.weights, atol=1e-4)
    for a, track in enumerate(want.track_ids):
        t = last["tracks"][str(track)]
        np.testing.assert_allclose(t["means"], want.means[a], atol=1e-4)  # [F, M, 2]
        np.testing.assert_allclose(t["most_likely"], want.most_likely[a], atol=1e-4)
        cov = np.asarray(t["cov"])  # [F, M, 3]: xx, xy, yy
        np.testing.assert_allclose(cov, want.covariances[a].reshape(12, 20, 4)[..., [0, 1, 3]], atol=1e-4)


def test_bad_lines_are_answered_with_their_error_and_change_nothing():
    good = [json.dumps(f) for f in frames(3)]
    bad = ["not json", "[1, 2]", json.dumps({"timestamp": 0.9, "detections": {"7": [1, 0]}, "speed": 3}),
           json.dumps({"detections": {}}), json.dumps({"timestamp": True}),
           json.dumps({"timestamp": 0.1, "detections": {}}),  # back in time
           json.dumps({"timestamp": 0.9, "detections": {"7": [None, 0.0]}}),  # a NaN position
           json.dumps({"timestamp": 0.9, "detections": {"7": {"position": [1, 0], "pose": 1}}}),
           json.dumps({"timestamp": 0.9, "detections": {"7": {"head_yaw": 1}}}),
           json.dumps({"timestamp": 0.9, "detections": {"7": ["a", 0]}}),
           json.dumps({"timestamp": 0.9, "detections": [[1, 0]]}),
           json.dumps({"timestamp": 0.9, "detections": {"7": [1, 0]}, "robot_pose": [0, 0]}),
           '{"timestamp": 0.9, "detections": {"7": [1, 0], "7": [2, 0]}}', ""]
    got = answers(predictor(), good[:2] + bad + good[2:])
    errors = [a for a in got if "error" in a]
    assert len(errors) == len(bad) - 1  # the blank line gets no answer
    said = [e["error"] for e in errors]
    for i, match in enumerate(["not JSON", "a line must be a JSON object, got list", "unknown field(s) 'speed'",
                               "no 'timestamp'", "'timestamp' must be a number", "time went backwards",
                               "position", "unknown field(s) 'pose'", "no 'position'", "numbers expected",
                               "'detections' must be an object", "robot_pose must be a finite",
                               "'7' appears twice in one object"]):
        assert match in said[i], (match, said[i])
    assert errors[0]["line"] == 3 and errors[5]["timestamp"] == 0.1
    # the state is as if the bad lines had never come: the last forecast is the one of the good frames alone
    assert got[-1]["tracks"] == answers(predictor(), good)[-1]["tracks"]


def test_a_plan_is_scored_against_the_frames_forecast_and_a_bad_one_changes_nothing():
    lines = [json.dumps(f) for f in frames(3)]  # at 0.8 s: person 7 at (1, 0) walking +x at 1.25 m/s
    path = [[2.0, 0.0]] * 12  # standing in 7's way
    last = {**frames(3)[-1], "plan": {"path": path, "radius": 0.5}}
    got = answers(predictor(), lines[:2] + [json.dumps(last)], modes=3, covariances=False)[-1]
    ref = predictor()
    for f in frames(3):
        ref.update(f["timestamp"], {k: v if isinstance(v, list) else v["position"] for k, v in f["detections"].items()})
    want = ref.predict().collision_probability(np.asarray(path), 0.5)  # every mode, whatever --modes
    c = got["collision"]
    assert c["radius"] == 0.5 and set(c["tracks"]) == {"7", "8"}
    np.testing.assert_allclose(c["anyone"], want.anyone, atol=1e-6)
    np.testing.assert_allclose(c["tracks"]["7"], want.per_track[0], atol=1e-6)
    assert c["worst"] == pytest.approx(want.worst, abs=1e-6) and c["worst"] > 0.5
    # candidates at the planner's own times, the second plan ending before the forecast does: nulls there
    plans = {"path": [[[2.0, 0.0], [2.0, 0.0]], [[2.0, 5.0], [2.0, 5.0]]], "radius": 0.5, "times": [0.8, 2.0]}
    two = answers(predictor(), lines[:2] + [json.dumps({**frames(3)[-1], "plan": plans})])[-1]["collision"]
    assert len(two["anyone"]) == 2 and len(two["tracks"]["7"]) == 2 and len(two["worst"]) == 2
    assert two["anyone"][0][:3] == pytest.approx(c["anyone"][:3], abs=1e-6) and two["anyone"][0][3] is None
    assert two["worst"][1] < 1e-3 < two["worst"][0]
    bad = [{"path": path}, {"path": path, "radius": -1}, {"path": path, "radius": 0.5, "speed": 1},
           {"path": [[0.0, 0.0]] * 5, "radius": 0.5}, {"path": [[0, 0], [1, 0]], "radius": 0.5, "times": [2, 1]},
           [1, 2]]
    said = [a.get("error", "") for a in answers(predictor(), lines[:2] + [json.dumps({**frames(3)[-1], "plan": b})
                                                                          for b in bad] + lines[2:])[2:-1]]
    for i, match in enumerate(["plan: no 'radius'", "'radius' must be a positive number", "unknown field(s) 'speed'",
                               "[12, 2]", "increasing", "'plan' must be an object"]):
        assert match in said[i], (match, said[i])
    # none of the bad lines added its frame: the good frame at the same time is taken after them
    assert "error" not in answers(predictor(), lines[:2] + [json.dumps({**frames(3)[-1], "plan": bad[0]})]
                                  + lines[2:])[-1]
    assert "error" in answers(predictor(), lines[:2] + [json.dumps({**frames(3)[-1], "plan": {"path": path, "radius":
                              0.5}, "predict": False})])[-1]


def test_a_forecast_json_cannot_hold_is_an_error_not_a_null():
    """A model that predicts NaN: the line is answered with an error (orjson would write NaN as null)."""
    cv = create_model("constant-velocity")

    class Broken:
        num_modes = 1

        def forecast(self, batch):
            p = cv.forecast(batch)
            p.means[:] = float("nan")
            return p

    got = answers(Predictor(Broken(), dt=0.4, num_hist=8, num_future=12),
                  [json.dumps({"timestamp": 0.0, "detections": {"7": [0, 0]}})])
    assert got == [{"line": 1, "timestamp": 0.0, "error": "the forecast holds a value that is not finite"}]


def test_fewer_modes_no_covariances_and_a_reset():
    lines = [json.dumps(f) for f in frames(3)]
    full = answers(predictor(), lines)[-1]
    few = answers(predictor(), lines, modes=3, covariances=False)[-1]
    w = np.asarray(full["weights"])
    keep = np.sort(np.argsort(-w, kind="stable")[:3])
    assert few["weights"] == [full["weights"][k] for k in keep]
    assert "cov" not in few["tracks"]["7"]
    np.testing.assert_allclose(few["tracks"]["7"]["means"], np.asarray(full["tracks"]["7"]["means"])[:, keep])
    got = answers(predictor(), lines + [json.dumps({"reset": True})] + lines[:1])  # back to t = 0 after a reset
    assert got[3]["reset"] is True and "error" not in got[4] and got[4]["timestamp"] == 0.0
    p = predictor()
    p.update(0.0, {"7": (0.0, 0.0)})
    assert forecast_message(p.predict(), modes=50)["weights"].tolist() == pytest.approx([0.05] * 20)  # K above M


def test_two_clients_at_once_are_both_answered():
    server = tcp_server(predictor, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.server_address[1]
        with socket.create_connection(("127.0.0.1", port), timeout=20) as one, \
                socket.create_connection(("127.0.0.1", port), timeout=20) as two:
            one.sendall((json.dumps(frames(1)[0]) + "\n").encode())  # the first stays connected ...
            first = json.loads(one.makefile().readline())
            two.sendall((json.dumps(frames(1)[0]) + "\n").encode())  # ... and the second is answered meanwhile
            second = json.loads(two.makefile().readline())
        assert first["tracks"] == second["tracks"] and first["line"] == second["line"] == 1
    finally:
        server.shutdown()
        server.server_close()


def test_tcp_connections_each_get_their_own_tracks():
    server = tcp_server(predictor, "127.0.0.1", 0, modes=1, covariances=False)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.server_address[1]
        for _ in range(2):  # the second connection starts at t = 0 again: no "time went backwards"
            with socket.create_connection(("127.0.0.1", port), timeout=20) as s:
                s.sendall(("\n".join(json.dumps(f) for f in frames(2)) + "\n").encode())
                s.shutdown(socket.SHUT_WR)
                got = [json.loads(line) for line in s.makefile().read().splitlines()]
            assert [a["line"] for a in got] == [1, 2] and all("error" not in a for a in got)
            assert len(got[1]["weights"]) == 1 and set(got[1]["tracks"]) == {"7", "8"}
    finally:
        server.shutdown()
        server.server_close()


def test_hst_serve_on_stdin(monkeypatch, capsys):
    lines = [json.dumps(f) for f in frames(3)] + ["oops"]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(lines) + "\n"))
    assert main(["serve", "--pretrained", "eth_ucy-zara1", "--modes", "2", "--no-cov"]) == 0
    out = capsys.readouterr()
    got = [json.loads(line) for line in out.out.splitlines()]
    assert len(got) == 4 and "error" in got[3] and len(got[2]["weights"]) == 2
    assert np.asarray(got[2]["tracks"]["8"]["means"]).shape == (12, 2, 2)
    assert "1 line answered with an error" in out.err
    with pytest.raises(SystemExit, match="pass exactly one of --checkpoint, --pretrained or --aoti"):
        main(["serve"])


BAD = ["{", "null", json.dumps({"timestamp": "soon", "detections": {}}),
       json.dumps({"timestamp": 99.0, "detections": {"7": [float("nan"), 0]}}),
       json.dumps({"timestamp": 99.0, "detections": {"7": [1, 2, 3]}}),
       json.dumps({"timestamp": 99.0, "detections": {"7": {"position": [1, 0], "keypoints": [[0, 0]]}}}),
       json.dumps({"timestamp": -1.0, "detections": {"7": [0, 0]}}),
       json.dumps({"timestamp": 99.0, "detections": {"7": [0, 0]}, "robot_position": [0, 0], "robot_pose": [0, 0, 0]}),
       json.dumps({"timestamp": 99.0, "detections": {"7": [0, 0]}, "extra": 1})]


@settings(max_examples=25, deadline=None)
@given(st.lists(st.sampled_from(BAD), max_size=12), st.randoms(use_true_random=False))
def test_any_bad_lines_among_the_good_ones_leave_the_forecast_of_the_good_ones(bad, rnd):
    good = [json.dumps(f) for f in frames(4)]
    mixed = list(good)
    for line in bad:  # each bad line somewhere after the first good one (before it, time -1 would be fine)
        mixed.insert(rnd.randint(1, len(mixed)), line)
    got = answers(predictor(), mixed)
    assert sum("error" in a for a in got) == len(bad)
    ok = [a for a in got if "error" not in a]
    assert len(ok) == len(good) and ok[-1]["tracks"] == answers(predictor(), good)[-1]["tracks"]


def test_keypoints_and_head_yaw_reach_a_model_that_reads_them():
    """A frame's keypoints (null where a joint was not seen) and head yaw arrive as the Predictor's own
    update() would take them: the same forecast as a Predictor fed the arrays directly."""
    from hstorch.models.hst import PRESETS, HumanSceneTransformer

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0,
                                     features=["position", "keypoints", "head_yaw"])
    model = HumanSceneTransformer(cfg).eval()
    rng = np.random.default_rng(0)
    served, direct = (Predictor(model, dt=0.4) for _ in range(2))
    lines = []
    for k in range(6):
        kp = rng.normal(0, 0.3, (33, 3))
        kp[::4] = np.nan  # joints not seen
        det = {"position": [0.4 * k, 1.0], "keypoints": [[None if np.isnan(v) else float(v) for v in joint]
                                                          for joint in kp], "head_yaw": 0.1 * k}
        lines.append(json.dumps({"timestamp": 0.4 * k, "detections": {"p": det, "q": [2.0, 0.3 * k]}}))
        direct.update(0.4 * k, {"p": {"position": (0.4 * k, 1.0), "keypoints": kp, "head_yaw": 0.1 * k},
                                "q": (2.0, 0.3 * k)})
    got = answers(served, lines)
    assert all("error" not in a for a in got)
    want = direct.predict()
    np.testing.assert_allclose(got[-1]["tracks"]["p"]["means"], want.means[want.track_ids.index("p")], atol=1e-4)
    assert direct.history()[2] is not None and np.isfinite(direct.history()[2]).any()  # the poses were kept


def test_hst_serve_on_a_port():
    """The command as a robot starts it: a free port, printed; two connections one after the other, each
    with its own tracks (the second starts at t = 0 again); stopped by a signal."""
    import re
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "hstorch.cli", "serve", "--pretrained", "eth_ucy-zara1", "--port", "0",
                          "--modes", "1", "--no-cov"], stderr=subprocess.PIPE, text=True)
    try:
        said = p.stderr.readline()
        port = int(re.search(r"listening on 127\.0\.0\.1:(\d+)", said).group(1))
        for _ in range(2):
            with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
                s.sendall(("\n".join(json.dumps(f) for f in frames(2)) + "\n").encode())
                s.shutdown(socket.SHUT_WR)
                got = [json.loads(line) for line in s.makefile().read().splitlines()]
            assert [a["line"] for a in got] == [1, 2] and all("error" not in a for a in got), got
    finally:
        p.terminate()
        p.wait(timeout=30)
        p.stderr.close()


def test_scene_points_lines_set_a_scene_models_walls():
    """A model that reads static scene points: a frame before them is answered with what is missing, a
    scene_points line sets them (answered with their number), the forecasts then equal a Predictor given
    them directly; bad points, or points on a frame's line, are errors that change nothing."""
    from hstorch.models.hst import PRESETS, HumanSceneTransformer

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity",
                                     scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    model = HumanSceneTransformer(cfg).eval()
    walls = [[x, 3.0] for x in np.linspace(-2, 8, 11).tolist()]
    served, direct = Predictor(model, dt=0.4), Predictor(model, dt=0.4, scene_points=walls)
    f = [json.dumps(x) for x in frames(3)]
    both = json.dumps({"scene_points": walls, **frames(4)[3]})  # points and a frame on one line
    got = answers(served, [f[0], json.dumps({"scene_points": walls}), f[1], json.dumps({"scene_points": [[0, 0, 1]]}),
                           both, f[2]])
    assert "reads static scene points" in got[0]["error"]
    assert got[1] == {"line": 2, "scene_points": 11}
    assert "[P, 2]" in got[3]["error"] and "holds no frame" in got[4]["error"]
    for k in range(3):
        direct.update(0.4 * k, {"7": (0.5 * k, 0.0), "8": (3.0, 1.0 + 0.3 * k)})
    want = direct.predict()
    np.testing.assert_allclose(got[5]["tracks"]["7"]["means"], want.means[want.track_ids.index("7")], atol=1e-4)
    assert answers(served, [json.dumps({"scene_points": None})]) == [{"line": 1, "scene_points": 0}]
    assert "reads no scene points" in answers(predictor(), [json.dumps({"scene_points": walls})])[0]["error"]


def test_hst_serve_and_replay_take_a_scene_points_file(tmp_path, monkeypatch, capsys):
    """--scene-points (a table or a map's YAML) and --scene-radius: hst serve answers with the forecast of
    a Predictor given those points; hst replay hands them to the model in place of the recording's own;
    a model that reads none is refused."""
    import pandas as pd

    from hstorch.data.schema import Recording
    from hstorch.deploy.replay import replay
    from hstorch.models.hst import PRESETS, HumanSceneTransformer
    from hstorch.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity",
                                     scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    model = HumanSceneTransformer(cfg).eval()
    save_checkpoint(tmp_path / "ck", model, {"dt": 0.4})
    walls = np.stack([np.linspace(-2.0, 8.0, 11), np.full(11, 3.0)], 1)
    far = walls + [80.0, 0.0]
    pd.DataFrame({"x": np.r_[walls[:, 0], far[:, 0]], "y": np.r_[walls[:, 1], far[:, 1]]}).to_csv(
        tmp_path / "walls.csv", index=False)
    lines = [json.dumps(f) for f in frames(4)]
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(lines) + "\n"))
    assert main(["serve", "--checkpoint", str(tmp_path / "ck"), "--scene-points", str(tmp_path / "walls.csv"),
                 "--scene-radius", "20"]) == 0
    out = capsys.readouterr()
    got = [json.loads(line) for line in out.out.splitlines()]
    assert "reads static scene points" not in out.err
    want = answers(Predictor(model, dt=0.4, scene_points=walls), lines)  # the far ones beyond 20 m
    assert got[-1]["tracks"] == want[-1]["tracks"]
    assert got[-1]["tracks"] != answers(Predictor(model, dt=0.4, scene_points=walls + [0.0, 1.0]), lines)[-1]["tracks"]
    monkeypatch.setattr("sys.stdin", io.StringIO(lines[0] + "\n"))  # no points yet: said at the start
    assert main(["serve", "--checkpoint", str(tmp_path / "ck")]) == 0
    out = capsys.readouterr()
    assert "give --scene-points FILE, or send a {\"scene_points\"" in out.err
    assert "reads static scene points" in json.loads(out.out)["error"]
    with pytest.raises(SystemExit, match="--scene-points: this model reads no scene points"):
        main(["serve", "--pretrained", "eth_ucy-zara1", "--scene-points", str(tmp_path / "walls.csv")])
    with pytest.raises(SystemExit, match="hst serve: --scene-points .*none.csv: no such file"):
        main(["serve", "--checkpoint", str(tmp_path / "ck"), "--scene-points", str(tmp_path / "none.csv")])
    # replay: the file's points in place of the recording's
    rows = [(0.4 * k, k, i, 0.5 * i + 0.4 * k, 1.0 - 0.1 * i * k) for k in range(8) for i in range(2)]
    table = pd.DataFrame(rows, columns=["timestamp", "frame", "agent_id", "x", "y"])
    Recording(table, dt=0.4, name="hall", meta={"scene_points": {"x": [0.0], "y": [9.0]}}).to_parquet(
        tmp_path / "hall.parquet")
    assert main(["replay", "--recording", str(tmp_path / "hall.parquet"), "--checkpoint", str(tmp_path / "ck"),
                 "--scene-points", str(tmp_path / "walls.csv"), "--out", str(tmp_path / "r"), "--gif-frames",
                 "0"]) == 0
    assert "22 scene points from" in capsys.readouterr().out
    walled = Recording(table, dt=0.4, name="hall", meta={"scene_points": {"x": list(np.r_[walls[:, 0], far[:, 0]]),
                                                                          "y": list(np.r_[walls[:, 1], far[:, 1]])}})
    by_hand = replay(walled, Predictor(model, dt=0.4), tmp_path / "r2", gif_frames=0, progress=False)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "r" / "predictions.parquet"),
                                  pd.read_parquet(by_hand.predictions))
