"""Checkpoints: safetensors for every tensor, JSON for everything else; never pickle.

A checkpoint is a folder:

* ``model.safetensors``: the weights, with the model config (JSON) in the file's metadata, so the file
  alone rebuilds the model;
* ``config.json``: ``{"model": ..., "train": ..., "step": ..., "metrics": ...}``;
* ``optimizer.safetensors`` + ``state.json`` (training checkpoints only): optimiser moments, its
  hyper-parameters, the RNG state and the loop position, for an exact ``--resume``;
* ``ema.safetensors`` (training checkpoints of runs with ``ema_decay``): the averaged weights and, in
  its metadata, how many updates they hold.

Writes are atomic: a new folder is written beside the old one, then swapped in.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from ..models.hst import HSTConfig, HumanSceneTransformer
from ..models.hst.config import from_dict, to_dict

MODEL_FILE, OPTIM_FILE, CONFIG_FILE, STATE_FILE = "model.safetensors", "optimizer.safetensors", "config.json", \
    "state.json"
EMA_FILE = "ema.safetensors"


def _atomic_dir(dest: Path, write) -> Path:  # noqa: ANN001
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        write(tmp)
        old = dest.with_name(f".{dest.name}.old-{uuid.uuid4().hex[:8]}")
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def _unwrap(model: torch.nn.Module) -> HumanSceneTransformer:
    return getattr(model, "module", model)


def save_model_file(model: torch.nn.Module, path: Path, extra: dict[str, Any] | None = None) -> None:
    m = _unwrap(model)
    meta = {"hstorch_config": json.dumps(to_dict(m.cfg))}
    if extra:
        meta["hstorch_info"] = json.dumps(extra)
    save_file({k: v.detach().contiguous().cpu() for k, v in m.state_dict().items()}, str(path), metadata=meta)


def save_checkpoint(dest: Path, model: torch.nn.Module, info: dict[str, Any],
                    optimizer: torch.optim.Optimizer | None = None, state: dict[str, Any] | None = None,
                    rng: torch.Tensor | None = None, ema: torch.optim.swa_utils.AveragedModel | None = None) -> Path:
    """Write a checkpoint folder atomically; with ``optimizer`` (and ``ema``, if the run keeps one) it can be
    resumed."""

    def write(tmp: Path) -> None:
        # the step, the run's dt and its data in the file itself: a model file copied alone stands alone
        save_model_file(model, tmp / MODEL_FILE,
                        extra={k: info.get(k) for k in ("step", "dt", "dataset", "scene") if k in info})
        (tmp / CONFIG_FILE).write_text(json.dumps({"model": to_dict(_unwrap(model).cfg), **info}, indent=2) + "\n")
        if optimizer is not None:
            sd = optimizer.state_dict()
            tensors = {f"state.{pid}.{k}": v.contiguous().cpu() for pid, s in sd["state"].items()
                       for k, v in s.items() if isinstance(v, torch.Tensor)}
            if rng is not None:
                tensors["rng.torch"] = rng
            save_file(tensors, str(tmp / OPTIM_FILE))
            scalars = {str(pid): {k: v for k, v in s.items() if not isinstance(v, torch.Tensor)}
                       for pid, s in sd["state"].items()}
            (tmp / STATE_FILE).write_text(json.dumps(
                {"param_groups": sd["param_groups"], "scalars": scalars, **(state or {})}, indent=2) + "\n")
        if ema is not None:
            save_file({k: v.detach().contiguous().cpu() for k, v in ema.module.state_dict().items()},
                      str(tmp / EMA_FILE), metadata={"updates": str(int(ema.n_averaged))})

    return _atomic_dir(dest, write)


def load_optimizer_state(src: Path, optimizer: torch.optim.Optimizer) -> tuple[dict[str, Any], torch.Tensor | None]:
    """Restore ``optimizer`` from a training checkpoint; returns the loop state and the saved torch RNG."""
    src = Path(src)
    if not (src / OPTIM_FILE).is_file():
        raise FileNotFoundError(f"{src}: no {OPTIM_FILE}; this checkpoint cannot be resumed")
    tensors = load_file(str(src / OPTIM_FILE))
    state = json.loads((src / STATE_FILE).read_text())
    per_param: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        if key.startswith("state."):
            _, pid, name = key.split(".", 2)
            per_param.setdefault(int(pid), {})[name] = v
    for pid, s in state.pop("scalars").items():
        per_param.setdefault(int(pid), {}).update(s)
    optimizer.load_state_dict({"state": per_param, "param_groups": state.pop("param_groups")})
    return state, tensors.get("rng.torch")


def load_ema_state(src: Path, ema: torch.optim.swa_utils.AveragedModel) -> None:
    """Restore the averaged weights of a run with ``ema_decay`` from its training checkpoint."""
    f = Path(src) / EMA_FILE
    if not f.is_file():
        raise FileNotFoundError(f"{f}: missing; this run was started without ema_decay (resume it without it)")
    with safe_open(str(f), framework="pt") as h:
        updates = int((h.metadata() or {}).get("updates", "0"))
    ema.module.load_state_dict(load_file(str(f)))
    ema.n_averaged.fill_(updates)


def resolve_checkpoint(path: str | Path) -> Path:
    """A run folder (its best checkpoint, else its latest), a checkpoint folder, or a model file."""
    p = Path(path)
    if p.is_file():
        return p
    for cand in (p / "checkpoints" / "best", p / "checkpoints" / "latest", p):
        if (cand / MODEL_FILE).is_file():
            return cand / MODEL_FILE
    raise FileNotFoundError(f"{p}: no checkpoint found (expected {MODEL_FILE} in checkpoints/best, "
                            "checkpoints/latest or the folder itself)")


def resolve_weights(spec: str | Path) -> Path:
    """A pretrained name (``eth_ucy-hotel``) or anything :func:`resolve_checkpoint` takes -> a model file."""
    from ..models.hst.pretrained import list_pretrained, pretrained_path

    if str(spec) in list_pretrained():
        return pretrained_path(str(spec))
    try:
        return resolve_checkpoint(spec)
    except FileNotFoundError as e:
        from .._summary import did_you_mean

        names = list_pretrained()
        raise FileNotFoundError(f"{e}; nor is '{spec}' a pretrained name ({', '.join(names)})"
                                f"{did_you_mean([str(spec)], names)}") from None


def weights_dt(spec: str | Path) -> float | None:
    """Seconds per step of the weights :func:`resolve_weights` finds for ``spec`` (a pretrained name or a
    checkpoint), as their training recorded (None: unknown)."""
    from ..models.hst.pretrained import list_pretrained, pretrained_dt

    if str(spec) in list_pretrained():
        return pretrained_dt(str(spec))
    return recorded_dt(resolve_weights(spec))


def held_out_scene(spec: str | Path) -> str | None:
    """The ETH/UCY scene the weights of ``spec`` (a pretrained name or a checkpoint) were trained without
    (leave-one-out: every other scene's recordings are among their training data); None for weights of
    another dataset, or when unknown."""
    info = _weights_info(spec)
    return info.get("scene") if info.get("dataset") == "eth_ucy" else None


def trained_dataset(spec: str | Path) -> str | None:
    """The dataset (``eth_ucy``, ``crowd``, ``jrdb``, ``table``) the weights of ``spec`` (a pretrained name or a
    checkpoint) were trained on, as their training recorded; None when unknown."""
    return _weights_info(spec).get("dataset")


def _weights_info(spec: str | Path) -> dict[str, Any]:
    """A shipped model's index entry, or what a checkpoint's training recorded (:func:`recorded_info`)."""
    from ..models.hst.pretrained import list_pretrained, pretrained_info

    return pretrained_info(str(spec)) if str(spec) in list_pretrained() else recorded_info(resolve_weights(spec))


def load_initial_weights(model: torch.nn.Module, spec: str | Path) -> Path:
    """Copy the weights of ``spec`` (see :func:`resolve_weights`) into ``model``; every tensor must match."""
    f = resolve_weights(spec)
    file_metadata(f)  # a file that is not safetensors, named
    state = load_file(str(f))
    own = model.state_dict()
    bad = sorted(k for k in own.keys() & state.keys() if own[k].shape != state[k].shape)
    missing, unexpected = sorted(own.keys() - state.keys()), sorted(state.keys() - own.keys())
    if bad or missing or unexpected:
        raise ValueError(f"{f}: its weights do not fit this model config (shape differs: {bad[:3]}, missing: "
                         f"{missing[:3]}, unexpected: {unexpected[:3]}); train with the checkpoint's own config")
    model.load_state_dict(state)
    return f


def file_metadata(model_file: str | Path) -> dict[str, str]:
    """The metadata of a safetensors file; a file that is not one is a ValueError that names it."""
    from safetensors import SafetensorError

    try:
        with safe_open(str(model_file), framework="pt") as f:
            return dict(f.metadata() or {})
    except SafetensorError as e:
        raise ValueError(f"{model_file}: not a safetensors model file ({e})") from None


def recorded_info(model_file: Path) -> dict[str, Any]:
    """What the training run recorded beside a checkpoint's model file (its ``config.json``), else in the
    file's own info metadata (a file copied alone, or written by ``hst calibrate --write``)."""
    info = Path(model_file).parent / CONFIG_FILE
    if info.is_file():
        return json.loads(info.read_text())
    return json.loads(file_metadata(model_file).get("hstorch_info", "{}"))


def recorded_dt(model_file: Path) -> float | None:
    """The dt the training run recorded for a model file (:func:`recorded_info`), if any."""
    return recorded_info(model_file).get("dt")


def read_model_config(model_file: Path) -> HSTConfig:
    meta = file_metadata(model_file)
    if "hstorch_config" not in meta:
        raise ValueError(f"{model_file}: no hstorch model config in the file's metadata")
    return from_dict(json.loads(meta["hstorch_config"]))


def write_with_config(src: Path, dest: Path, cfg: HSTConfig, info: dict[str, Any] | None = None) -> Path:
    """A copy of the model file ``src`` at ``dest`` (which may be ``src``) with ``cfg`` as its model config
    and ``info`` added to its info metadata (e.g. the run's ``dt``, so that the file stands alone); the
    weights and the rest of the metadata unchanged. ``cfg`` must fit the weights."""
    meta = file_metadata(src)
    state = load_file(str(src))
    HumanSceneTransformer(cfg).load_state_dict(state)  # it must fit
    meta["hstorch_config"] = json.dumps(to_dict(cfg))
    if info:
        meta["hstorch_info"] = json.dumps({**json.loads(meta.get("hstorch_info", "{}")), **info})
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    save_file(state, str(tmp), metadata=meta)
    tmp.replace(dest)
    return dest


def load_model(path: str | Path, map_location: str = "cpu") -> HumanSceneTransformer:
    """Rebuild a model from a run folder, a checkpoint folder or a ``model.safetensors`` file."""
    f = resolve_checkpoint(path)
    model = HumanSceneTransformer(read_model_config(f))
    missing, unexpected = model.load_state_dict(load_file(str(f), device=map_location), strict=False)
    if missing or unexpected:
        raise ValueError(f"{f}: weights do not match the config (missing {missing[:3]}, unexpected {unexpected[:3]})")
    model.dt = recorded_dt(f)  # forecast() then refuses batches of other steps
    return model.eval()
