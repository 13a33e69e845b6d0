"""JRDB folders -> canonical recordings, and a writer of small JRDB-layout fixture trees.

:func:`convert_scene` runs the authors' adaptation (``jrdb_prep``) on one scene and returns one
:class:`~hstorch.data.schema.Recording` per 3 Hz phase stream, in the fixed frame of the first robot pose,
with keypoints (when the keypoints file is there), head yaw derived from them, and the robot's pose in
``recording.meta["robot"]``. :func:`write_fixture` writes the same folder layout from any canonical
recording, so the whole path can run without the real data.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..pose.skeleton import head_yaw_from_keypoints
from . import jrdb
from .jrdb_prep import match_detections, phase_streams, scene_points, within_distance
from .schema import KEYPOINT_COLUMNS, DataFormatError, Recording

RAW_HZ = 15.0


def layout(root: Path, scene: str, split: str, tracker: str = "ss3d_mot") -> dict[str, Path]:
    """Where the files of one scene live (docs/jrdb.md, section 0)."""
    p = root / "processed"
    clouds = root / f"{split}_dataset/pointclouds/lower_velodyne" / scene
    if split == "train":
        return {"pointclouds": clouds,
                "labels": root / "train_dataset/labels/labels_3d" / f"{scene}.json",
                "detections": root / "train_dataset/detections/detections_3d" / f"{scene}.json",
                "odometry": p / "odometry/train" / f"{scene}.json",
                "keypoints": p / "labels/labels_3d_keypoints/train" / f"{scene}.json"}
    index = test_scenes(root).index(scene)
    return {"pointclouds": clouds,
            "tracker": root / "test_dataset/labels" / tracker / f"{index:04d}.txt",
            "odometry": p / "odometry/test" / f"{scene}.json",
            "keypoints": p / "labels/labels_3d_keypoints/test" / tracker / f"{scene}.json"}


def train_scenes(root: Path) -> list[str]:
    return sorted(f.stem for f in (root / "train_dataset/labels/labels_3d").glob("*.json"))


def test_scenes(root: Path) -> list[str]:
    folder = root / "test_dataset/images/image_0"
    return sorted(d.name for d in folder.iterdir() if d.is_dir()) if folder.is_dir() else []


def check_files(root: str | Path, scenes: list[tuple[str, str]], tracker: str = "ss3d_mot",
                from_detections: bool = True) -> list[str]:
    """Before any scene is converted: every scene's required files (its labels or tracker output, the robot
    odometry) must be there, else one :class:`DataFormatError` lists what is missing. Returns notes on what
    is optional and missing (keypoints; the detections the train tracks are matched from)."""
    root = Path(root)
    missing: list[Path] = []
    no_keypoints: list[str] = []
    no_detections: list[str] = []
    for scene, split in scenes:
        files = layout(root, scene, split, tracker)
        need = ["odometry", "labels" if split == "train" else "tracker"]
        missing += [files[k] for k in need if not files[k].is_file()]
        if not files["keypoints"].is_file():
            no_keypoints.append(scene)
        if split == "train" and from_detections and not files["detections"].is_file():
            no_detections.append(scene)
    if missing:
        odo = any("odometry" in f.parts for f in missing)
        raise DataFormatError(
            f"{len(missing)} required file(s) missing, e.g. {', '.join(str(f) for f in missing[:3])}"
            + ("; the robot odometry comes with the HST authors' release (processed/odometry/, extracted from "
               "the JRDB rosbags)" if odo else "") + " (docs/jrdb.md lists the layout)", path=root)
    notes = []
    if no_keypoints:
        notes.append(f"{len(no_keypoints)} of {len(scenes)} scene(s) have no keypoints file and are converted "
                     f"without keypoints, e.g. {no_keypoints[0]}")
    if no_detections:
        notes.append(f"{len(no_detections)} train scene(s) have no detections_3d file: their tracks are the hand "
                     f"labels, not matched detections as the authors' (e.g. {no_detections[0]}; --from-labels "
                     "takes the labels for every scene)")
    return notes


def _check_contiguous(frames: np.ndarray, path: Path) -> None:
    u = np.unique(frames)
    if len(u) and not np.array_equal(u, np.arange(u[0], u[0] + len(u))):
        gap = int(u[np.flatnonzero(np.diff(u) > 1)[0]])
        raise DataFormatError(f"frames are not contiguous: frame {gap + 1} is missing (the authors assert "
                              "frames 0..T-1)", path=path, column="frame")


def convert_scene(root: str | Path, scene: str, split: str = "train", tracker: str = "ss3d_mot",
                  from_detections: bool = True, max_distance: float = 15.0, subsample: int = 5,
                  score_threshold: float = 0.0, pointclouds: bool = False, pointcloud_every: int = 15
                  ) -> list[Recording]:
    """One JRDB scene -> ``subsample`` recordings (one per phase offset) at ``15 / subsample`` Hz. With
    ``pointclouds``, every ``pointcloud_every``-th lower-velodyne scan goes into ``meta["scene_points"]``
    (:func:`~hstorch.data.jrdb_prep.scene_points`)."""
    root = Path(root)
    files = layout(root, scene, split, tracker)
    if split == "train":
        labels = jrdb.read_labels_3d(files["labels"])
        _check_contiguous(np.asarray(labels.attrs.get("frames", labels["frame"])), files["labels"])
        tracks = match_detections(labels, jrdb.read_detections_3d(files["detections"])) \
            if from_detections and files["detections"].is_file() else labels
        source = files["labels"]
    else:
        raw = jrdb.read_tracker_txt(files["tracker"])
        raw = raw[raw["score"] >= score_threshold]
        xyz = jrdb.camera_to_sensor(raw[["x", "y", "z"]].to_numpy())
        ids = [f"pedestrian:{i}" for i in raw["track_id"]]
        tracks = pd.DataFrame({"frame": raw["frame"].to_numpy(), "agent_id": ids, "cx": xyz[:, 0],
                               "cy": xyz[:, 1], "cz": xyz[:, 2], "distance": np.linalg.norm(xyz, axis=1),
                               "l": raw["l"].to_numpy(), "w": raw["w"].to_numpy(),
                               "rot_z": -raw["rotation_y"].to_numpy()})  # KITTI yaw is about -z
        source = files["tracker"]
    known_ids = set(labels["agent_id"]) if split == "train" else set(tracks["agent_id"])
    people_boxes = labels if split == "train" else tracks  # every box, before the distance filter
    tracks = within_distance(tracks, max_distance)
    odometry = jrdb.read_odometry(files["odometry"])
    jrdb.check_odometry_covers(odometry, tracks["frame"].to_numpy(), files["odometry"], f"{source.name}")
    frames = tracks["frame"].to_numpy()
    kp = None
    if files["keypoints"].is_file():
        kp_df = jrdb.read_keypoints(files["keypoints"], known_ids=known_ids)
        merged = tracks[["frame", "agent_id"]].merge(kp_df, on=["frame", "agent_id"], how="left")
        kp = np.stack([k if isinstance(k, np.ndarray) else np.full((33, 3), np.nan, np.float32)
                       for k in merged["keypoints"]]) if len(merged) else np.zeros((0, 33, 3), np.float32)
    xyz, kp = jrdb.to_odometry_frame(frames, tracks[["cx", "cy", "cz"]].to_numpy(), odometry, kp)
    robot_xyz, _ = jrdb.to_odometry_frame(odometry["frame"].to_numpy(), np.zeros((len(odometry), 3)), odometry)
    robot_yaw = jrdb.quaternion_yaw(*(odometry[c].to_numpy() for c in ("qx", "qy", "qz", "qw")))
    robot_yaw = robot_yaw - robot_yaw[0]

    table = pd.DataFrame({"timestamp": frames / RAW_HZ, "frame": frames.astype(np.int64),
                          "agent_id": tracks["agent_id"].to_numpy(), "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]})
    if kp is not None:
        table["head_yaw"] = head_yaw_from_keypoints(kp)
        table = pd.concat([table, pd.DataFrame(kp.reshape(len(kp), 99), columns=list(KEYPOINT_COLUMNS))], axis=1)
    meta: dict[str, object] = {"scene": scene, "split": split}
    if pointclouds:
        meta["scene_points"] = _read_scene_points(files["pointclouds"], people_boxes, odometry, files["odometry"],
                                                  pointcloud_every)
    out = []
    for k, keep in enumerate(phase_streams(odometry["frame"].to_numpy(), subsample)):
        part = table[table["frame"].isin(keep)].sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)
        robot = {"timestamp": (keep / RAW_HZ).tolist(), "x": robot_xyz[keep, 0].tolist(),
                 "y": robot_xyz[keep, 1].tolist(), "yaw": np.arctan2(np.sin(robot_yaw[keep]),
                                                                      np.cos(robot_yaw[keep])).tolist()}
        name = f"{scene}{'_test' if split == 'test' else ''}_p{k}"
        out.append(Recording(part, dt=subsample / RAW_HZ, name=name, source=str(source),
                             meta={**meta, "robot": robot, "phase": k}))
    return out


def _read_scene_points(folder: Path, boxes: pd.DataFrame, odometry: pd.DataFrame, odometry_path: Path,
                       every: int) -> dict[str, list[float]]:
    from tqdm import tqdm

    if every < 1:
        raise ValueError(f"pointcloud_every must be >= 1, got {every}")
    files = sorted(folder.glob("*.pcd")) if folder.is_dir() else []
    if not files:
        raise FileNotFoundError(f"{folder}: no .pcd scans (expected <split>_dataset/pointclouds/lower_velodyne/"
                                "<scene>/NNNNNN.pcd; leave out --pointclouds to convert without them)")
    frames = {jrdb.frame_number(f.name, f): f for f in files}
    chosen = sorted(k for k in frames if k % every == 0)
    jrdb.check_odometry_covers(odometry, np.array(chosen, np.int64), odometry_path, f"the scans in {folder}")
    scans = {k: jrdb.read_pcd(frames[k]) for k in tqdm(chosen, desc=folder.name, unit="scan", leave=False)}
    pts = scene_points(scans, boxes, odometry)
    return {c: np.round(pts[:, i].astype(np.float64), 3).tolist() for i, c in enumerate("xyz")}


# ---------------------------------------------------------------------------------------------------
def write_fixture(recording: Recording, root: str | Path, scene: str = "fixture-scene_0",
                  test_scene: str = "fixture-test_0", tracker: str = "ss3d_mot", seed: int = 0,
                  robot_speed: float = 0.3, robot_turn: float = 0.05, pointclouds: bool = False
                  ) -> dict[str, object]:
    """A JRDB-layout tree from a canonical recording at 15 Hz steps (``recording.dt`` is taken as 1/15 s
    per frame): the same people as a train scene (hand labels, detections with noise and a spurious one)
    and as a test scene (tracker txt). The robot drives a slow arc; positions are written in its frame.
    With ``pointclouds``, lower-velodyne scans every 15 frames (binary PCD): the walls (the recording's
    ``meta["scene_points"]``, or a rectangle around the people) at z = 0 and z = 1 m, plus points on
    every person at z = 0.1 m.

    Returns the ground truth: ``positions`` (a DataFrame frame, agent_id, x, y in the first robot frame,
    which is the recording's own frame), the keypoints given to every row, the robot's path and, with
    ``pointclouds``, ``walls`` ([W, 2] in the same frame) and ``scan_frames``."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    steps = recording.steps()
    df = recording.tracks.assign(frame=steps)
    df = df[np.isfinite(df["x"]) & np.isfinite(df["y"])].reset_index(drop=True)
    n = int(steps.max()) + 1 if len(steps) else 0
    yaw = robot_turn * np.arange(n) / RAW_HZ
    heading = np.concatenate([[0.0], np.cumsum(np.diff(yaw))])
    step = robot_speed / RAW_HZ
    pos = np.stack([np.cumsum(step * np.cos(heading)), np.cumsum(step * np.sin(heading))], -1)
    pos -= pos[0]
    world_pose = (np.array([3.0, -2.0]), 0.4)  # the odometry frame is not the recording's frame
    c0, s0 = math.cos(world_pose[1]), math.sin(world_pose[1])

    def to_world(xy: np.ndarray) -> np.ndarray:
        return xy @ np.array([[c0, s0], [-s0, c0]]) + world_pose[0]

    robot_world = to_world(pos)
    half = (yaw + world_pose[1]) / 2
    odo = {"odometry": {f"{i:06d}.pcd": {
        "position": {"x": float(robot_world[i, 0]), "y": float(robot_world[i, 1]), "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half[i]), "w": math.cos(half[i])}} for i in range(n)}}
    # people in the robot frame of their frame
    f = df["frame"].to_numpy()
    rel = df[["x", "y"]].to_numpy() - pos[f]
    c, s = np.cos(yaw[f]), np.sin(yaw[f])
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], -1)
    ids = {a: i + 1 for i, a in enumerate(pd.unique(df["agent_id"]))}
    label = [f"pedestrian:{ids[a]}" for a in df["agent_id"]]
    kp = rng.normal(0, 0.2, (len(df), 33, 3)).astype(np.float32)
    kp[rng.random(len(df)) < 0.5] = np.nan  # keypoints at about half of the agent-timesteps

    labels: dict[str, list] = {f"{i:06d}.pcd": [] for i in range(n)}
    dets: dict[str, list] = {f"{i:06d}.pcd": [] for i in range(n)}
    kps: dict[str, list] = {}
    lines = []
    for j in range(len(df)):
        key = f"{f[j]:06d}.pcd"
        x, y = float(local[j, 0]), float(local[j, 1])
        b = {"cx": x, "cy": y, "cz": -0.2, "l": 0.5, "w": 0.6, "h": 1.7, "rot_z": 0.0}
        labels[key].append({"label_id": label[j], "box": b, "attributes": {"distance": math.hypot(x, y)}})
        dets[key].append({"box": {**b, "cx": x + rng.normal(0, 0.02), "cy": y + rng.normal(0, 0.02),
                                  "cz": -0.2 + jrdb.DETECTION_SENSOR_HEIGHT}, "score": 0.9})
        kps.setdefault(key, []).append({"label_id": label[j], "keypoints": kp[j].ravel().tolist()})
        cam = (-y, 0.13511 - (-0.2), x)  # inverse of camera_to_sensor for z = -0.2
        lines.append(f"{f[j]} {ids[df['agent_id'][j]]} Pedestrian 0 0 -1 -1 -1 -1 -1 "
                     f"{cam[0]:.9f} {cam[1]:.9f} {cam[2]:.9f} 0.5 1.7 0.6 0.0 0.9")
    for key in dets:
        dets[key].append({"box": {"cx": 40.0, "cy": 40.0, "cz": 0.6, "l": 0.5, "w": 0.5, "h": 1.7, "rot_z": 0.0},
                          "score": 0.2})  # far off: matched to nothing

    def dump(path: Path, obj: object) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj))

    dump(root / "train_dataset/labels/labels_3d" / f"{scene}.json", {"labels": labels})
    dump(root / "train_dataset/detections/detections_3d" / f"{scene}.json", {"detections": dets})
    dump(root / "processed/odometry/train" / f"{scene}.json", odo)
    dump(root / "processed/labels/labels_3d_keypoints/train" / f"{scene}.json", {"labels": kps})
    (root / "test_dataset/images/image_0" / test_scene).mkdir(parents=True, exist_ok=True)
    txt = root / "test_dataset/labels" / tracker / "0000.txt"
    txt.parent.mkdir(parents=True, exist_ok=True)
    txt.write_text("\n".join(lines) + "\n")
    dump(root / "processed/odometry/test" / f"{test_scene}.json", odo)
    dump(root / "processed/labels/labels_3d_keypoints/test" / tracker / f"{test_scene}.json", {"labels": kps})
    truth = pd.DataFrame({"frame": f, "agent_id": label, "x": df["x"].to_numpy(), "y": df["y"].to_numpy()})
    out: dict[str, object] = {"positions": truth, "keypoints": kp, "robot_position": pos, "robot_yaw": yaw}
    if pointclouds:
        walls = _fixture_walls(recording, df)
        scan_frames = np.arange(0, n, 15)
        for i in scan_frames:
            people = df.loc[f == i, ["x", "y"]].to_numpy()
            xy = np.concatenate([walls, walls, people])
            z = np.concatenate([np.zeros(len(walls)), np.ones(len(walls)), np.full(len(people), 0.1)])
            rel = xy - pos[i]
            c, s = math.cos(yaw[i]), math.sin(yaw[i])
            local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], z], -1)
            for split, name in (("train", scene), ("test", test_scene)):
                _write_pcd(root / f"{split}_dataset/pointclouds/lower_velodyne" / name / f"{i:06d}.pcd", local)
        out.update(walls=walls, scan_frames=scan_frames)
    return out


def _fixture_walls(recording: Recording, df: pd.DataFrame) -> np.ndarray:
    points = recording.scene_points()
    if points is not None:
        return points
    lo, hi = df[["x", "y"]].min().to_numpy() - 1.0, df[["x", "y"]].max().to_numpy() + 1.0
    edges = []
    for a, b in (((lo[0], lo[1]), (hi[0], lo[1])), ((hi[0], lo[1]), (hi[0], hi[1])),
                 ((hi[0], hi[1]), (lo[0], hi[1])), ((lo[0], hi[1]), (lo[0], lo[1]))):
        k = max(int(math.hypot(b[0] - a[0], b[1] - a[1]) / 0.25), 1)
        edges.append(np.linspace(a, b, k, endpoint=False))
    return np.concatenate(edges)


def _write_pcd(path: Path, xyz: np.ndarray) -> None:
    from pypcd4 import PointCloud

    path.parent.mkdir(parents=True, exist_ok=True)
    PointCloud.from_xyz_points(np.asarray(xyz, np.float32)).save(path)
