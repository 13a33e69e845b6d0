"""Choose an HST's mode spread on a validation set.

A model trained for the NLL (or for the closest mode, under augmentation) need not place its mode means
where best-of-K scores them best: their deviations from the anchor can be too wide or too narrow.
``HSTConfig.mode_spread`` scales those deviations after the head. :func:`spread_scan` measures minADE /
minFDE on a dataset for a grid of spreads with one forward pass per batch, and :func:`choose_spread`
picks one. Likewise its covariances can be wider or narrower than the agents it is scored on call for
(trained on histories cut short, say): ``HSTConfig.cov_scale`` scales every mode's Cholesky factor, and
:func:`cov_scan` measures the NLL for a grid of scales (``choose_spread(scan, key="nll")`` picks one);
:func:`cov_step_scan` measures it per future step, and :func:`per_step_scales` gives each step a scale of
its own (on the ETH/UCY validation splits the first steps want about half the scale of the middle ones);
:func:`shared_ratio` picks one factor for several models' scales from their NLL curves (the ETH/UCY
models on the places they never saw: ``scripts/unseen_calibration.py``), and :func:`median_ratio` one
for their mode spreads by minADE.
Run them on a validation split only: a setting chosen on a test split is not a result.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch.utils.data import Subset
from tqdm import tqdm

from ..data.dataset import WindowDataset, collate_scenes, require_scene_points
from ..models.hst import HumanSceneTransformer
from ..models.hst.config import cov_scales
from ..models.registry import Forecaster
from .metrics import ade_per_mode, best_of, fde_per_mode
from .online import MIN_POINTS, SCALES, scale_log_likelihood
from .runner import bucketed_loader, checked_prediction

DEFAULT_GRID = tuple(round(0.5 + 0.05 * i, 2) for i in range(21))  # 0.5 .. 1.5


CHUNK = 8192  # rows or positions scored at a time: a large validation split stays within a few hundred MB
HOLD_BYTES = 2 << 30  # hst calibrate holds the forecasts of a split up to this size, else runs the model per scan


@dataclass(frozen=True)
class Forecasts:
    """A model's forecasts of a dataset's windows, made once and scanned many times: a row per scored agent.
    Every scan below is exact from them, since a mode spread only rescales the means' deviations from the
    anchor and a covariance scale only the Cholesky factors (``hst calibrate`` runs the model once, where
    each scan used to run it again)."""

    means: torch.Tensor  # [N, F, M, 2] at the model's own mode spread
    anchor: torch.Tensor | None  # [N, F, 2] what a spread scales the deviations from; None: anchor='origin'
    scale_tril: torch.Tensor  # [N, F, M, 2, 2] at the model's own covariance scales
    log_weights: torch.Tensor  # [N, M] float64, the scene's mode weights, log-normalised
    future: torch.Tensor  # [N, F, 2] the ground truth (NaN where unknown)
    mask: torch.Tensor  # [N, F] bool: the steps that count (a known position)
    spread: float  # the model's mode spread
    cov_scales: tuple[float, ...]  # the model's covariance scale at each future step

    def __len__(self) -> int:
        return len(self.means)

    @staticmethod
    def cat(parts: Sequence[Forecasts]) -> Forecasts:
        """Several datasets' forecasts of one model as one."""
        first = parts[0]
        if any((p.spread, p.cov_scales) != (first.spread, first.cov_scales) for p in parts):
            raise ValueError("Forecasts.cat: the parts come from models with other spreads or covariance scales")
        joined = {f.name: (None if getattr(first, f.name) is None else torch.cat([getattr(p, f.name) for p in parts]))
                  for f in fields(Forecasts) if f.name not in ("spread", "cov_scales")}
        return Forecasts(**joined, spread=first.spread, cov_scales=first.cov_scales)

    def means_at(self, spread: float | None, rows: slice = slice(None)) -> torch.Tensor:
        """``[n, F, M, 2]`` the means of ``rows`` with their deviations from the anchor at mode spread ``spread``
        (None: the model's own)."""
        if spread is None or spread == self.spread:
            return self.means[rows]
        if not spread > 0:
            raise ValueError(f"the mode spread must be a positive number, got {spread!r}")
        if self.anchor is None:
            raise ValueError("the mode spread scales deviations from an anchor: this model has anchor='origin'")
        anchor = self.anchor[rows, :, None]  # [n, F, 1, 2]
        return anchor + (self.means[rows] - anchor) * (spread / self.spread)

    def at_cov_scales(self, scales: Sequence[float]) -> Forecasts:
        """The same forecasts with the model's covariance scale of each future step set to ``scales``."""
        ratio = torch.tensor([n / o for n, o in zip(scales, self.cov_scales, strict=True)], dtype=self.scale_tril.dtype)
        return replace(self, scale_tril=self.scale_tril * ratio.view(-1, 1, 1, 1), cov_scales=tuple(map(float, scales)))


@torch.no_grad()
def forecast_batches(model: HumanSceneTransformer, dataset: WindowDataset | Subset, batch_size: int = 64,
                     progress: bool = True, desc: str = "forecasts") -> Iterator[Forecasts]:
    """``model``'s :class:`Forecasts` of ``dataset``'s scored agents, a batch at a time."""
    if len(dataset) == 0:
        raise ValueError("the dataset has no windows to calibrate on")
    require_scene_points(model.cfg, dataset)
    for batch in tqdm(bucketed_loader(dataset, batch_size), desc=desc, unit="batch", disable=not progress,
                      leave=False):
        sel = batch.score_mask  # [B, A]
        if not sel.any():
            continue
        pred = model.forecast(batch)
        b, a = sel.nonzero(as_tuple=True)
        anchor = None if model.cfg.anchor == "origin" else \
            model.anchor(batch)[:, :, :pred.means.shape[2]].float()[b, a]  # [n, F, 2]
        yield Forecasts(pred.means[b, a], anchor, pred.scale_tril[b, a], torch.log_softmax(pred.logits.double(), -1)[b],
                        batch.future()[b, a], batch.future_mask()[b, a], float(model.cfg.mode_spread),
                        cov_scales(model.cfg))


def forecast_rows(model: HumanSceneTransformer, dataset: WindowDataset | Subset, batch_size: int = 64,
                  progress: bool = True, desc: str = "forecasts") -> Forecasts:
    """``model``'s :class:`Forecasts` of ``dataset``'s scored agents, one forward pass per batch, held."""
    parts = list(forecast_batches(model, dataset, batch_size, progress, desc))
    if not parts:
        raise ValueError("no agent of the dataset is scored: nothing to calibrate on")
    return Forecasts.cat(parts)


def forecast_bytes(model: HumanSceneTransformer, dataset: WindowDataset | Subset) -> int:
    """At most what :func:`forecast_rows` of ``dataset`` holds (every agent of every window counted)."""
    counts = dataset.agent_counts() if isinstance(dataset, WindowDataset) else \
        dataset.dataset.agent_counts()[dataset.indices]
    F, M = model.cfg.num_future, model.cfg.num_modes
    return int(np.sum(counts)) * (4 * F * (6 * M + 5) + 8 * M)


def _parts(model: HumanSceneTransformer | None, data: WindowDataset | Subset | Forecasts, batch_size: int,
           progress: bool, desc: str) -> Iterable[Forecasts]:
    """``data`` itself, or the model's forecasts of it a batch at a time (run for this scan alone)."""
    if isinstance(data, Forecasts):
        return [data]
    if model is None:
        raise ValueError("a dataset to scan needs the model that forecasts it")
    return forecast_batches(model, data, batch_size, progress, desc)


def _chunks(n: int, size: int = CHUNK) -> Iterator[slice]:
    return (slice(i, min(i + size, n)) for i in range(0, n, size))


@torch.no_grad()
def spread_scan(model: HumanSceneTransformer | None, dataset: WindowDataset | Subset | Forecasts,
                grid: Sequence[float] = DEFAULT_GRID, batch_size: int = 64, progress: bool = True
                ) -> dict[float, dict[str, float]]:
    """minADE / minFDE over all modes (mean over scored agents) on ``dataset`` (or the model's
    :class:`Forecasts` of it, ``model`` then unused) for each mode spread in ``grid``: the model's mode means
    with their deviations from its anchor rescaled to that spread (the model's own spread included, so the
    entry for ``model.cfg.mode_spread`` is its plain prediction)."""
    if model is not None and model.cfg.anchor == "origin" or isinstance(dataset, Forecasts) and dataset.anchor is None:
        raise ValueError("the mode spread scales deviations from an anchor: this model has anchor='origin'")
    if any(s <= 0 for s in grid) or not grid:
        raise ValueError(f"the spreads must be positive numbers, got {list(grid)}")
    sums = {float(s): torch.zeros(2, dtype=torch.float64) for s in grid}
    scored, with_last = 0, 0  # agents scored; those with the last step (minFDE's count)
    for fc in _parts(model, dataset, batch_size, progress, "spread"):
        for rows in _chunks(len(fc)):
            gt, mask = fc.future[rows, None], fc.mask[rows, None]  # [n, 1, F, 2], [n, 1, F]: agents as scenes
            for s, acc in sums.items():
                means = fc.means_at(s, rows)[:, None]  # [n, 1, F, M, 2]
                acc[0] += best_of(ade_per_mode(means, gt, mask)).double().sum()
                acc[1] += best_of(fde_per_mode(means, gt, mask)).nan_to_num().double().sum()
        scored, with_last = scored + len(fc), with_last + int(fc.mask[:, -1].sum())
    if scored == 0:
        raise ValueError("no agent of the dataset is scored: nothing to calibrate on")
    return {s: {"min_ade": float(a[0]) / scored, "min_fde": float(a[1]) / max(with_last, 1),
                "num_agents_scored": scored}
            for s, a in sums.items()}


def widen_scan(scan_fn: Callable[[Sequence[float]], dict[float, dict[str, float]]], grid: Sequence[float],
               step: float = 0.05, most: float = 4.0, count: int = 10, key: str = "min_ade"
               ) -> tuple[dict[float, dict[str, float]], bool]:
    """``scan_fn(grid)``, then, while the least ``key`` (minADE) sits at the scanned range's top (or bottom)
    and the range can grow, ``scan_fn`` of the next ``count`` values beyond it, ``step`` apart (up to
    ``most``, down to just above 0): a scan whose best is at its edge has not found the best. Returns the
    whole scan, by value, and whether it was widened."""
    scan = dict(scan_fn(sorted(grid)))
    widened = False
    while True:
        best = min(scan, key=lambda s: scan[s][key])
        lo, hi = min(scan), max(scan)
        if best == hi and hi + step <= most + 1e-9:
            more = [round(hi + step * i, 4) for i in range(1, count + 1) if hi + step * i <= most + 1e-9]
        elif best == lo and lo - step > 1e-9:
            more = [round(lo - step * i, 4) for i in range(1, count + 1) if lo - step * i > 1e-9]
        else:
            return dict(sorted(scan.items())), widened
        scan.update(scan_fn(more))
        widened = True


def choose_spread(scan: dict[float, dict[str, float]], keep: float = 1.0, tolerance: float = 1e-3,
                  key: str = "min_ade") -> float:
    """The value of least ``key`` (minADE, in metres; ``"nll"`` for a :func:`cov_scan`), unless ``keep``'s
    (the model's current value, when scanned) is within ``tolerance`` of it: a change must be worth more
    than the scan's noise."""
    best = min(scan, key=lambda s: (scan[s][key], abs(s - keep)))
    if keep in scan and scan[keep][key] - scan[best][key] <= tolerance:
        return keep
    return best


def _position_log_likelihood(fc: Forecasts, spread: float | None, factors: Sequence[float]
                             ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """For each chunk of the scored positions: their future steps ``[n]`` and their log-likelihood ``[n, S]``
    under the mixture with every Cholesky factor times each of ``factors`` (float64; the means at mode
    spread ``spread``)."""
    for rows in _chunks(len(fc), max(CHUNK // fc.mask.shape[1], 1)):
        r, f = fc.mask[rows].nonzero(as_tuple=True)  # positions: rows of the chunk, future steps
        if not len(r):
            continue
        means = fc.means_at(spread, rows)[r, f].double()  # [n, M, 2]
        yield f, scale_log_likelihood(fc.future[rows][r, f].double(), means, fc.scale_tril[rows][r, f].double(),
                                      fc.log_weights[rows][r], factors)


@torch.no_grad()
def cov_scan(model: HumanSceneTransformer | None, dataset: WindowDataset | Subset | Forecasts,
             grid: Sequence[float] = DEFAULT_GRID, spread: float | None = None, batch_size: int = 64,
             progress: bool = True) -> dict[float, dict[str, float]]:
    """NLL on ``dataset`` (or the model's :class:`Forecasts` of it; mean over the scored agents' known future
    steps, as :func:`~.runner.evaluate` averages it) for each covariance scale in ``grid``: every mode's
    Cholesky factor rescaled to that ``cov_scale``, with the means at mode spread ``spread`` (None: the
    model's own). With the model's own spread, the entry at the model's own scale is its plain NLL. For a
    model with a scale per future step the grid holds levels (:func:`~hstorch.models.hst.config.cov_level`):
    each keeps the steps' ratios, its scales the model's own times the level over theirs."""
    if any(s <= 0 for s in grid) or not grid:
        raise ValueError(f"the covariance scales must be positive numbers, got {list(grid)}")
    grid = [float(s) for s in grid]
    total, steps = torch.zeros(len(grid), dtype=torch.float64), 0
    for fc in _parts(model, dataset, batch_size, progress, "covariance"):
        level = math.exp(float(np.log(fc.cov_scales).mean()))  # cov_level: the model's, its steps' ratios kept
        for _, ll in _position_log_likelihood(fc, spread, [s / level for s in grid]):
            total -= ll.sum(0)
            steps += len(ll)
    if steps == 0:
        raise ValueError("no agent of the dataset is scored: nothing to calibrate on")
    return {s: {"nll": float(a) / steps, "num_steps_scored": steps} for s, a in zip(grid, total, strict=True)}


@torch.no_grad()
def cov_step_scan(model: HumanSceneTransformer | None, dataset: WindowDataset | Subset | Forecasts,
                  factors: Sequence[float] = SCALES, spread: float | None = None, batch_size: int = 64,
                  progress: bool = True, step_scales: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per future step, the log-likelihood of the scored agents' known positions under the mixture with
    every mode's Cholesky factors times each of ``factors`` (on the model's own scales), on ``dataset`` (or
    the model's :class:`Forecasts` of it), the means at mode spread ``spread`` (None: the model's own).
    Returns the sums ``[F, len(factors)]`` and the positions counted at each step ``[F]``: the NLL at
    factor 1 over all steps, ``-sums[:, k1].sum() / counts.sum()``, is :func:`cov_scan`'s at the model's
    own scale. ``step_scales``: the model's covariance scale per future step set to these first."""
    if not factors or min(factors) <= 0:
        raise ValueError(f"the covariance factors must be positive numbers, got {list(factors)}")
    sums = counts = None
    for fc in _parts(model, dataset, batch_size, progress, "covariance per step"):
        fc = fc if step_scales is None else fc.at_cov_scales(step_scales)
        F = fc.mask.shape[1]
        if sums is None:
            sums, counts = np.zeros((F, len(factors))), np.zeros(F, dtype=np.int64)
        for f, ll in _position_log_likelihood(fc, spread, factors):
            np.add.at(sums, f.numpy(), ll.numpy())
            counts += np.bincount(f.numpy(), minlength=F)
    if sums is None or counts.sum() == 0:
        raise ValueError("no agent of the dataset is scored: nothing to calibrate on")
    return sums, counts


def per_step_scales(sums: np.ndarray, cfg_scales: Sequence[float], level: float,
                    factors: Sequence[float] = SCALES, counts: np.ndarray | None = None,
                    min_positions: int = MIN_POINTS) -> tuple[tuple[float, ...], np.ndarray, np.ndarray]:
    """Each future step's covariance scale from :func:`cov_step_scan`'s ``sums`` ``[F, S]`` over ``factors``
    on the model's own scales ``cfg_scales`` ``[F]``: the steps' ratios from the factors of greatest
    likelihood at each step (``b``) over the one factor of greatest likelihood for all steps (``c``), applied
    to ``level``: step f's scale is ``level * b_f / c`` (times the model's own ratios between steps, for a
    model with a scale per step). With the level of least NLL that is each step's best scale; with the
    model's own level its overall spread is kept and only the ratios between steps change. A step with
    fewer than ``min_positions`` of :func:`cov_step_scan`'s ``counts`` scored (a short log's last steps)
    takes ``c``. Returns the scales and the indices ``b``, ``c``."""
    sums = np.asarray(sums)
    best, one = sums.argmax(1), sums.sum(0).argmax()  # [F], a scalar
    if counts is not None:
        best = np.where(np.asarray(counts) >= min_positions, best, one)
    ratio = np.asarray(factors)[best] / factors[one]
    own = np.asarray(cfg_scales, dtype=float)
    own_level = math.exp(np.log(own).mean())
    return tuple(float(x) for x in level * (own / own_level) * ratio), best, np.asarray(one)


def stranger_pairs(model: Forecaster, dataset: WindowDataset | Subset, radii: Sequence[float],
                   batch_size: int = 64, progress: bool = True, desc: str = "pairs"
                   ) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """``{radius: (chances, came_within)}``: the chance each pair of strangers is within ``radius`` at each
    known future step (each scored agent whose whole future is known taken for a robot on its true path,
    as ``hst eval --collision-radius`` scores them: :func:`~.collision.collision_metrics`) and whether they
    were, over every window of ``dataset``, in one pass of the model: what :func:`~.collision.fit_collision_map`
    fits a :class:`~.collision.CollisionMap` on."""
    from .collision import check_radius, collision_metrics

    for r in radii:
        check_radius(r)
    require_scene_points(getattr(model, "cfg", None), dataset)
    got: dict[float, tuple[list, list]] = {float(r): ([], []) for r in radii}
    for batch in tqdm(bucketed_loader(dataset, batch_size), desc=desc, unit="batch", disable=not progress,
                      leave=False):
        if not batch.score_mask.any():
            continue
        with torch.inference_mode():
            pred = checked_prediction(model.forecast(batch), batch, model)
        F = pred.means.shape[2]
        for r, (chance, hit) in got.items():
            res = collision_metrics(pred.means, pred.scale_tril, pred.probs, batch.future()[:, :, :F],
                                    batch.future_mask()[:, :, :F], r, batch.history())
            keep = torch.isfinite(res["collision_strangers_predicted"])
            chance.append(res["collision_strangers_predicted"][keep].numpy())
            hit.append(res["collision_strangers_observed"][keep].numpy().astype(bool))
    return {r: (np.concatenate(c) if c else np.zeros(0), np.concatenate(h) if h else np.zeros(0, bool))
            for r, (c, h) in got.items()}


def robot_pairs(model: Forecaster, dataset: WindowDataset | Subset, radii: Sequence[float],
                batch_size: int = 64, progress: bool = True, desc: str = "pairs"
                ) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """As :func:`stranger_pairs`, for the robot itself: the chance each person is within ``radius`` of the
    robot on the path its recording carries (``meta["robot"]``, :attr:`~hstorch.data.windows.Scene.robot`)
    at each future step where both are known, and whether they were: a robot's own case, where people
    may keep out of its way (or not) as they do not of each other's. ValueError naming a recording of
    ``dataset`` that carries no robot path."""
    from .collision import chances_around, check_radius

    for r in radii:
        check_radius(r)
    base = dataset.dataset if isinstance(dataset, Subset) else dataset
    if missing := [ix.rec.name for ix in base.indices if not ix.has_robot]:
        raise ValueError(f"{len(missing)} recording(s) carry no robot path (meta robot), which the robot's pairs "
                         f"are scored on: {', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''}")
    require_scene_points(getattr(model, "cfg", None), dataset)

    def collate(scenes: Sequence) -> tuple:
        return collate_scenes(scenes), np.stack([sc.robot for sc in scenes]).astype(np.float64)  # [B, T, 2]

    got: dict[float, tuple[list, list]] = {float(r): ([], []) for r in radii}
    for batch, robot in tqdm(bucketed_loader(dataset, batch_size, collate=collate), desc=desc, unit="batch",
                             disable=not progress, leave=False):
        with torch.inference_mode():
            pred = checked_prediction(model.forecast(batch), batch, model)
        F, H = pred.means.shape[2], batch.num_hist
        mu, tril = pred.means.double(), pred.scale_tril.double()
        cov = (tril @ tril.transpose(-1, -2)).numpy()  # [B, A, F, M, 2, 2]
        w = pred.probs.double().numpy()  # [B, M]
        truth = batch.future()[:, :, :F].double().numpy()  # [B, A, F, 2]
        centre = robot[:, H:H + F]  # [B, F, 2] the robot at the future steps (NaN: not known there)
        for r, (chance, hit) in got.items():
            p, dist, known = chances_around(mu.numpy(), cov, truth, centre, r)  # [B, A, F, M], [B, A, F] x 2
            ok = known & np.isfinite(centre).all(-1)[:, None]  # [B, A, F]
            chance.append(np.einsum("baFm,bm->baF", p, w)[ok])
            hit.append((dist <= r)[ok])
    return {r: (np.concatenate(c) if c else np.zeros(0), np.concatenate(h) if h else np.zeros(0, bool))
            for r, (c, h) in got.items()}


def held_out_maps(parts: Sequence[dict[float, tuple[np.ndarray, np.ndarray]]], radii: Sequence[float],
                  kind: str = "strangers") -> tuple[dict[float, tuple[np.ndarray, ...]], list]:
    """The held-out check of a :class:`~.collision.CollisionMap` on two halves of a dataset's pairs
    (``parts``: :func:`stranger_pairs` or :func:`robot_pairs` of each half): each half's chances mapped by
    the map fitted on the other half, the halves pooled, ``{radius: (chances, mapped, came_within)}``, at
    the ``radii`` where someone came that close in both halves; and the two maps (the first scores half 0,
    fitted on half 1). Empty, and no maps, where no radius has both."""
    from .collision import fit_collision_map

    both = [r for r in radii if all(p[r][1].any() for p in parts)]
    if not both:
        return {}, []
    maps = [fit_collision_map({r: parts[1 - k][r] for r in both}, kind=kind) for k in (0, 1)]
    held = {r: tuple(np.concatenate(x) for x in zip(*[(parts[k][r][0], maps[k](parts[k][r][0], r), parts[k][r][1])
                                                      for k in (0, 1)], strict=True)) for r in both}
    return held, maps


def recording_halves(dataset: WindowDataset | Subset) -> tuple[Subset, Subset] | None:
    """The windows of ``dataset`` in two halves by recording (even and odd in its order), for a held-out
    check; None unless both halves have windows."""
    base, idx = (dataset.dataset, np.asarray(dataset.indices)) if isinstance(dataset, Subset) else (
        dataset, np.arange(len(dataset)))
    if not isinstance(base, WindowDataset):
        return None
    rec = np.searchsorted(base._cum, idx, side="right") - 1  # each window's recording
    halves = tuple(Subset(base, idx[rec % 2 == k].tolist()) for k in (0, 1))
    return halves if all(len(h) for h in halves) else None


def held_out_step_gain(halves: Sequence[tuple[np.ndarray, np.ndarray]], factors: Sequence[float] = SCALES,
                       min_positions: int = MIN_POINTS) -> float:
    """How much better per-step factors do than one factor for all steps on data they were not chosen on:
    ``halves`` is :func:`cov_step_scan`'s ``(sums, counts)`` on each of two halves; the factors of each half
    (:func:`per_step_scales`' ``b`` and ``c``) scored on the other, the NLL at ``c`` less that at ``b``, summed
    both ways, per scored position (nats; positive: the steps' ratios carry over)."""
    gain, n = 0.0, 0
    for (fit, fit_n), (score, score_n) in ((halves[0], halves[1]), (halves[1], halves[0])):
        gain += _step_gain(fit, fit_n, score, factors, min_positions)
        n += int(np.sum(score_n))
    return gain / max(n, 1)


def _step_gain(fit: np.ndarray, fit_n: np.ndarray, score: np.ndarray, factors: Sequence[float],
               min_positions: int) -> float:
    """The log-likelihood ``score`` (a :func:`cov_step_scan`'s sums) gains at the per-step factors fitted on
    ``fit`` over the one factor fitted there for all steps."""
    _, b, c = per_step_scales(fit, np.ones(len(fit)), 1.0, factors, fit_n, min_positions)
    return float(score[np.arange(len(b)), b].sum() - score[:, int(c)].sum())


def pool_steps(parts: Iterable[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Several :func:`cov_step_scan` results ``(sums, counts)`` as one, each weighing the same: its sums over
    its number of scored positions, added up, and the counts added up (for :func:`per_step_scales`)."""
    parts = list(parts)
    if not parts:
        raise ValueError("nothing to pool")
    sums = sum(np.asarray(s, dtype=float) / max(int(np.sum(n)), 1) for s, n in parts)
    return sums, sum(np.asarray(n) for _, n in parts)


def held_out_part_gains(parts: Mapping[str, tuple[np.ndarray, np.ndarray]], factors: Sequence[float] = SCALES,
                        min_positions: int = MIN_POINTS) -> dict[str, float]:
    """Leave one out: for each named :func:`cov_step_scan` result, the per-step factors and the one factor
    for all steps fitted on the others (:func:`pool_steps`), and how much better the former do on it, per
    scored position (nats; positive: the steps' ratios carry over to it). Needs two parts or more."""
    if len(parts) < 2:
        raise ValueError(f"a held-out check needs two parts or more, got {sorted(parts)}")
    gains = {}
    for name, (score, n) in parts.items():
        fit, fit_n = pool_steps(p for k, p in parts.items() if k != name)
        gains[name] = _step_gain(fit, fit_n, np.asarray(score), factors, min_positions) / max(int(np.sum(n)), 1)
    return gains


def _shared_factors(curves: Mapping[str, Mapping[float, float]], exclude: str | None
                    ) -> tuple[dict[str, Mapping[float, float]], list[float]]:
    """The curves but ``exclude``'s, and the factors every one of them scanned (1 among them), ascending."""
    used = {name: c for name, c in curves.items() if name != exclude}
    if not used:
        raise ValueError(f"no curve to choose from: {sorted(curves)} less {exclude!r}")
    common = sorted(set.intersection(*(set(map(float, c)) for c in used.values())))
    if 1.0 not in common:
        raise ValueError("every curve must have the factor 1 (the values as they are)")
    return used, common


def shared_ratio(curves: Mapping[str, Mapping[float, float]], exclude: str | None = None, tolerance: float = 0.01
                 ) -> tuple[float, dict[float, float]]:
    """One factor for several models' covariance scales: ``curves`` maps a name to the NLL at each factor
    ``r`` (each model's own scale times ``r``); the factor of least mean NLL over the curves but
    ``exclude``'s, on the factors every one of them scanned, unless the mean at 1 is within ``tolerance``
    of it. Returns the factor and the mean curve."""
    used, common = _shared_factors(curves, exclude)
    mean = {r: sum(c[r] for c in used.values()) / len(used) for r in common}
    return choose_spread({r: {"nll": v} for r, v in mean.items()}, keep=1.0, tolerance=tolerance, key="nll"), mean


def median_ratio(curves: Mapping[str, Mapping[float, float]], exclude: str | None = None, min_gain: float = 0.005
                 ) -> tuple[float, dict[float, float]]:
    """One factor for several models' mode spreads: ``curves`` maps a name to the minADE at each factor
    ``r`` (each model's own spread times ``r``); the factor, among those every curve but ``exclude``'s
    scanned, nearest the median of those curves' best factors (robust to one curve far from the rest),
    unless it leaves their minADE, each relative to its own at 1 and then averaged, less than ``min_gain``
    better. Returns the factor and that mean relative curve."""
    used, common = _shared_factors(curves, exclude)
    mid = statistics.median(min(c, key=c.get) for c in used.values())
    r = min(common, key=lambda x: (abs(x - mid), abs(x - 1.0)))
    mean = {x: sum(c[x] / c[1.0] for c in used.values()) / len(used) for x in common}
    return (r if mean[r] <= 1 - min_gain else 1.0), mean
