"""Pretrained HST weights that ship inside the package (no download at run time).

Names: ``eth_ucy-<scene>`` for the five ETH/UCY leave-one-out splits (``eth_ucy`` with ``--scene all`` in
``hst eval`` picks the right one per scene), and ``crowd-<inputs>`` for the synthetic crowd of ``hst data
synth`` (the JRDB preset and protocol; ``crowd-position``, ``crowd-head_yaw``, ``crowd-keypoints`` and
``crowd-pose``, keypoints and head yaw: models that read pose, for the studies and the keypoint path of a
robot stack; ``crowd-position-walls``, which reads the hall's walls as static scene points, for a robot's map;
docs/crowd.md). ``hstorch/pretrained/index.json`` records how each was trained.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from .model import HumanSceneTransformer

_PACKAGE = "hstorch.pretrained"


def _index() -> dict[str, dict]:
    f = resources.files(_PACKAGE) / "index.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def list_pretrained() -> list[str]:
    return sorted(_index())


def pretrained_info(name: str) -> dict:
    index = _index()
    if name not in index:
        raise ValueError(f"unknown pretrained model '{name}'; available: {', '.join(sorted(index)) or 'none'}")
    return index[name]


def pretrained_dt(name: str) -> float | None:
    """Seconds per model step of a shipped model (the ETH/UCY models: 0.4)."""
    info = pretrained_info(name)
    return info.get("dt", 0.4 if info.get("dataset") == "eth_ucy" else None)


def pretrained_path(name: str) -> Path:
    info = pretrained_info(name)
    path = Path(str(resources.files(_PACKAGE) / info["file"]))
    if not path.is_file():
        raise FileNotFoundError(f"pretrained '{name}': {path} is missing from the installed package")
    return path


def load_pretrained(name: str) -> HumanSceneTransformer:
    from ...train.checkpoint import load_model  # late import: checkpoint imports the model package

    model = load_model(pretrained_path(name))
    model.dt = pretrained_dt(name)
    return model
