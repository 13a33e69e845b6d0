"""Training and validation sets for a benchmark, from a model config and a training config."""

from __future__ import annotations

from pathlib import Path

from ..data import eth_ucy
from ..data.dataset import WindowDataset
from ..data.readers import read_on_grid
from ..data.resample import reverse_time, stretch_time
from ..data.schema import Recording
from ..data.transforms import Transform, training_transforms
from ..data.windows import WindowSpec
from ..eval.runner import model_spec
from ..models.hst import HSTConfig
from .trainer import TrainConfig


def augmentation(cfg: TrainConfig) -> Transform:
    """The training transforms a :class:`TrainConfig` asks for."""
    return training_transforms(cfg.max_agents, cfg.rotation, cfg.translation, cfg.truncation, cfg.scale_range,
                               cfg.one_step_share, cfg.mirror, cfg.history_noise, cfg.pose_dropout)


def stretched(recs: list[Recording], cfg: TrainConfig, split: str) -> list[Recording]:
    """The recordings a split trains or validates on: first each one ``retime`` names resampled, then
    ``time_scales`` copies for train (each also played backwards with ``time_reverse``), one
    ``val_time_scale`` copy for val."""
    recs = [retimed(r, cfg.retime) for r in recs]
    scales = (cfg.time_scales or (1.0,)) if split == "train" else (cfg.val_time_scale,)
    out = [stretch_time(r, float(s)) for s in scales for r in recs]
    if split == "train" and cfg.time_reverse:
        out += [reverse_time(r) for r in out]
    return out


def retimed(rec: Recording, retime: dict[str, float] | None) -> Recording:
    """``rec`` stretched in time by the factor of the first ``retime`` key its name starts with, else as is."""
    for prefix, factor in (retime or {}).items():
        if rec.name.startswith(prefix):
            return stretch_time(rec, float(factor))
    return rec


def eth_ucy_datasets(root: str | Path, scene: str, model_cfg: HSTConfig, cfg: TrainConfig
                     ) -> tuple[WindowDataset, WindowDataset]:
    """The leave-one-out train split (augmented, partial futures allowed) and the val split (the protocol)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"--data-root {root} is not a folder; get the data with "
                                "`hst data download eth_ucy --to DIR`")
    p = eth_ucy.PROTOCOL
    if (model_cfg.num_hist, model_cfg.num_future) != (p.num_hist, p.num_future):
        raise ValueError(f"ETH/UCY needs num_hist={p.num_hist} and num_future={p.num_future}; the model config "
                         f"has {model_cfg.num_hist} and {model_cfg.num_future}")
    spec = model_spec(model_cfg, WindowSpec(model_cfg.num_hist, model_cfg.num_future, stride=1, score="future"))
    p = model_spec(model_cfg, p)
    aug = augmentation(cfg)
    train_set = WindowDataset(stretched(eth_ucy.load_split(root, scene, "train"), cfg, "train"), spec,
                              transform=aug, seed=cfg.seed)
    val_set = WindowDataset(stretched(eth_ucy.load_split(root, scene, "val"), cfg, "val"), p)
    return train_set, val_set


def _near_robot_datasets(train_recs: list, val_recs: list, what: str, model_cfg: HSTConfig, cfg: TrainConfig
                         ) -> tuple[WindowDataset, WindowDataset]:
    """The JRDB protocol on training and validation recordings: the 7 m rule, the augmentation on train."""
    from ..data import jrdb_protocol as jp
    from ..data.transforms import Compose, NearRobot

    p = model_spec(model_cfg, jp.PROTOCOL)
    if (model_cfg.num_hist, model_cfg.num_future) != (p.num_hist, p.num_future):
        raise ValueError(f"{what} needs num_hist={p.num_hist} and num_future={p.num_future} (the jrdb preset); "
                         f"the model config has {model_cfg.num_hist} and {model_cfg.num_future}")
    train_set = WindowDataset(stretched(train_recs, cfg, "train"), p,
                              transform=Compose([NearRobot(jp.NEAR_ROBOT_M), augmentation(cfg)]), seed=cfg.seed)
    return train_set, WindowDataset(stretched(val_recs, cfg, "val"), p, transform=jp.eval_transform())


def jrdb_datasets(root: str | Path, model_cfg: HSTConfig, cfg: TrainConfig) -> tuple[WindowDataset, WindowDataset]:
    """Converted JRDB (``hst data convert --format jrdb``): the train scenes with the 7 m rule and the
    authors' augmentation (at most ``max_agents`` agents, 8 in their config), and the validation scenes."""
    from ..data import jrdb_protocol as jp

    return _near_robot_datasets(jp.load_split(root, "train"), jp.load_split(root, "val"), "JRDB", model_cfg, cfg)


def crowd_datasets(root: str | Path, model_cfg: HSTConfig, cfg: TrainConfig) -> tuple[WindowDataset, WindowDataset]:
    """The synthetic crowd (``hst data synth``), with the JRDB protocol: train (augmented, the 7 m rule) and val."""
    from ..data import crowd

    return _near_robot_datasets(crowd.load_split(root, "train"), crowd.load_split(root, "val"),
                                "the crowd benchmark", model_cfg, cfg)


def table_datasets(train_files: list[str | Path], val_files: list[str | Path], model_cfg: HSTConfig,
                   cfg: TrainConfig, dt: float | None = None, resample: float | None = None,
                   split_jumps: bool = False) -> tuple[WindowDataset, WindowDataset | None]:
    """Your own recordings (any supported format): partial futures scored, the train set augmented. Each
    goes on a grid of ``resample`` seconds, else of its own ``dt`` (:func:`~hstorch.data.readers.read_on_grid`:
    logs timestamped detection by detection are resampled; ``split_jumps``: tracks cut where they jump, a
    tracker's id switch); the validation files go on the training step."""
    if not train_files:
        raise ValueError("--train-files names no file")
    spec = model_spec(model_cfg, WindowSpec(model_cfg.num_hist, model_cfg.num_future, stride=1, score="future"))
    aug = augmentation(cfg)
    train_set = WindowDataset(stretched(read_on_grid(train_files, dt, resample, split_jumps), cfg, "train"), spec,
                              transform=aug, seed=cfg.seed)
    # the validation windows on the training step, whatever the validation files' own
    val_grid = resample if resample is not None else train_set.dt
    val_set = (WindowDataset(stretched(read_on_grid(val_files, dt, val_grid, split_jumps), cfg, "val"), spec)
               if val_files else None)
    return train_set, val_set
