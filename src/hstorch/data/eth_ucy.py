"""The ETH/UCY benchmark: its leave-one-out layout, its evaluation protocol and its download.

Layout: ``<root>/<scene>/<train|val|test>/*.txt`` for the scenes eth, hotel, univ, zara1 and zara2 (the
layout of the standard Social-GAN / Trajectron++ release). Protocol: 8 observed steps (including the
current one) and 12 predicted steps at 0.4 s; every frame is a possible current frame (stride 1); every
agent present at all 20 steps of a window is scored, and every other agent seen in the history is context.
"""

from __future__ import annotations

import shutil
import urllib.error
import urllib.request
from pathlib import Path

from tqdm import tqdm

from .readers import read_eth_ucy_file
from .schema import Recording
from .windows import WindowSpec

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
PROTOCOL = WindowSpec(num_hist=8, num_future=12, stride=1, score="full")

# Where the standard files come from (the release the HST authors' README points to), pinned to a commit.
SOURCE_URL = ("https://raw.githubusercontent.com/StanfordASL/Trajectron-plus-plus/"
              "1031c7bd1a444273af378c1ec1dcca907ba59830/experiments/pedestrians/raw")

_RECORDINGS = {  # recording name -> scene whose test split it is
    "biwi_eth": "eth", "biwi_hotel": "hotel", "students001": "univ", "students003": "univ",
    "crowds_zara01": "zara1", "crowds_zara02": "zara2", "crowds_zara03": None, "uni_examples": None,
}


def split_files(scene: str) -> dict[str, list[str]]:
    """File names of each split of ``scene``, relative to ``<root>/<scene>/<split>/``."""
    check_scene(scene)
    files: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for name, test_scene in _RECORDINGS.items():
        if test_scene == scene:
            files["test"].append(f"{name}.txt")
        elif not (scene == "univ" and name in ("students001", "students003")):
            files["train"].append(f"{name}_train.txt")
            files["val"].append(f"{name}_val.txt")
    return files


def place_files(place: str, split_scene: str) -> list[str]:
    """The validation files, in ``<root>/<split_scene>/val/``, of the recordings that are ``place``'s test
    scene (eth: ``biwi_eth_val.txt``; univ: ``students001_val.txt`` and ``students003_val.txt``): the place
    that ``place``'s own model never saw, inside another split's validation set."""
    check_scene(place)
    if place == split_scene:
        raise ValueError(f"the {place} split's validation folder has no files of {place} (its test scene)")
    names = [f"{name}_val.txt" for name, test_scene in _RECORDINGS.items() if test_scene == place]
    missing = [n for n in names if n not in split_files(split_scene)["val"]]
    if missing:
        raise ValueError(f"the {split_scene} split has no validation file {', '.join(missing)}")
    return names


def check_scene(scene: str) -> None:
    if scene not in SCENES:
        raise ValueError(f"unknown ETH/UCY scene '{scene}'; choose one of {', '.join(SCENES)} or 'all'")


def load_split(root: str | Path, scene: str, split: str, dt: float | None = None) -> list[Recording]:
    """Read every recording of one split. Fails with a clear message when the folder is absent."""
    check_scene(scene)
    if split not in SPLITS:
        raise ValueError(f"unknown split '{split}'; choose one of {', '.join(SPLITS)}")
    folder = Path(root) / scene / split
    if not folder.is_dir():
        if (Path(root) / split).is_dir() and Path(root).name in SCENES:  # a scene's own folder
            raise FileNotFoundError(f"{folder}: no such folder; {root} looks like one scene's folder: pass the "
                                    f"folder above it, --data-root {Path(root).parent}")
        raise FileNotFoundError(
            f"{folder}: no such folder. --data-root must hold <scene>/<train|val|test>/*.txt; "
            f"get the files with `hst data download eth_ucy --to DIR`")
    paths = sorted(folder.glob("*.txt"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no .txt files")
    return [read_eth_ucy_file(p, dt=dt) for p in paths]


def download(to: str | Path, base_url: str = SOURCE_URL, timeout: float = 30.0) -> Path:
    """Fetch the standard leave-one-out files into ``to``; skips files already there.

    Raises ``ConnectionError`` naming the URL, and how to use a local copy instead, when offline.
    """
    to = Path(to)
    jobs = [(scene, split, name) for scene in SCENES for split, names in split_files(scene).items()
            for name in names]
    for scene, split, name in tqdm(jobs, desc="eth_ucy", unit="file"):
        dest = to / scene / split / name
        if dest.is_file() and dest.stat().st_size > 0:
            continue
        url = f"{base_url}/{scene}/{split}/{name}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".part")
        try:
            with urllib.request.urlopen(url, timeout=timeout) as r, open(tmp, "wb") as f:
                shutil.copyfileobj(r, f)
        except (urllib.error.URLError, OSError) as e:
            tmp.unlink(missing_ok=True)
            raise ConnectionError(
                f"could not fetch {url} ({getattr(e, 'reason', e)}). If this machine is offline, copy "
                f"the ETH/UCY files (layout <scene>/<train|val|test>/*.txt) from another machine and "
                f"pass that folder as --data-root DIR instead.") from e
        tmp.replace(dest)
    return to
