"""The JRDB prediction protocol of the HST paper on converted recordings (``hst data convert --format jrdb``).

* 3 Hz (dt = 1/3 s), 7 observed steps (the current one included) and 12 predicted (4 s);
* agents that come within 7 m of the robot at some step of a window (:class:`NearRobot`);
* training: at most 8 agents by the focus-agent rule, the authors' augmentation; evaluation: all agents;
* the authors' scene split (``docs/jrdb.md``). Validation holds out four of the training scenes (ours; the
  authors' config has no validation split). Recordings whose scenes are not in the lists (fixture trees)
  fall back to their folder: ``train/`` trains, ``test/`` tests, and phase stream 4 of each training scene
  validates (adjacent phases overlap: fixtures only).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .schema import Recording
from .transforms import Compose, NearRobot
from .windows import Scene, WindowSpec

_TRAIN_JRDB_TRAIN = (
    "bytes-cafe-2019-02-07_0", "clark-center-2019-02-28_0", "clark-center-intersection-2019-02-28_0",
    "cubberly-auditorium-2019-04-22_0", "gates-159-group-meeting-2019-04-03_0", "gates-ai-lab-2019-02-08_0",
    "gates-to-clark-2019-02-28_1", "hewlett-packard-intersection-2019-01-24_0", "huang-basement-2019-01-25_0",
    "huang-lane-2019-02-12_0", "memorial-court-2019-03-16_0", "meyer-green-2019-03-16_0",
    "packard-poster-session-2019-03-20_0", "packard-poster-session-2019-03-20_1", "stlc-111-2019-04-19_0",
    "svl-meeting-gates-2-2019-04-08_0", "tressider-2019-03-16_0", "tressider-2019-03-16_1")
_TRAIN_JRDB_TEST = (
    "cubberly-auditorium-2019-04-22_1", "discovery-walk-2019-02-28_0", "food-trucks-2019-02-12_0",
    "gates-ai-lab-2019-04-17_0", "gates-foyer-2019-01-17_0", "gates-to-clark-2019-02-28_0",
    "hewlett-class-2019-01-23_1", "huang-2-2019-01-25_1", "indoor-coupa-cafe-2019-02-06_0",
    "lomita-serra-intersection-2019-01-30_0", "nvidia-aud-2019-01-25_0", "nvidia-aud-2019-04-18_1",
    "outdoor-coupa-cafe-2019-02-06_0", "quarry-road-2019-02-28_0", "stlc-111-2019-04-19_1",
    "stlc-111-2019-04-19_2", "tressider-2019-04-26_0", "tressider-2019-04-26_1")
_TEST_JRDB_TRAIN = (
    "clark-center-2019-02-28_1", "forbes-cafe-2019-01-22_0", "gates-basement-elevators-2019-01-17_1",
    "huang-2-2019-01-25_0", "jordan-hall-2019-04-22_0", "nvidia-aud-2019-04-18_0",
    "packard-poster-session-2019-03-20_2", "svl-meeting-gates-2-2019-04-08_1", "tressider-2019-04-26_2")
_TEST_JRDB_TEST = (
    "discovery-walk-2019-02-28_1", "gates-basement-elevators-2019-01-17_0", "hewlett-class-2019-01-23_0",
    "huang-intersection-2019-01-22_0", "meyer-green-2019-03-16_1", "nvidia-aud-2019-04-18_2",
    "serra-street-2019-01-30_0", "tressider-2019-03-16_2", "tressider-2019-04-26_3")

TRAIN_SCENES = _TRAIN_JRDB_TRAIN + tuple(f"{s}_test" for s in _TRAIN_JRDB_TEST)  # 36
TEST_SCENES = _TEST_JRDB_TRAIN + tuple(f"{s}_test" for s in _TEST_JRDB_TEST)  # 18
VAL_SCENES = ("gates-ai-lab-2019-02-08_0", "meyer-green-2019-03-16_0", "food-trucks-2019-02-12_0_test",
              "quarry-road-2019-02-28_0_test")  # held out of TRAIN_SCENES for validation (ours)

PROTOCOL = WindowSpec(num_hist=7, num_future=12, stride=1, score="future")
NEAR_ROBOT_M = 7.0
HORIZONS_S = (1.0, 2.0, 3.0, 4.0)


def scene_name(rec: Recording) -> str:
    """``<scene>`` or ``<scene>_test`` (the authors' names) of a converted recording."""
    meta = rec.meta if isinstance(rec.meta, dict) else {}
    base = meta.get("scene", rec.name.rsplit("_p", 1)[0])
    return f"{base}_test" if meta.get("split") == "test" and not base.endswith("_test") else base


def load_split(root: str | Path, split: str) -> list[Recording]:
    """The converted recordings of ``split`` (train, val or test) under ``root`` (``<root>/{train,test}/``)."""
    root = Path(root)
    if split not in ("train", "val", "test"):
        raise ValueError(f"unknown split '{split}'; choose train, val or test")
    files = sorted(root.glob("train/*.parquet")) + sorted(root.glob("test/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no converted recordings (train/*.parquet, test/*.parquet); run "
                                "`hst data convert --format jrdb --root JRDB --out DIR` first")
    recs = [Recording.from_parquet(f) for f in files]
    official = {scene_name(r) for r in recs} & set(TRAIN_SCENES + TEST_SCENES)
    out = []
    for r in recs:
        name = scene_name(r)
        if official:
            want = {"train": name in TRAIN_SCENES and name not in VAL_SCENES, "val": name in VAL_SCENES,
                    "test": name in TEST_SCENES}[split]
        else:  # a fixture tree: its folders decide
            folder, phase = r.meta.get("split"), r.meta.get("phase")
            want = {"train": folder == "train" and phase != 4, "val": folder == "train" and phase == 4,
                    "test": folder == "test"}[split]
        if want:
            out.append(r)
    if not out:
        raise FileNotFoundError(f"{root}: no recordings of the {split} split")
    return out


class KeypointSubset:
    """Score only the agents the authors' keypoint evaluation keeps: more than ``min_frames`` steps with
    keypoints in the window and more than ``min_motion`` m between their first and last observed
    positions."""

    def __init__(self, min_frames: int = 5, min_motion: float = 0.5) -> None:
        self.min_frames, self.min_motion = min_frames, min_motion

    def __call__(self, scene: Scene, rng: np.random.Generator | None = None) -> Scene:
        from dataclasses import replace

        if scene.keypoints is None:
            return replace(scene, score_mask=np.zeros_like(scene.score_mask))
        frames = np.isfinite(scene.keypoints).all((-1, -2)).sum(1)  # [A]
        seen = np.isfinite(scene.positions).all(-1)  # [A, T]
        first = np.argmax(seen, 1)
        last = seen.shape[1] - 1 - np.argmax(seen[:, ::-1], 1)
        idx = np.arange(len(seen))
        moved = np.linalg.norm(scene.positions[idx, last] - scene.positions[idx, first], axis=-1)
        keep = (frames > self.min_frames) & (np.nan_to_num(moved) > self.min_motion)
        return replace(scene, score_mask=scene.score_mask & keep)


def eval_transform(keypoint_subset: bool = False) -> Compose:
    """The evaluation windows: the 7 m rule, and with ``keypoint_subset`` the authors' keypoint subset."""
    return Compose([NearRobot(NEAR_ROBOT_M), *([KeypointSubset()] if keypoint_subset else [])])
