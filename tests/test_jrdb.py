import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data import jrdb
from hstorch.data.schema import DataFormatError


def box(cx=1.0, cy=2.0, cz=-0.2, l=0.5, w=0.6, h=1.7, rot_z=0.3):  # noqa: E741
    return {"cx": cx, "cy": cy, "cz": cz, "l": l, "w": w, "h": h, "rot_z": rot_z}


def write(tmp_path, name, obj) -> str:
    p = tmp_path / name
    p.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return str(p)


def test_labels_3d_rows_and_errors(tmp_path):
    labels = {"labels": {
        "000001.pcd": [{"label_id": "pedestrian:3", "box": box(), "attributes": {"distance": 2.2, "num_points": 9},
                        "observation_angle": 1.0}],
        "000000.pcd": [{"label_id": "pedestrian:3", "box": box(cx=0.5)}, {"label_id": "pedestrian:10", "box": box()}],
    }}
    df = jrdb.read_labels_3d(write(tmp_path, "s.json", labels))
    assert df["frame"].tolist() == [0, 0, 1] and df["agent_id"].tolist()[2] == "pedestrian:3"
    assert df["agent_id"].tolist()[:2] == ["pedestrian:10", "pedestrian:3"]  # sorted as strings, as the authors
    assert df["cx"].tolist()[:2] == [1.0, 0.5] and df["distance"].iloc[2] == 2.2 and math.isnan(df["distance"].iloc[0])
    bad = {"labels": {"000002.pcd": [{"label_id": "car", "box": box()}]}}
    with pytest.raises(DataFormatError, match=r"bad\.json.*frame '000002.pcd', box 0: unknown label id 'car'"):
        jrdb.read_labels_3d(write(tmp_path, "bad.json", bad))
    bad = {"labels": {"7.pcd": [{"label_id": "pedestrian:1", "box": box(h=float("nan"))}]}}
    with pytest.raises(DataFormatError, match="box field 'h' is nan"):
        jrdb.read_labels_3d(write(tmp_path, "nan.json", bad))
    bad = {"labels": {"x.pcd": []}}
    with pytest.raises(DataFormatError, match="frame key 'x.pcd'"):
        jrdb.read_labels_3d(write(tmp_path, "key.json", bad))
    dup = {"labels": {"1.pcd": [{"label_id": "pedestrian:1", "box": box()}] * 2}}
    with pytest.raises(DataFormatError, match="twice in one frame"):
        jrdb.read_labels_3d(write(tmp_path, "dup.json", dup))
    with pytest.raises(DataFormatError, match=r"trunc\.json, line 1: not valid JSON"):
        jrdb.read_labels_3d(write(tmp_path, "trunc.json", '{"labels": {'))
    with pytest.raises(DataFormatError, match="a 'labels' object"):
        jrdb.read_labels_3d(write(tmp_path, "top.json", {"detections": {}}))


def test_detections_3d(tmp_path):
    det = {"detections": {"000004.pcd": [{"box": box(), "score": 0.9, "file_id": "x"}], "000001.pcd": []}}
    df = jrdb.read_detections_3d(write(tmp_path, "d.json", det))
    assert len(df) == 1 and df["frame"][0] == 4 and df["score"][0] == 0.9
    with pytest.raises(DataFormatError, match="score 'high' is not a number"):
        jrdb.read_detections_3d(write(tmp_path, "e.json", {"detections": {"1.pcd": [{"box": box(), "score": "high"}]}}))


def tracker_line(frame=0, track=1, x=0.5, y=1.2, z=4.0, l=0.6, h=1.7, w=0.5, score=0.8) -> str:  # noqa: E741
    return f"{frame} {track} Pedestrian 0 0 -1 -1 -1 -1 -1 {x} {y} {z} {l} {h} {w} 0.1 {score}"


def test_tracker_txt_columns_and_errors(tmp_path):
    p = tmp_path / "0003.txt"
    p.write_text("\n".join([tracker_line(), tracker_line(1, 1, z=4.5), "", tracker_line(1, 2)]) + "\n")
    df = jrdb.read_tracker_txt(p)
    assert len(df) == 3 and df["l"][0] == 0.6 and df["h"][0] == 1.7 and df["w"][0] == 0.5  # l, h, w
    assert df["score"].tolist() == [0.8] * 3
    p.write_text(tracker_line() + "\n" + tracker_line(1, 1, x="abc") + "\n")
    with pytest.raises(DataFormatError, match=r"0003\.txt, line 2, column 'x': 'abc' is not a number"):
        jrdb.read_tracker_txt(p)
    p.write_text("0 1 Pedestrian 0 0\n")
    with pytest.raises(DataFormatError, match="line 1: expected 18"):
        jrdb.read_tracker_txt(p)
    p.write_text(tracker_line() + "\n" + tracker_line() + "\n")
    with pytest.raises(DataFormatError, match="track 1 twice in frame 0"):
        jrdb.read_tracker_txt(p)


def test_camera_to_sensor_hand_case():
    # 4 m ahead of the camera (z), 0.5 m to its right (x), box bottom 1.2 m below the camera axis (y down)
    np.testing.assert_allclose(jrdb.camera_to_sensor([0.5, 1.2, 4.0]), [4.0, -0.5, -1.2 + 0.13511])


def odometry(poses) -> dict:
    return {"odometry": {f"{i:06d}.pcd": {"position": {"x": x, "y": y, "z": 0.0},
                                          "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2),
                                                          "w": math.cos(yaw / 2)}}
                         for i, (x, y, yaw) in enumerate(poses)}}


def test_odometry_contiguous_and_covering(tmp_path):
    odo = odometry([(0, 0, 0), (1, 0, 0.1), (2, 0, 0.2)])
    df = jrdb.read_odometry(write(tmp_path, "o.json", odo))
    assert df["frame"].tolist() == [0, 1, 2]
    np.testing.assert_allclose(jrdb.quaternion_yaw(df.qx, df.qy, df.qz, df.qw), [0, 0.1, 0.2], atol=1e-12)
    gap = {"odometry": {k: v for k, v in odo["odometry"].items() if k != "000001.pcd"}}
    with pytest.raises(DataFormatError, match="not contiguous from 0: frame 1 is missing"):
        jrdb.read_odometry(write(tmp_path, "gap.json", gap))
    with pytest.raises(DataFormatError, match="no odometry for frame 5 of the labels"):
        jrdb.check_odometry_covers(df, np.array([0, 2, 5]), "o.json", "the labels")
    odo["odometry"]["000000.pcd"]["orientation"]["w"] = 3.0
    with pytest.raises(DataFormatError, match="not a unit quaternion"):
        jrdb.read_odometry(write(tmp_path, "q.json", odo))


def test_keypoints_nan_and_unknown_ids(tmp_path):
    kp = [0.1] * 99
    text = json.dumps({"labels": {"000000.pcd": [{"label_id": "pedestrian:1", "keypoints": kp}],
                                  "000001.pcd": [{"label_id": "pedestrian:1", "keypoints": [float("nan")] * 99}]}})
    assert "NaN" in text  # the bare NaN token, as Python's json writes and reads it
    df = jrdb.read_keypoints(write(tmp_path, "k.json", text), known_ids={"pedestrian:1"})
    assert df["keypoints"][0].shape == (33, 3) and np.isnan(df["keypoints"][1]).all()
    with pytest.raises(DataFormatError, match="unknown label id 'pedestrian:1'"):
        jrdb.read_keypoints(write(tmp_path, "k2.json", text), known_ids={"pedestrian:2"})
    bad = {"labels": {"0.pcd": [{"label_id": "pedestrian:1", "keypoints": [0.0] * 98}]}}
    with pytest.raises(DataFormatError, match="99 numbers, got 98"):
        jrdb.read_keypoints(write(tmp_path, "k3.json", bad))
    world = {"labels": {"0.pcd": [{"label_id": "pedestrian:1", "keypoints": [0.1] * 96 + [6.0, 2.0, 1.1]}]}}
    with pytest.raises(DataFormatError, match=r"keypoint kp32 \(right_foot_index\) is at \(6, 2, 1.1\), 6.42 m from "
                                              "the body centre"):
        jrdb.read_keypoints(write(tmp_path, "k4.json", world))  # robot-frame coordinates, not body-centred


def test_to_odometry_frame_hand_case(tmp_path):
    # the robot drives 1 m along world x and turns left by 90 degrees
    df = jrdb.read_odometry(write(tmp_path, "o.json", odometry([(5, 5, 0.3), (5 + math.cos(0.3), 5 + math.sin(0.3),
                                                                                0.3 + math.pi / 2)])))
    pts, kp = jrdb.to_odometry_frame(np.array([0, 1]), np.array([[2.0, 0, 0], [2.0, 0, 0]]), df,
                                     keypoints=np.array([np.eye(3)[[0]].repeat(33, 0)] * 2))
    # at frame 0 the odometry frame is the robot frame; at frame 1 "2 m ahead" is 2 m along the first +y
    np.testing.assert_allclose(pts, [[2, 0, 0], [1, 2, 0]], atol=1e-9)
    np.testing.assert_allclose(kp[1, 0], [0, 1, 0], atol=1e-6)  # rotated only, not translated
    np.testing.assert_allclose(kp[0, 0], [1, 0, 0], atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-20, 20), st.floats(-20, 20))
def test_odometry_frame_preserves_distances(yaw, x, y):
    df = pd.DataFrame({"frame": [0, 1], "x": [0.0, x], "y": [0.0, y], "z": [0.0, 0.0], "qx": [0.0, 0.0],
                       "qy": [0.0, 0.0], "qz": [0.0, math.sin(yaw / 2)], "qw": [1.0, math.cos(yaw / 2)]})
    pts = np.array([[1.0, 2.0, 0.0], [-3.0, 0.5, 0.0]])
    out, _ = jrdb.to_odometry_frame(np.array([1, 1]), pts, df)
    assert np.linalg.norm(out[0] - out[1]) == pytest.approx(np.linalg.norm(pts[0] - pts[1]))
    np.testing.assert_allclose(jrdb.to_odometry_frame(np.array([1]), np.zeros((1, 3)), df)[0][0], [x, y, 0],
                               atol=1e-9)


def test_bev_iou_hand_cases():
    from hstorch.data.jrdb_prep import bev_iou

    unit = [0, 0, 1, 1, 0]
    assert bev_iou([unit], [unit])[0, 0] == pytest.approx(1)
    assert bev_iou([unit], [[0.5, 0, 1, 1, 0]])[0, 0] == pytest.approx(1 / 3)  # half overlap: 0.5 / 1.5
    assert bev_iou([unit], [[3, 0, 1, 1, 0]])[0, 0] == 0
    assert bev_iou([unit], [[0, 0, 1, 1, math.pi / 2]])[0, 0] == pytest.approx(1)
    # a 2 x 1 box against itself turned by 90 degrees: a 1 x 1 overlap, union 3
    assert bev_iou([[0, 0, 2, 1, 0]], [[0, 0, 2, 1, math.pi / 2]])[0, 0] == pytest.approx(1 / 3)
    # a unit square turned by 45 degrees inside the same square: overlap = the regular octagon
    octagon = 2 * (math.sqrt(2) - 1)
    assert bev_iou([unit], [[0, 0, 1, 1, math.pi / 4]])[0, 0] == pytest.approx(octagon / (2 - octagon))
    assert bev_iou(np.zeros((0, 5)), [unit]).shape == (0, 1)


def test_inside_boxes_hand_cases():
    from hstorch.data.jrdb_prep import inside_boxes

    box = np.array([[2.0, 1.0, 2.0, 0.5, np.pi / 2]])  # 2 m long along +y after the turn, 0.5 m wide along x
    pts = np.array([[2.0, 1.9], [2.0, 2.1], [2.2, 1.0], [2.3, 1.0], [3.0, 1.0]])
    assert inside_boxes(pts, box).tolist() == [True, False, True, False, False]
    assert inside_boxes(pts, box, scale=1.5).tolist() == [True, True, True, True, False]  # 3 m x 0.75 m
    assert inside_boxes(pts, np.zeros((0, 5))).tolist() == [False] * 5


def test_match_detections_hungarian_on_bev_iou():
    from hstorch.data.jrdb_prep import bev_iou, match_detections

    def boxes(xs):
        return pd.DataFrame({"cx": xs, "cy": 0.0, "cz": 0.7, "l": 0.6, "w": 0.6, "h": 1.7, "rot_z": 0.0})

    # frame 0: box 1 overlaps detection X most, but giving X to box 1 (greedy) leaves box 2 with Y only;
    # the assignment with the larger total IoU gives Y to box 1 and X to box 2
    labels = boxes([0.0, 0.15, 0.1]).assign(cz=0.0)
    labels.insert(0, "agent_id", ["pedestrian:1", "pedestrian:2", "pedestrian:1"])
    labels.insert(0, "frame", [0, 0, 1])
    labels["distance"] = 0.0
    det = boxes([0.03, -0.06, 9.0, 5.0])
    det.insert(0, "frame", [0, 0, 0, 1])
    det["score"] = [0.1, 0.9, 0.9, 0.9]
    bev = ["cx", "cy", "l", "w", "rot_z"]
    iou = bev_iou(labels[bev][:2].to_numpy(), det[bev][:2].to_numpy())
    assert iou[0, 0] == iou.max()  # the greedy trap is real
    m = match_detections(labels, det)
    assert m["agent_id"].tolist() == ["pedestrian:1", "pedestrian:2"]  # frame 1's only detection does not overlap
    np.testing.assert_allclose(m["cx"], [-0.06, 0.03])
    np.testing.assert_allclose(m["cz"], 0.7 - 0.606982)
    np.testing.assert_allclose(m["distance"], np.hypot([-0.06, 0.03], 0.7 - 0.606982))
    assert (m["iou"] > 0.5).all()


def test_distance_filter_and_phase_streams():
    from hstorch.data.jrdb_prep import phase_streams, within_distance

    df = pd.DataFrame({"distance": [3.0, 16.0, np.nan], "cx": [0, 0, 20.0], "cy": [0, 0, 0], "cz": [0, 0, 0]})
    assert within_distance(df, 15.0)["distance"].tolist() == [3.0]
    streams = phase_streams(np.arange(23), 5)
    assert [s[:2].tolist() for s in streams] == [[0, 5], [1, 6], [2, 7], [3, 8], [4, 9]]
    assert sorted(np.concatenate(streams).tolist()) == list(range(23))


def fixture_tree(tmp_path):
    from hstorch.data.jrdb_convert import write_fixture
    from hstorch.data.synthetic import make_demo_recording

    rec = make_demo_recording(num_agents=5, num_steps=40, size=10.0, seed=3)
    return write_fixture(rec, tmp_path / "jrdb"), tmp_path / "jrdb"


@pytest.mark.parametrize("split", ["train", "test"])
def test_converted_positions_match_the_fixture_within_1e6(tmp_path, split):
    from hstorch.data.jrdb_convert import convert_scene, test_scenes, train_scenes

    truth, root = fixture_tree(tmp_path)
    scene = (train_scenes(root) if split == "train" else test_scenes(root))[0]
    recs = convert_scene(root, scene, split, from_detections=False, max_distance=6.0)
    assert len(recs) == 5 and all(r.dt == pytest.approx(1 / 3) for r in recs)
    table = pd.concat([r.tracks for r in recs], ignore_index=True)
    assert [set(r.tracks["frame"] % 5) for r in recs] == [{k} for k in range(5)]  # one phase per stream
    got = table.merge(truth["positions"], on=["frame", "agent_id"], suffixes=("", "_true"))
    assert len(got) == len(table) > 0
    np.testing.assert_allclose(got["x"], got["x_true"], atol=1e-6)
    np.testing.assert_allclose(got["y"], got["y_true"], atol=1e-6)
    # the distance filter (6 m here) removed exactly the rows farther than that from the robot
    pos = truth["positions"]
    robot = truth["robot_position"][pos["frame"]]
    dist = np.hypot(np.hypot(pos["x"] - robot[:, 0], pos["y"] - robot[:, 1]), 0.2)  # boxes at z = -0.2
    assert 0 < len(table) == int(np.sum(dist <= 6.0)) < len(pos)
    # keypoints are rotated into the odometry frame (not translated); head yaw follows them
    r0 = recs[0]
    assert r0.has_keypoints and r0.has_head_yaw
    kp = r0.keypoints()
    assert 0.3 < np.isnan(kp[:, 0, 0]).mean() < 0.7
    robot = r0.meta["robot"]
    assert robot["x"][0] == pytest.approx(0) and robot["yaw"][0] == pytest.approx(0)
    np.testing.assert_allclose(robot["x"][1:3], truth["robot_position"][[5, 10], 0], atol=1e-9)


def test_train_tracks_from_matched_detections(tmp_path):
    from hstorch.data.jrdb_convert import convert_scene

    truth, root = fixture_tree(tmp_path)
    table = pd.concat([r.tracks for r in convert_scene(root, "fixture-scene_0", "train")], ignore_index=True)
    got = table.merge(truth["positions"], on=["frame", "agent_id"], suffixes=("", "_true"))
    assert len(got) == len(table) > 0  # the spurious far detection matched nobody
    err = np.hypot(got["x"] - got["x_true"], got["y"] - got["y_true"])
    assert err.max() < 0.1 and err.mean() > 1e-4  # the detections' noise, not the labels


def test_convert_fails_clearly_on_malformed_trees(tmp_path):
    from hstorch.data.jrdb_convert import convert_scene

    _, root = fixture_tree(tmp_path)
    odo_path = root / "processed/odometry/train/fixture-scene_0.json"
    odo = json.loads(odo_path.read_text())
    last = sorted(odo["odometry"])[-1]
    del odo["odometry"][last]
    odo_path.write_text(json.dumps(odo))
    with pytest.raises(DataFormatError, match="no odometry for frame"):
        convert_scene(root, "fixture-scene_0", "train", from_detections=False)
    lab_path = root / "train_dataset/labels/labels_3d/fixture-scene_0.json"
    lab = json.loads(lab_path.read_text())
    del lab["labels"]["000010.pcd"]
    lab_path.write_text(json.dumps(lab))
    with pytest.raises(DataFormatError, match="not contiguous"):
        convert_scene(root, "fixture-scene_0", "train")


def test_cli_convert_jrdb_tree(tmp_path, capsys):
    from hstorch.cli import main
    from hstorch.data.schema import Recording

    _, root = fixture_tree(tmp_path)
    out = tmp_path / "canonical"
    assert main(["data", "convert", "--format", "jrdb", "--root", str(root), "--out", str(out)]) == 0
    assert "1 train and 1 test scenes" in capsys.readouterr().out
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.parquet"))
    assert files == [f"test/fixture-test_0_test_p{k}.parquet" for k in range(5)] + \
        [f"train/fixture-scene_0_p{k}.parquet" for k in range(5)]
    rec = Recording.from_parquet(out / "train" / "fixture-scene_0_p2.parquet")
    assert rec.dt == pytest.approx(1 / 3) and rec.meta["phase"] == 2 and len(rec.meta["robot"]["x"]) > 0
    with pytest.raises(SystemExit, match="holds no train_dataset/labels"):
        main(["data", "convert", "--format", "jrdb", "--root", str(tmp_path / "none"), "--out", str(out)])
    # optional files missing: converted, with a note each; required ones: refused before any scene is written
    (root / "processed/labels/labels_3d_keypoints/test/ss3d_mot/fixture-test_0.json").unlink()
    (root / "train_dataset/detections/detections_3d/fixture-scene_0.json").unlink()
    capsys.readouterr()
    assert main(["data", "convert", "--format", "jrdb", "--root", str(root), "--out", str(tmp_path / "c2")]) == 0
    said = capsys.readouterr().out
    assert "1 of 2 scene(s) have no keypoints file" in said and "their tracks are the hand labels" in said
    assert not Recording.from_parquet(tmp_path / "c2" / "test" / "fixture-test_0_test_p0.parquet").has_keypoints
    (root / "processed/odometry/train/fixture-scene_0.json").unlink()
    (root / "test_dataset/labels/ss3d_mot/0000.txt").unlink()
    assert main(["data", "convert", "--format", "jrdb", "--root", str(root), "--out", str(tmp_path / "c3")]) == 2
    err = capsys.readouterr().err
    assert "2 required file(s) missing" in err and "fixture-scene_0.json" in err and "0000.txt" in err
    assert "HST authors' release" in err and not (tmp_path / "c3").exists()


def test_windows_carry_the_robot_and_the_7m_rule(tmp_path):
    from hstorch.data.jrdb_convert import convert_scene
    from hstorch.data.transforms import NearRobot, rotate, translate
    from hstorch.data.windows import WindowIndex, WindowSpec

    _, root = fixture_tree(tmp_path)
    rec = convert_scene(root, "fixture-scene_0", "train", from_detections=False)[0]
    scene = WindowIndex(rec, WindowSpec(num_hist=3, num_future=4, score="future")).scene(0)
    robot = rec.meta["robot"]
    t = scene.timestamp + rec.dt * np.arange(-2, 5)
    k = np.searchsorted(np.round(robot["timestamp"], 6), np.round(t, 6))
    np.testing.assert_allclose(scene.robot, np.stack([np.array(robot["x"])[k], np.array(robot["y"])[k]], -1),
                               atol=1e-5)
    d = np.nanmin(np.linalg.norm(scene.positions - scene.robot, axis=-1), axis=1)
    assert scene.num_agents >= 2
    limit = float(np.sort(d)[0] + np.sort(d)[1]) / 2  # between the two nearest agents
    near = NearRobot(limit)(scene)
    assert list(near.agent_ids) == list(scene.agent_ids[d <= limit]) and near.num_agents == 1
    moved = translate(rotate(scene, 0.7, np.array([1.0, 2.0])), np.array([5.0, -3.0]))
    assert list(NearRobot(limit)(moved).agent_ids) == list(near.agent_ids)  # rigid motions move the robot too


def test_jrdb_end_to_end_convert_train_eval(tmp_path, capsys):
    """The whole path on a fixture tree: convert, a few training steps, then eval with per-horizon figures."""
    from hstorch.cli import main
    from hstorch.data.jrdb_convert import write_fixture
    from hstorch.data.synthetic import make_demo_recording

    write_fixture(make_demo_recording(num_agents=6, num_steps=300, dt=1 / 15, size=12.0, seed=4), tmp_path / "jrdb")
    conv = tmp_path / "conv"
    assert main(["data", "convert", "--format", "jrdb", "--root", str(tmp_path / "jrdb"), "--out", str(conv)]) == 0
    run = tmp_path / "run"
    assert main(["train", "--config", "jrdb", "--dataset", "jrdb", "--data-root", str(conv), "--out", str(run),
                 "--max-steps", "3", "--batch-size", "4", "--set", "hidden=32", "--set", "ff=32",
                 "--set", "val_max_windows=8"]) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["train"]["max_agents"] == 8 and info["model"]["features"] == ["position", "keypoints"]
    assert info["dt"] == pytest.approx(1 / 3)
    capsys.readouterr()
    out = tmp_path / "eval.json"
    assert main(["eval", "--dataset", "jrdb", "--checkpoint", str(run), "--data-root", str(conv), "--split", "test",
                 "--output-json", str(out), "--per-agent", str(tmp_path / "rows.csv")]) == 0
    res = json.loads(out.read_text())
    assert res["k"] == 6 and res["num_agents_scored"] > 0
    # the rows name the agents the 7 m rule kept, in each window of the protocol
    import pandas as pd

    from hstorch.data import jrdb_protocol as jp
    from hstorch.data.dataset import WindowDataset

    rows = pd.read_csv(tmp_path / "rows.csv")
    assert len(rows) == res["num_agents_scored"] and rows["min_ade"].mean() == pytest.approx(res["min_ade"], rel=1e-6)
    ds = WindowDataset(jp.load_split(conv, "test"), jp.PROTOCOL, transform=jp.eval_transform())
    want = sorted((s.recording, round(s.timestamp, 6), str(a)) for s in (ds[i] for i in range(len(ds)))
                  for a in s.agent_ids[s.score_mask])
    assert sorted(zip(rows["recording"], rows["timestamp"].round(6), rows["agent_id"].astype(str), strict=True)) == want
    # each row's history steps with a pose, as the windows hold them
    poses = {(s.recording, round(s.timestamp, 6), str(a)): int(np.isfinite(s.keypoints[j, :s.num_hist]).all(-1)
                                                               .any(-1).sum())
             for s in (ds[i] for i in range(len(ds))) for j, a in enumerate(s.agent_ids) if s.score_mask[j]}
    got = {(r.recording, round(r.timestamp, 6), str(r.agent_id)): r.keypoint_steps for r in rows.itertuples()}
    assert got == poses and 0 < rows["keypoint_steps"].mean() < rows["observed"].mean()  # poses at some steps
    for h in ("1", "2", "3", "4"):
        assert math.isfinite(res[f"min_ade@{h}s"]) and math.isfinite(res[f"nll@{h}s"])
    assert math.isfinite(res["ml_ade"]) and math.isfinite(res["nll"])
    assert main(["eval", "--dataset", "jrdb", "--checkpoint", str(run), "--data-root", str(conv), "--split", "test",
                 "--keypoint-subset", "--output-json", str(out)]) == 0
    sub = json.loads(out.read_text())
    assert 0 < sub["num_agents_scored"] < res["num_agents_scored"]
    # the Figure 7 study runs on JRDB too
    study = tmp_path / "study"
    assert main(["study", "history", "--dataset", "jrdb", "--data-root", str(conv), "--model", f"hst={run}",
                 "--model", "cv=constant-velocity", "--out", str(study)]) == 0
    per_k = json.loads((study / "history.json").read_text())["results"]["hst"]
    assert set(per_k) == {"all", *map(str, range(1, 8))} and per_k["1"]["num_agents_scored"] > 0


@pytest.mark.parametrize("split", ["train", "test"])
def test_point_clouds_become_the_static_scene_in_the_odometry_frame(tmp_path, split):
    pytest.importorskip("pypcd4", reason="the jrdb extra (pypcd4) reads point clouds")
    from hstorch.data.jrdb_convert import convert_scene, write_fixture
    from hstorch.data.synthetic import make_demo_recording

    rec = make_demo_recording(num_agents=5, num_steps=60, size=24.0, seed=3)
    truth = write_fixture(rec, tmp_path / "jrdb", pointclouds=True)
    scene = "fixture-scene_0" if split == "train" else "fixture-test_0"
    recs = convert_scene(tmp_path / "jrdb", scene, split, from_detections=False, pointclouds=True,
                         pointcloud_every=15)
    pts = recs[0].meta["scene_points"]
    assert all(r.meta["scene_points"] is pts for r in recs)  # one static set for the five streams
    got = np.stack([pts["x"], pts["y"], pts["z"]], -1)
    # only the wall points at z = 0 remain: those at 1 m are above the band, those on people are removed
    np.testing.assert_allclose(got[:, 2], 0.0, atol=1e-3)
    walls = truth["walls"]
    d = np.linalg.norm(got[:, None, :2] - walls[None], axis=-1).min(axis=1)
    assert d.max() < 2e-3  # in the fixed frame of the first robot pose (= the recording's), mm rounding
    robot = truth["robot_position"][truth["scan_frames"]]
    seen = (np.linalg.norm(walls[:, None] - robot[None], axis=-1) <= 10.0).any(axis=1)
    assert len(got) == int(seen.sum()) > 0 and seen.mean() < 1  # every wall point within 10 m, no farther one


def test_point_cloud_reader_fails_clearly(tmp_path):
    pytest.importorskip("pypcd4", reason="the jrdb extra (pypcd4) reads point clouds")
    from hstorch.data.jrdb import read_pcd
    from hstorch.data.jrdb_convert import convert_scene

    bad = tmp_path / "000000.pcd"
    bad.write_text("VERSION 0.7\nFIELDS x y\nnonsense\n")
    with pytest.raises(DataFormatError, match="000000.pcd"):
        read_pcd(bad)
    _, root = fixture_tree(tmp_path)
    with pytest.raises(FileNotFoundError, match="no .pcd scans"):
        convert_scene(root, "fixture-scene_0", "train", pointclouds=True)


def test_cli_convert_with_pointclouds_keeps_the_scene_points(tmp_path):
    pytest.importorskip("pypcd4", reason="the jrdb extra (pypcd4) reads point clouds")
    from hstorch.cli import main
    from hstorch.data.jrdb_convert import write_fixture
    from hstorch.data.schema import Recording
    from hstorch.data.synthetic import make_demo_recording

    write_fixture(make_demo_recording(num_agents=4, num_steps=40, size=10.0, seed=2), tmp_path / "jrdb",
                  pointclouds=True)
    out = tmp_path / "conv"
    assert main(["data", "convert", "--format", "jrdb", "--root", str(tmp_path / "jrdb"), "--out", str(out),
                 "--pointclouds", "--pointcloud-every", "15"]) == 0
    rec = Recording.from_parquet(out / "test" / "fixture-test_0_test_p0.parquet")
    pts = rec.meta["scene_points"]
    assert len(pts["x"]) == len(pts["y"]) == len(pts["z"]) > 10
