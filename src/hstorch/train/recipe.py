"""The training recipe of a shipped model: ``hst train --recipe eth_ucy-zara1``.

Every shipped model records how it was trained in the package's ``index.json`` (the whole training
config, seed included) and carries its model config in its weights file. :func:`recipe` turns both back
into the configs ``hst train`` starts from, so that one command repeats a shipped model's run (then
``hst calibrate`` chooses its spread on validation, as for the shipped one). The mode spread is put back to
the one the run trained with: the shipped file holds the spread ``hst calibrate`` chose afterwards.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..models.hst.config import HSTConfig, from_dict, to_dict
from .trainer import TrainConfig, train_config_from_dict


@dataclass(frozen=True)
class Recipe:
    name: str
    model: HSTConfig
    train: TrainConfig
    dataset: str
    scene: str | None


def _default(name: str) -> float:
    return next(f.default for f in dataclasses.fields(HSTConfig) if f.name == name)


def recipe(name: str, model_overrides: dict[str, Any] | None = None,
           train_overrides: dict[str, Any] | None = None) -> Recipe:
    """The model and training configs shipped model ``name`` was trained with, then the overrides."""
    from ..models.hst.pretrained import pretrained_info, pretrained_path
    from .checkpoint import read_model_config

    info = pretrained_info(name)
    saved_train = info.get("train")
    if not saved_train:
        raise ValueError(f"pretrained '{name}' records no training config: it has no recipe to repeat")
    if saved_train.get("init_from"):
        raise ValueError(f"pretrained '{name}' was trained on top of {saved_train['init_from']!r}; repeat that "
                         "run first and pass it as --init-from")
    model = to_dict(read_model_config(pretrained_path(name)))
    calibration = info.get("calibration") or {}
    if calibration:  # back to the spread and covariance scale it trained with (every shipped run: the defaults)
        model["mode_spread"] = calibration.get("own_spread", _default("mode_spread"))
        model["cov_scale"] = calibration.get("own_cov_scale", _default("cov_scale"))
    model_cfg = from_dict({**model, **(model_overrides or {})})
    train_overrides = dict(train_overrides or {})
    if "prior_means_only" in train_overrides and "val_metric" not in train_overrides:
        saved_train = {k: v for k, v in saved_train.items() if k != "val_metric"}  # its default follows
    train_cfg = train_config_from_dict({**saved_train, **train_overrides})
    return Recipe(name, model_cfg, train_cfg, info.get("dataset", "eth_ucy"), info.get("scene"))
