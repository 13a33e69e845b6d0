"""``hst pose``: add 3-D keypoints and head yaw to a track table from camera images.

The input is a canonical track table (CSV or Parquet, see :mod:`hstorch.data.schema`) with extra columns
that say where each row's person is in the images:

=============================  ===============================================================
``image``                      the image file, relative to ``--images`` (empty: no image, no pose)
``box_u0 box_v0 box_u1 box_v1``  optional; the person's box in pixels (default: the whole image)
=============================  ===============================================================

An optional camera JSON holds ``intrinsics`` (3 x 3) and ``camera_to_world`` (3 x 3, the rotation of the
optical frame into the world), see :mod:`hstorch.pose.extract`. The output is the canonical recording with
the 99 keypoint columns and ``head_yaw`` filled where the pose estimator succeeded; where it gave nothing
(no image, no person found, low confidence) the table's own keypoints and head yaw, if it has them, are kept.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from contextlib import nullcontext
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path

import numpy as np
import pandas as pd

from ..data.readers import read_table_with
from ..data.schema import ALL_COLUMNS, KEYPOINT_COLUMNS, DataFormatError, Recording
from .extract import LEVEL_CAMERA_TO_WORLD, PoseEstimator, ray_rotation
from .skeleton import head_yaw_from_keypoints

BOX_COLUMNS = ("box_u0", "box_v0", "box_u1", "box_v1")
CHUNK = 256  # crops per pose batch
SAVE_SECONDS = 60.0  # how often a long run writes what it has estimated to its resume file


def read_camera(path: str | Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(intrinsics, camera_to_world)`` from a camera JSON (either may be absent)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(f"not valid JSON: {e}", path=path, line=e.lineno) from e
    out = []
    for key in ("intrinsics", "camera_to_world"):
        if key not in d:
            out.append(None)
            continue
        m = np.asarray(d[key], np.float64)
        if m.shape != (3, 3) or not np.isfinite(m).all():
            raise DataFormatError(f"must be a finite 3 x 3 matrix, got shape {m.shape}", path=path, column=key)
        out.append(m)
    return out[0], out[1]


def _crop(img: np.ndarray, box: np.ndarray | None, margin: float = 0.0
          ) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The crop of ``box`` (u0, v0, u1, v1 pixels), widened by ``margin`` of its width and height on each
    side, clipped to the image, and the clipped box: the crop's centre is what its viewing ray goes through
    (a tracker's box of someone at the image's edge reaches past it). None when too little of it is left
    to hold a person."""
    if box is None:
        return img, None
    w, h = box[2] - box[0], box[3] - box[1]
    box = (box[0] - margin * w, box[1] - margin * h, box[2] + margin * w, box[3] + margin * h)
    u0, v0, u1, v1 = (int(round(b)) for b in box)
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, img.shape[1]), min(v1, img.shape[0])
    if u1 - u0 < 8 or v1 - v0 < 8:
        return None  # too small (or outside the image) to hold a person
    return img[v0:v1, u0:u1], np.array([u0, v0, u1, v1], np.float64)


def crop_and_rotation(image: np.ndarray, box: np.ndarray | None, margin: float, intrinsics: np.ndarray | None,
                      to_world: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The crop of ``box`` (see :func:`_crop`) and the rotation that takes the estimator's landmarks of it
    into the world: ``to_world`` (the optical frame's rotation; None: a level camera) after the turn onto
    the crop's viewing ray (with ``intrinsics`` and a box). None when too little of the box is left."""
    cut = _crop(image, box, margin)
    if cut is None:
        return None
    ray = np.eye(3) if cut[1] is None or intrinsics is None else ray_rotation(cut[1], intrinsics)
    return cut[0], (LEVEL_CAMERA_TO_WORLD if to_world is None else to_world) @ ray


def _fingerprint(jobs: list, settings: list[float], intrinsics: np.ndarray | None,
                 to_world: np.ndarray | None) -> str:
    """What a run estimates (its crops, their order and the settings): a resume file is used only for the
    same."""
    h = hashlib.sha256(json.dumps([[str(p), None if b is None else np.asarray(b).tolist()] for _, p, b in jobs]
                                  + settings).encode())
    for m in (intrinsics, to_world):
        h.update(b"-" if m is None else np.ascontiguousarray(m, np.float64).tobytes())
    return h.hexdigest()


def _load_progress(resume: Path | None, fingerprint: str, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(done [J], sent [J], keypoints [J, 33, 3])`` of an earlier run of the same jobs (``sent``: the crop
    went to the estimator), else nothing done."""
    done, sent, kp = np.zeros(n, bool), np.zeros(n, bool), np.full((n, 33, 3), np.nan, np.float32)
    if resume is not None and resume.is_file():
        try:
            with np.load(resume) as z:
                if str(z["fingerprint"]) == fingerprint and z["done"].shape == (n,):
                    done, sent, kp = z["done"].copy(), z["sent"].copy(), z["keypoints"].copy()
        except (OSError, ValueError, KeyError):
            pass  # unreadable (cut while written): start over
    return done, sent, kp


def _save_progress(resume: Path, fingerprint: str, done: np.ndarray, sent: np.ndarray, kp: np.ndarray) -> None:
    tmp = resume.with_name(resume.name + ".tmp")
    resume.parent.mkdir(parents=True, exist_ok=True)  # the output's folder, made before the output is
    with open(tmp, "wb") as f:
        np.savez(f, fingerprint=np.array(fingerprint), done=done, sent=sent, keypoints=kp)
    os.replace(tmp, resume)  # atomic: a run killed while writing leaves the last whole file


@dataclass
class PoseFrame:
    """One image's crops for :func:`run_pose`: the jobs (indices) they are, their boxes (None: the whole
    image), how to load the image, and its camera."""

    jobs: list[int]
    boxes: list[np.ndarray | None]
    load: Callable[[], np.ndarray]  # -> RGB uint8 [H, W, 3]
    to_world: np.ndarray | None = None  # [3, 3] the optical frame's rotation into the world (None: level)
    intrinsics: np.ndarray | None = None  # [3, 3]; with a box, the crop's viewing ray


def run_pose(frames: Iterable[PoseFrame], num_jobs: int, fingerprint: str, min_confidence: float = 0.5,
             box_margin: float = 0.0, resume: Path | None = None, progress: bool = True,
             estimator: PoseEstimator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints for every job of ``frames`` (in the world axes): ``([num_jobs, 33, 3]`` NaN where no pose,
    ``[num_jobs]`` whether a crop went to the estimator). An image is loaded only when one of its jobs is
    not yet done; ``resume`` keeps what was estimated (every ``SAVE_SECONDS``, and when interrupted) for a
    later call with the same ``fingerprint``. ``estimator``: default a :class:`PoseEstimator`."""
    from tqdm import tqdm

    done, sent, job_kp = _load_progress(resume, fingerprint, num_jobs)  # [J], [J], [J, 33, 3]
    if done.any() and progress:
        print(f"resuming: {int(done.sum())} of {num_jobs} crops were estimated by an earlier run ({resume})")
    picked: list[int] = []
    crops: list[np.ndarray] = []
    rotations: list[np.ndarray] = []
    pending: list[int] = []
    saved = time.monotonic()
    try:
        with PoseEstimator(min_confidence=min_confidence) if estimator is None else nullcontext(estimator) as est, \
                tqdm(total=num_jobs, initial=int(done.sum()), desc="pose", unit="crop", disable=not progress) as bar:

            def flush() -> None:
                nonlocal saved
                if crops:
                    res = est.estimate(crops, camera_to_world=np.stack(rotations))
                    job_kp[picked] = res.keypoints
                    sent[picked] = True
                done[pending] = True
                bar.update(len(pending))
                for x in (picked, crops, rotations, pending):
                    x.clear()
                if resume is not None and time.monotonic() - saved > SAVE_SECONDS:
                    _save_progress(resume, fingerprint, done, sent, job_kp)
                    saved = time.monotonic()

            for fr in frames:  # a chunk of crops at a time: a long log never sits in memory whole
                todo = [k for k, j in enumerate(fr.jobs) if not done[j]]
                if not todo:
                    continue
                image = fr.load()
                for k in todo:
                    cut = crop_and_rotation(image, fr.boxes[k], box_margin, fr.intrinsics, fr.to_world)
                    if cut is not None:
                        picked.append(fr.jobs[k])
                        crops.append(cut[0])
                        rotations.append(cut[1])
                    pending.append(fr.jobs[k])
                if len(pending) >= CHUNK:
                    flush()
            flush()
    except BaseException:  # Ctrl-C, a crash: keep what was estimated for the next run
        if resume is not None and done.any():
            _save_progress(resume, fingerprint, done, sent, job_kp)
        raise
    return job_kp, sent


def add_keypoints(tracks: str | Path, images: str | Path, camera: str | Path | None = None,
                  min_confidence: float = 0.5, dt: float | None = None, progress: bool = True,
                  resume: str | Path | None = None, box_margin: float = 0.0) -> Recording:
    """The track table with keypoints and head yaw estimated from each row's image crop.

    ``resume``: a file where the estimates made so far are kept (every ``SAVE_SECONDS``, and when the run is
    interrupted); a later call with the same table, images and settings starts where it stopped. The caller
    removes it once the output is written. ``box_margin``: each box widened by this fraction of its width and
    height on each side before it is cropped (for a tracker whose boxes are tight; docs/pose.md)."""
    if not 0 <= box_margin <= 1:
        raise ValueError(f"box_margin is a fraction of the box, 0 to 1; got {box_margin!r}")
    tracks, images = Path(tracks), Path(images)
    if tracks.suffix.lower() not in (".csv", ".parquet", ".pq"):
        raise DataFormatError("expected a .csv or .parquet track table", path=tracks)
    # the canonical columns read and checked as every table is (aliases, separators, units), first
    rec, extra = read_table_with(tracks, ("image", *BOX_COLUMNS), dt=dt)
    df = rec.tracks
    if "image" not in extra.columns:
        raise DataFormatError("the track table needs an 'image' column (file names relative to --images)",
                              path=tracks, column="image")
    has_box = [c for c in BOX_COLUMNS if c in extra.columns]
    if has_box and len(has_box) != 4:
        raise DataFormatError(f"give all four box columns {list(BOX_COLUMNS)} or none", path=tracks,
                              column=sorted(set(BOX_COLUMNS) - set(has_box))[0])
    intrinsics, to_world = read_camera(camera) if camera else (None, None)
    line0 = 2 if tracks.suffix.lower() == ".csv" else 1  # file line of row 0 (CSV: after the header)
    boxes_in = extra[list(BOX_COLUMNS)].apply(pd.to_numeric, errors="coerce").to_numpy(np.float64) if has_box \
        else [None] * len(df)
    jobs = []  # (row, image path, box): every row with an image, checked before any pose is run
    for i, (name, box) in enumerate(zip(extra["image"].tolist(), boxes_in, strict=True)):
        if name is None or (isinstance(name, float) and np.isnan(name)) or name is pd.NA or str(name) == "":
            continue
        if box is not None:
            if not np.isfinite(box).all():
                raise DataFormatError("box values must be finite numbers", path=tracks, line=line0 + i,
                                      column=BOX_COLUMNS[int(np.flatnonzero(~np.isfinite(box))[0])])
            for lo, hi in ((0, 2), (1, 3)):
                if box[hi] <= box[lo]:
                    raise DataFormatError(f"{BOX_COLUMNS[hi]} ({box[hi]:g}) must be greater than {BOX_COLUMNS[lo]} "
                                          f"({box[lo]:g}): a box is (u0, v0) top left to (u1, v1) bottom right",
                                          path=tracks, line=line0 + i, column=BOX_COLUMNS[hi])
        if not (images / str(name)).is_file():
            raise DataFormatError(f"image {images / str(name)} not found", path=tracks, line=line0 + i,
                                  column="image")
        jobs.append((i, images / str(name), box))
    kp = np.full((len(df), 33, 3), np.nan, np.float32)
    estimated = 0
    if jobs:
        from PIL import Image

        def load(i: int, path: Path) -> np.ndarray:
            try:
                with Image.open(path) as im:
                    return np.asarray(im.convert("RGB"))
            except (OSError, ValueError) as e:  # PIL's UnidentifiedImageError is an OSError
                raise DataFormatError(f"image {path} cannot be read: {e}", path=tracks, line=line0 + i,
                                      column="image") from None

        checked: set[Path] = set()
        for i, path, _ in jobs:  # every file's header, before any pose is run
            if path not in checked:
                checked.add(path)
                try:
                    Image.open(path).close()
                except (OSError, ValueError) as e:
                    raise DataFormatError(f"image {path} is not an image PIL can read: {e}", path=tracks,
                                          line=line0 + i, column="image") from None

        use_rays = has_box and intrinsics is not None  # boxes without intrinsics: crops seen straight on
        frames = [PoseFrame(jobs=[j for j, _ in run], boxes=[jobs[j][2] for j, _ in run],
                            load=lambda i=run[0][1][0], path=path: load(i, path), to_world=to_world,
                            intrinsics=intrinsics if use_rays else None)
                  for path, run in ((p, list(g)) for p, g in groupby(enumerate(jobs), key=lambda e: e[1][1]))]
        job_kp, sent = run_pose(frames, len(jobs), _fingerprint(jobs, [min_confidence, box_margin], intrinsics,
                                                                 to_world),
                                min_confidence=min_confidence, box_margin=box_margin,
                                resume=Path(resume) if resume is not None else None, progress=progress)
        kp[[i for i, _, _ in jobs]] = job_kp
        estimated = int(sent.sum())
    found = np.isfinite(kp[:, 0, 0])  # [N] rows with an estimated pose
    yaw = head_yaw_from_keypoints(kp).astype(np.float64)
    # where nothing was estimated, the table's own keypoints and head yaw stay (no data lost)
    kept = np.zeros(len(df), bool)
    if all(c in df.columns for c in KEYPOINT_COLUMNS):
        own = df[list(KEYPOINT_COLUMNS)].to_numpy(np.float32).reshape(len(df), 33, 3)
        kept |= ~found & np.isfinite(own).all((1, 2))
        kp[~found] = own[~found]
    if "head_yaw" in df.columns:
        own_yaw = df["head_yaw"].to_numpy(np.float64)
        kept |= ~found & np.isfinite(own_yaw)
        yaw = np.where(found, yaw, own_yaw)
    out = df[[c for c in df.columns if c in ALL_COLUMNS and c not in KEYPOINT_COLUMNS]].copy()
    out["head_yaw"] = yaw
    out = pd.concat([out.reset_index(drop=True),
                     pd.DataFrame(kp.reshape(len(df), -1), columns=list(KEYPOINT_COLUMNS))], axis=1)
    return Recording(out, dt=rec.dt, name=tracks.stem, source=str(tracks),
                     meta={**rec.meta, "pose": {"images": str(images), "camera": str(camera) if camera else None,
                                    "min_confidence": min_confidence, "estimated": estimated,
                                    "found": int(found.sum()), "kept": int(kept.sum())}})
