"""Training: plain PyTorch with ``torch.distributed`` (see docs/training.md for why not a framework).

One loop does it all: warm-up + cosine learning rate, gradient clipping, optional bf16 autocast on the
CPU, validation on a schedule with the best checkpoint kept by the validation metric, atomic checkpoints
every few minutes and at the end, exact ``--resume``, a progress bar, TensorBoard and CSV logs, and
multi-process DDP when started by ``torchrun``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler, Subset
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from .._summary import did_you_mean
from ..data.dataset import WindowDataset, collate_scenes, require_scene_points
from ..data.schema import KEYPOINT_COLUMNS
from ..eval.metrics import MEANS_ONLY_KEYS, METRIC_KEYS
from ..eval.runner import evaluate
from ..models.hst import HSTConfig, HumanSceneTransformer
from ..models.hst.config import to_dict
from ..models.hst.loss import MODE_SELECTIONS, check_ce_nearest_share, hst_loss
from .checkpoint import load_optimizer_state, save_checkpoint

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Every training setting (defaults: the authors' ETH/UCY recipe, scaled to a CPU budget)."""

    batch_size: int = 16
    lr: float = 5e-4
    """Peak learning rate after warm-up."""
    warmup_steps: int | None = None
    """Steps of linear warm-up to ``lr``; None: a tenth of ``max_steps``, at most 1000 (the authors' 1000 at
    their run lengths; a short run or fine-tune still gets its peak learning rate and its cosine)."""
    max_steps: int = 100_000
    """Length of the cosine schedule and the step budget."""
    max_minutes: float | None = None
    """Wall-clock budget; training stops (and checkpoints) when it is spent."""
    min_lr_ratio: float = 0.0
    """The cosine decays to lr * min_lr_ratio."""
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0
    mode_selection: str = "agent"
    """'agent' (the authors' code), 'scene' (the paper's equations) or 'agent_ade' (per agent, the closest
    mean): see hstorch.models.hst.loss."""
    ce_weight: float = 1.0
    ce_nearest_share: float = 0.0
    """With mode_selection 'agent': the share of the cross-entropy whose target is each agent's closest mean
    rather than its smallest-NLL mode (ours; 0: the authors' loss). See hstorch.models.hst.loss."""
    ade_weight: float = 0.0
    """Weight of the chosen mode's mean distance to the ground truth in the loss (ours; 0: the authors' loss)."""
    max_agents: int | None = 14
    """Training agent cap with the focus-agent rule (the authors: 14 on ETH/UCY, 8 on JRDB)."""
    rotation: bool = True
    translation: float = 10.0
    truncation: bool = True
    one_step_share: float = 0.0
    """With truncation: the share of training windows cut to the current step only (ours; 0 = the authors')."""
    scale_range: tuple[float, float] | None = None
    """Stretch each training window about its centre by U(lo, hi) (positions and so speeds); None: off."""
    mirror: bool = False
    """Train on the mirror image of half the windows (ours; False: the authors'): with the random rotation,
    reflections across lines of every direction. Keypoints swap left and right, head yaw changes sign."""
    history_noise: float = 0.0
    """Gaussian noise of this many metres on every observed history position of a training window (ours; 0:
    off, the authors'); the future the loss scores stays as recorded."""
    pose_dropout: float = 0.0
    """The share of training agents whose keypoints and head yaw are hidden for the whole window (ours; 0:
    off, the authors'). See data.transforms.PoseDropout."""
    pose_after_steps: int = 0
    """Train on positions alone for this many steps first: every training batch's keypoints and head yaw
    hidden before that step (ours; 0: off, the authors'). Pose then comes in on a network that already
    reads the tracks. Validation shows pose throughout, so a checkpoint from before step K (its pose layers
    as initialised) is kept only if it scores best with pose. On the synthetic crowd it is no cure for the
    runs that stall (docs/crowd.md: they stall whatever the network reads)."""
    time_scales: tuple[float, ...] | None = None
    """Train on each recording resampled to steps of s * dt for every s listed, e.g. [1, 1.67] (ours;
    None: only as recorded): faster walking and sharper turns per step. See data.resample.stretch_time."""
    time_reverse: bool = False
    """Also train on every training recording played backwards (ours; False: the authors'): twice the
    paths, walked the other way. Positions only; see data.resample.reverse_time."""
    retime: dict[str, float] | None = None
    """Resample the recordings whose name starts with a key to steps of value x dt (still labelled dt),
    before everything else, in train and val: e.g. {"biwi_eth": 0.6} undoes the standard biwi_eth files'
    0.67 s steps labelled 0.4 s where they are training or validation data (ours; None: as published)."""
    val_time_scale: float = 1.0
    """Validate on the validation recordings stretched the same way (for a test file like biwi_eth, 1.67)."""
    bf16: bool = False
    """bf16 autocast for the forward pass (CPU or GPU); the loss is always float32."""
    seed: int = 0
    init_from: str | None = None
    """Start from these weights (a pretrained name, a run folder or a model file) with a fresh optimiser and
    schedule: fine-tuning, or a second schedule on top of a finished run. The model config must match."""
    num_workers: int = 0
    bucket_by_agents: bool = True
    """Batch windows of similar agent counts together (less padding)."""
    val_every: int = 1000
    """Validate every N steps (and at the end); 0: only at the end."""
    val_metric: str | None = None
    """The validation metric (lower is better) that picks the best checkpoint, one of
    ``hstorch.eval.metrics.METRIC_KEYS``; None: ``nll`` with ``prior_means_only`` (whose means, and so
    minADE/minFDE, do not change), else ``min_ade``."""
    val_max_windows: int | None = None
    """Validate on at most this many windows (an evenly spaced, fixed subset); the best checkpoint is chosen
    on it, and the last validation also reports the whole split (``val_full/*``)."""
    ema_decay: float | None = None
    """Validate, keep and ship an exponential moving average of the weights with this decay per step (e.g.
    0.995; ours, None: off). The decay starts low, min(ema_decay, (1 + n) / (10 + n)) after n updates, so
    the average does not remember the initial weights. Training itself uses the raw weights."""
    prior_steps: int = 3000
    """With a motion prior (``HSTConfig.motion_prior``): the steps of its fit before training (batches of
    512 agents, hstorch.train.prior)."""
    prior_windows: int = 4000
    """With a motion prior: the training windows its examples come from, drawn at random (0: every window)."""
    prior_passes: int = 1
    """With a motion prior: how many times each of those windows is drawn with the training transforms (a
    new draw per pass)."""
    prior_means_only: bool = False
    """With a motion prior: the head's mean corrections stay at zero (their gradients are zeroed), so every
    mode's mean is the anchor plus the prior's trajectory and the network learns only the mode weights and
    covariances around them (ours; False: the network corrects the means too)."""
    checkpoint_minutes: float = 5.0
    log_every: int = 20

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.max_steps < 1 or self.lr <= 0:
            raise ValueError("batch_size and max_steps must be >= 1 and lr > 0")
        if self.prior_steps < 1:
            raise ValueError(f"prior_steps must be >= 1, got {self.prior_steps!r}")
        if self.prior_windows < 0:
            raise ValueError(f"prior_windows must be >= 0 (0: every window), got {self.prior_windows!r}")
        if self.prior_passes < 1:
            raise ValueError(f"prior_passes must be >= 1, got {self.prior_passes!r}")
        if self.warmup_steps is None:
            object.__setattr__(self, "warmup_steps", min(1000, max(1, self.max_steps // 10)))  # (frozen)
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps!r}")
        if self.val_metric is None:
            object.__setattr__(self, "val_metric", "nll" if self.prior_means_only else "min_ade")  # (frozen)
        if self.val_metric not in METRIC_KEYS:
            raise ValueError(f"val_metric must be one of {METRIC_KEYS}, got {self.val_metric!r}")
        if self.prior_means_only and self.val_metric in MEANS_ONLY_KEYS:
            raise ValueError(f"val_metric {self.val_metric!r} depends on the means alone, which prior_means_only "
                             "holds fixed: it could not choose a checkpoint (use nll, ml_ade or ml_fde)")
        if self.mode_selection not in MODE_SELECTIONS:
            raise ValueError(f"mode_selection must be one of {MODE_SELECTIONS}, got {self.mode_selection!r}")
        check_ce_nearest_share(self.ce_nearest_share, self.mode_selection)
        sr = self.scale_range
        if sr is not None and (len(sr) != 2 or not 0 < sr[0] <= sr[1]):
            raise ValueError(f"scale_range must be [lo, hi] with 0 < lo <= hi, got {self.scale_range!r}")
        if not (isinstance(self.history_noise, int | float) and self.history_noise >= 0):
            raise ValueError(f"history_noise must be a number of metres >= 0, got {self.history_noise!r}")
        if self.time_scales is not None and (not self.time_scales or min(self.time_scales) <= 0):
            raise ValueError(f"time_scales must list positive factors, got {self.time_scales!r}")
        if self.retime is not None and (not isinstance(self.retime, dict) or not all(
                isinstance(k, str) and isinstance(v, int | float) and v > 0 for k, v in self.retime.items())):
            raise ValueError(f"retime must map recording-name prefixes to positive factors, got {self.retime!r}")
        if not self.val_time_scale > 0:
            raise ValueError(f"val_time_scale must be positive, got {self.val_time_scale!r}")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in (0, 1) or null, got {self.ema_decay!r}")
        # checked here, before data are read and priors fitted, not at the first step
        at_least = {"seed": 0, "num_workers": 0, "val_every": 0, "checkpoint_minutes": 0, "log_every": 1,
                    "weight_decay": 0, "ce_weight": 0, "ade_weight": 0, "translation": 0, "one_step_share": 0,
                    "min_lr_ratio": 0}
        for name, lo in at_least.items():
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not v >= lo:
                raise ValueError(f"{name} must be a number >= {lo}, got {v!r}")
        for name, lo in (("max_minutes", None), ("grad_clip", 0), ("max_agents", 0), ("val_max_windows", 0)):
            v = getattr(self, name)  # None: no limit (and 0 too where a limit of nothing means none)
            if v is not None and (not isinstance(v, int | float) or isinstance(v, bool)
                                  or not (v > 0 if lo is None else v >= lo)):
                raise ValueError(f"{name} must be {'> 0' if lo is None else '>= 0'} (or null: no limit), got {v!r}")
        if not 0 <= self.one_step_share <= 1 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("one_step_share and min_lr_ratio are shares in [0, 1], got "
                             f"{self.one_step_share!r} and {self.min_lr_ratio!r}")
        if not (isinstance(self.pose_dropout, int | float) and not isinstance(self.pose_dropout, bool)
                and 0 <= self.pose_dropout <= 1):
            raise ValueError(f"pose_dropout is a share of agents in [0, 1], got {self.pose_dropout!r}")
        if not isinstance(self.pose_after_steps, int) or isinstance(self.pose_after_steps, bool) \
                or self.pose_after_steps < 0:
            raise ValueError(f"pose_after_steps is a step count >= 0, got {self.pose_after_steps!r}")


def train_config_from_dict(d: dict[str, Any]) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"invalid train config: unknown keys {unknown}{did_you_mean(unknown, names)} (known keys: "
                         f"{sorted(names)})")
    return TrainConfig(**d)


def ema_model(model: torch.nn.Module, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """An exponential moving average of ``model``'s parameters (buffers are constants here and copied)."""

    def update(averaged: list[torch.Tensor], current: list[torch.Tensor], n: torch.Tensor) -> None:
        n_done = float(n)
        torch._foreach_lerp_(averaged, current, 1.0 - min(decay, (1.0 + n_done) / (10.0 + n_done)))

    return torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=update)


BUDGET_PROBE_STEPS = 50
"""Steps timed before ``train`` judges whether ``max_minutes`` ends the run long before ``max_steps``."""


def _warn_if_budget_cuts_schedule(cfg: TrainConfig, step: int, seconds_per_step: float,
                                  seconds_left: float) -> None:
    """Warn when the time budget will stop the run well short of ``max_steps``: the cosine would then never
    bring the learning rate down, and the model is the one of a schedule's middle."""
    reach = step + int(max(seconds_left, 0.0) / max(seconds_per_step, 1e-9))
    if reach < 0.8 * cfg.max_steps:
        where = "still warming up" if reach < cfg.warmup_steps else "not decayed"
        log.warning("at %.2f s per step the %g-minute budget ends near step %d of %d: the learning rate will "
                    "then be %.2g of its peak (%s); for the whole schedule in that time pass --max-steps %d",
                    seconds_per_step, cfg.max_minutes, reach, cfg.max_steps, lr_at(reach, cfg) / cfg.lr, where,
                    reach)


LONG_RUN_HOURS = 2.0
"""A run without ``max_minutes`` whose steps left would take longer than this is warned about."""


def _warn_if_schedule_is_long(cfg: TrainConfig, step: int, seconds_per_step: float) -> None:
    """Warn when, with no time budget, the steps left would take hours (the default ``max_steps`` is
    100,000: one to several days of a CPU)."""
    hours = (cfg.max_steps - step) * seconds_per_step / 3600
    if hours > LONG_RUN_HOURS:
        log.warning("at %.2f s per step the %d steps left take about %.0f hours, and the run has no time budget: "
                    "--max-steps or --max-minutes bounds it (it checkpoints every %g minutes; --resume continues "
                    "it)", seconds_per_step, cfg.max_steps - step, hours, cfg.checkpoint_minutes)


@dataclass
class StopRequests:
    """The stop signals a run has received (their names, in order); ``armed`` once its steps run: before,
    a signal interrupts at once, as it would without these handlers."""

    got: list[str] = dataclasses.field(default_factory=list)
    armed: bool = False

    def __bool__(self) -> bool:
        return bool(self.got)


@contextmanager
def stop_requests() -> Iterator[StopRequests]:
    """While training: Ctrl-C (SIGINT) or a scheduler's SIGTERM asks the run to stop after the step it is in,
    with a checkpoint, so that ``--resume`` continues it exactly (a second one stops it at once)."""
    stops = StopRequests()
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield stops
        return
    pid = os.getpid()

    def request(signum: int, frame: object) -> None:
        if os.getpid() != pid:  # a data-loader worker forked with this handler: the main process decides
            return
        if stops.got or not stops.armed:
            raise KeyboardInterrupt
        stops.got.append(signal.Signals(signum).name)
        log.warning("%s: stopping after this step with a checkpoint (send it again to stop at once)", stops.got[0])

    before = {sig: signal.signal(sig, request) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stops
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``lr * min_lr_ratio`` at ``max_steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = min((step - cfg.warmup_steps) / max(cfg.max_steps - cfg.warmup_steps, 1), 1.0)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


class EpochBatchSampler(Sampler[list[int]]):
    """Shuffled fixed-size batches, a permutation per (seed, epoch); rank r of w takes batches r, r+w, ...

    With ``sizes`` (agents per window), windows are grouped by size within pools of 64 batches before
    the batches are shuffled, so that a batch pads little. ``start`` skips the first batches of this rank
    (a resume in the middle of an epoch).
    """

    def __init__(self, n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1,
                 start: int = 0, sizes: np.ndarray | None = None) -> None:
        rng = np.random.default_rng([seed, epoch])
        perm = rng.permutation(n)
        full = n // batch_size
        perm = perm[: full * batch_size]
        if sizes is not None:
            pool = 64 * batch_size
            perm = np.concatenate([p[np.argsort(sizes[p], kind="stable")] for p in np.split(
                perm, range(pool, len(perm), pool))]) if len(perm) else perm
        batches = perm.reshape(full, batch_size)
        if sizes is not None:
            batches = batches[rng.permutation(full)]
        per_rank = full // world
        self.batches = [b.tolist() for b in batches[rank::world][:per_rank][start:]]

    @staticmethod
    def batches_per_epoch(n: int, batch_size: int, world: int = 1) -> int:
        return (n // batch_size) // world

    def __iter__(self):  # noqa: ANN204
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the process group when started by torchrun (WORLD_SIZE > 1), with gloo on the CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group("gloo")  # training runs on the CPU (NCCL would want CUDA tensors)
    return DistInfo(dist.get_rank(), dist.get_world_size())


class _Logs:
    """``metrics.csv`` (long format: step, name, value; appended) and TensorBoard, on the main rank.

    A resume first drops the rows logged after the resumed step.
    """

    def __init__(self, out: Path, start_step: int, enabled: bool) -> None:
        self.enabled, self.path, self.tb = enabled, out / "metrics.csv", None
        if not enabled:
            return
        rows = []
        if self.path.exists():
            with self.path.open(newline="") as f:
                rows = [r for r in csv.reader(f) if r and r[0] != "step" and int(r[0]) <= start_step]
        with self.path.open("w", newline="") as f:
            csv.writer(f).writerows([["step", "name", "value"], *rows])
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"), purge_step=start_step + 1 if start_step else None)
        except ImportError:  # tensorboard is a dependency; stay usable without it
            self.tb = None

    def log(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerows([[step, k, f"{v:.6g}"] for k, v in values.items()])
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def keep_prior_means(model: HumanSceneTransformer) -> None:
    """``TrainConfig.prior_means_only``: zero the head's mean rows and every gradient that reaches them, so
    that Adam (and weight decay, and the EMA) leaves them at zero and the means stay the prior's."""
    if model.prior is None:
        raise ValueError("prior_means_only keeps the motion prior's means: it needs motion_prior=true")
    proj = model.head.proj
    with torch.no_grad():
        proj.weight[:2].zero_()
        proj.bias[:2].zero_()
    for p in (proj.weight, proj.bias):
        rows = torch.ones(p.shape[0], *([1] * (p.dim() - 1)))
        rows[:2] = 0  # the mean's two outputs
        p.register_hook(lambda g, rows=rows: g * rows.to(g.device, g.dtype))


def train(model_cfg: HSTConfig, cfg: TrainConfig, train_set: WindowDataset, val_set: WindowDataset | None,
          out: str | Path, resume: bool = False, info: dict[str, Any] | None = None,
          progress: bool = True) -> dict[str, Any]:
    """Train an HST on ``train_set``; checkpoints under ``out/checkpoints/{latest,best}``. Ctrl-C or SIGTERM
    during the steps stops the run after the step it is in, checkpointed (:func:`stop_requests`); a second
    run on the same folder while one is going is refused (:func:`run_lock`)."""
    require_scene_points(model_cfg, train_set, val_set)  # before the run's folder is made
    with run_lock(Path(out)), stop_requests() as stops, logging_redirect_tqdm():  # warnings above the bar
        return _train(model_cfg, cfg, train_set, val_set, Path(out), resume, info, progress, stops)


LOCK_FILE = ".hst-train.lock"


@contextmanager
def run_lock(out: Path) -> Iterator[None]:
    """``out/.hst-train.lock`` (the process id) while a run writes ``out``: a second ``hst train`` on the same
    folder (the same command started twice, a resume while the run still goes) would write its checkpoints
    and logs in turn with it. A lock whose process is gone is taken over. Under torchrun, rank 0 holds it."""
    if int(os.environ.get("RANK", "0")) != 0:
        yield
        return
    out.mkdir(parents=True, exist_ok=True)
    lock = out / LOCK_FILE
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            if pid := lock_holder(out):
                raise FileExistsError(f"{out}: another hst train (process {pid}) is writing this run; wait for "
                                      "it, stop it, or train into another --out (if no such run is going, delete "
                                      f"{lock})") from None
            lock.unlink(missing_ok=True)  # its process is gone: a run killed before it could tidy up
    else:
        raise FileExistsError(f"{lock}: could not take the run's lock")
    with os.fdopen(fd, "w") as f:
        f.write(f"{os.getpid()}\n")
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def lock_holder(out: Path) -> int | None:
    """The process id of the run that holds ``out``'s lock and still runs, else None."""
    try:
        pid = int((Path(out) / LOCK_FILE).read_text().strip() or 0)
    except (OSError, ValueError):
        return None
    return pid if pid > 0 and _alive(pid) else None


def _warn_unseen_features(model_cfg: HSTConfig, train_set: WindowDataset) -> None:
    """Warn when the model reads keypoints or head yaw and no training recording holds any: those layers
    stay as initialised, and the keypoints a robot gives the model later (the Predictor, hst eval) would feed
    it noise."""
    columns = {"keypoints": KEYPOINT_COLUMNS[0], "head_yaw": "head_yaw"}
    for feature in (f for f in ("keypoints", "head_yaw") if f in model_cfg.features):
        c = columns[feature]
        if not any(c in ix.rec.tracks.columns and np.isfinite(ix.rec.tracks[c].to_numpy(np.float64)).any()
                   for ix in train_set.indices):
            keep = [f for f in model_cfg.features if f != feature]
            log.warning("the model reads %s (features %s) but the training recordings hold none: its %s layers "
                        "will learn nothing, and %s given to it later (Predictor, hst eval) would feed it noise. "
                        "Train without them: --set 'features=%s'", feature, list(model_cfg.features),
                        {"keypoints": "keypoint", "head_yaw": "head-yaw"}[feature], feature, json.dumps(keep))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _train(model_cfg: HSTConfig, cfg: TrainConfig, train_set: WindowDataset, val_set: WindowDataset | None,
           out: Path, resume: bool, info: dict[str, Any] | None, progress: bool, stops: StopRequests
           ) -> dict[str, Any]:
    dist_info = init_distributed()
    if val_set is not None and len(val_set) == 0:  # validation recordings too short for a window: none
        val_set = None
    latest, best_dir = out / "checkpoints" / "latest", out / "checkpoints" / "best"
    if dist_info.main:
        out.mkdir(parents=True, exist_ok=True)
    if len(train_set) < cfg.batch_size * dist_info.world:
        raise ValueError(f"the training set has {len(train_set)} windows, fewer than one batch per process")

    if dist_info.main and not resume and cfg.warmup_steps >= cfg.max_steps:  # (said at the run's start)
        log.warning("warmup_steps %d is not shorter than the run's %d steps: the learning rate never reaches "
                    "lr %g (at most %.3g) and never decays; set a shorter warm-up (--set warmup_steps=N)",
                    cfg.warmup_steps, cfg.max_steps, cfg.lr, lr_at(cfg.max_steps - 1, cfg))
    if dist_info.main and not resume:
        _warn_unseen_features(model_cfg, train_set)
    torch.manual_seed(cfg.seed)
    model = HumanSceneTransformer(model_cfg)
    if cfg.prior_means_only:
        keep_prior_means(model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay) if cfg.weight_decay \
        else torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, best, elapsed_before = 0, math.inf, 0.0
    t0 = time.monotonic()  # the run's clock (max_minutes, elapsed_s) counts fits before the first step too
    if resume:
        if not (latest / "model.safetensors").is_file():
            raise FileNotFoundError(f"{latest}: nothing to resume (start without --resume)")
        from safetensors.torch import load_file

        model.load_state_dict(load_file(str(latest / "model.safetensors")))
        state, rng = load_optimizer_state(latest, opt)
        step, best, elapsed_before = state["step"], state["best"], state["elapsed_s"]
        if rng is not None and dist_info.main:
            torch.set_rng_state(rng)
        elif dist_info.world > 1:  # the saved stream is rank 0's: the others take streams of their own again
            torch.manual_seed(cfg.seed + 1000 * dist_info.rank + step)
    else:
        if model_cfg.mode_anchors and not cfg.init_from:  # each mode's fixed trajectory, from the training
            # futures (init_from's weights hold their own: load_initial_weights needs every tensor)
            from .anchors import fit_mode_anchors

            fit_mode_anchors(model, train_set, seed=cfg.seed, progress=progress and dist_info.main)
        if model_cfg.motion_prior and not cfg.init_from:  # each agent's own fan, from the training futures
            from .prior import fit_motion_prior

            fit_motion_prior(model, train_set, windows=cfg.prior_windows or None, steps=cfg.prior_steps,
                             seed=cfg.seed, passes=cfg.prior_passes, progress=progress and dist_info.main)
        if cfg.init_from:
            from .checkpoint import load_initial_weights

            load_initial_weights(model, cfg.init_from)
        torch.manual_seed(cfg.seed + 1000 * dist_info.rank)  # dropout streams differ per rank
    ema = ema_model(model, cfg.ema_decay) if cfg.ema_decay else None
    if ema is not None and resume:
        from .checkpoint import load_ema_state

        load_ema_state(latest, ema)
    ddp = torch.nn.parallel.DistributedDataParallel(model) if dist_info.world > 1 else model
    scored = model if ema is None else ema.module  # the weights that are validated, kept as best and shipped
    per_epoch = EpochBatchSampler.batches_per_epoch(len(train_set), cfg.batch_size, dist_info.world)
    sizes = None
    if cfg.bucket_by_agents:
        sizes = train_set.agent_counts()
        sizes = np.minimum(sizes, cfg.max_agents) if cfg.max_agents else sizes
    logs = _Logs(out, step, dist_info.main)
    run_info = {"train": dataclasses.asdict(cfg), **(info or {})}
    if dist_info.main:
        (out / "run.json").write_text(json.dumps({"model": to_dict(model_cfg), **run_info}, indent=2) + "\n")

    def checkpoint(metrics: dict[str, float]) -> None:
        if dist_info.main:
            save_checkpoint(latest, model, {**run_info, "step": step, "metrics": metrics}, opt,
                            {"step": step, "best": best, "elapsed_s": elapsed_before + time.monotonic() - t0},
                            torch.get_rng_state(), ema=ema)

    val_subset = val_set
    if val_set is not None and cfg.val_max_windows and len(val_set) > cfg.val_max_windows:
        val_subset = Subset(val_set, np.linspace(0, len(val_set) - 1, cfg.val_max_windows).astype(int).tolist())

    def validate(final: bool = False) -> dict[str, float]:
        """Metrics on the validation subset (the same windows every time, so the best checkpoint is chosen
        like for like); at the end also on the whole split, logged as ``val_full/*``."""
        nonlocal best
        if val_set is None or not dist_info.main:
            return {}
        bar.set_description("train (validating)")  # the steps pause meanwhile: say why
        res = evaluate(scored, val_subset, k=None, batch_size=64, progress=False)
        val = {f"val/{k}": float(v) for k, v in res.items() if isinstance(v, float)}
        if res[cfg.val_metric] < best:
            best = float(res[cfg.val_metric])
            save_checkpoint(best_dir, scored, {**run_info, "step": step, "metrics": val})
        if final and val_subset is not val_set:
            full = evaluate(scored, val_set, k=None, batch_size=64, progress=False)
            val.update({f"val_full/{k}": float(v) for k, v in full.items() if isinstance(v, float)})
        bar.set_description("train")
        return val

    last_ckpt = time.monotonic()
    bar = tqdm(total=cfg.max_steps, initial=step, desc="train", unit="step", disable=not (progress and
                                                                                            dist_info.main))
    if cfg.init_from and not resume and step == 0:  # the starting weights' score: fine-tuning must beat it
        logs.log(0, validate())
    model.train()
    window_loss, window_n, window_t, window_samples = 0.0, 0, time.monotonic(), 0
    stop = step >= cfg.max_steps
    first_step, loop_t0 = step, time.monotonic()
    stops.armed = True  # from here a stop signal waits for the step's end
    while not stop:
        epoch, start = divmod(step, per_epoch)
        train_set.set_epoch(epoch)
        sampler = EpochBatchSampler(len(train_set), cfg.batch_size, cfg.seed, epoch, dist_info.rank,
                                    dist_info.world, start, sizes=sizes)
        loader = DataLoader(train_set, batch_sampler=sampler, collate_fn=collate_scenes,
                            num_workers=cfg.num_workers, generator=torch.Generator().manual_seed(cfg.seed + epoch))
        for batch in loader:
            if not batch.score_mask.any() and dist_info.world == 1:  # nothing to learn from (all filtered out)
                continue
            if step < cfg.pose_after_steps:
                batch = batch.without_pose()
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                pred = ddp(batch)
            loss = hst_loss(pred, batch.future(), batch.future_mask(), cfg.mode_selection, cfg.ce_weight,
                            cfg.ade_weight, cfg.ce_nearest_share)
            opt.zero_grad(set_to_none=True)
            loss.total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip) if cfg.grad_clip else None
            opt.step()
            if ema is not None:
                ema.update_parameters(model)
            step += 1
            window_loss += float(loss.total.detach())
            window_n += 1
            window_samples += batch.positions.shape[0] * dist_info.world
            bar.update(1)
            metrics: dict[str, float] = {}
            if step % cfg.log_every == 0 or step == cfg.max_steps:
                dt = time.monotonic() - window_t
                metrics = {"train/loss": window_loss / window_n, "train/position": float(loss.position.detach()),
                           "train/ce": float(loss.ce.detach()), "train/lr": lr_at(step - 1, cfg),
                           "train/displacement": float(loss.displacement.detach()),
                           "train/samples_per_s": window_samples / max(dt, 1e-9)}
                if grad_norm is not None:  # before clipping: how often the clip binds
                    metrics["train/grad_norm"] = float(grad_norm)
                bar.set_postfix(loss=f"{metrics['train/loss']:.3f}")
                window_loss, window_n, window_t, window_samples = 0.0, 0, time.monotonic(), 0
            if step - first_step == BUDGET_PROBE_STEPS and dist_info.main:
                per_step = (time.monotonic() - loop_t0) / BUDGET_PROBE_STEPS
                if cfg.max_minutes is not None:
                    left = cfg.max_minutes * 60 - (time.monotonic() - t0)
                    _warn_if_budget_cuts_schedule(cfg, step, per_step, left)
                else:
                    _warn_if_schedule_is_long(cfg, step, per_step)
            done = step >= cfg.max_steps
            out_of_time = cfg.max_minutes is not None and (time.monotonic() - t0) / 60 >= cfg.max_minutes
            asked = bool(stops)  # Ctrl-C or SIGTERM: a checkpoint at this step, then stop
            if dist_info.world > 1:  # every rank stops at the same step
                flag = torch.tensor([float(out_of_time), float(asked)])
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                out_of_time, asked = bool(flag[0].item()), bool(flag[1].item())
            if (cfg.val_every and step % cfg.val_every == 0 and not asked) or done or out_of_time:
                metrics.update(validate(final=done or out_of_time))
                model.train()
            if metrics:
                logs.log(step, metrics)
            if done or out_of_time or asked or (time.monotonic() - last_ckpt) / 60 >= cfg.checkpoint_minutes:
                checkpoint(metrics)
                last_ckpt = time.monotonic()
            if dist_info.world > 1:
                dist.barrier()
            if done or out_of_time or asked:
                stop = True
                break
    bar.close()
    logs.close()
    summary = {"step": step, "best_val": best, "elapsed_s": elapsed_before + time.monotonic() - t0,
               "stopped_by": stops.got[0] if stops else None, "steps_run": step - first_step}
    if dist_info.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return summary
