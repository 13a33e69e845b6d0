"""Online covariance calibration: a scale for every mode's covariances at each future step, chosen as a
robot goes from how its own past forecasts came out.

A model's spreads are fitted to the places it was trained on, and a new place can be far more or far less
predictable: on the ETH/UCY validation files of the places each shipped model never saw, the scale of least
NLL runs from 0.5 to 2.2 (docs/results.md, "A covariance scale for a place the model never saw"), and no
scale chosen offline suits them all. A robot does not need to guess: a forecast made at time t is scored
once its horizon has passed, by the positions the tracker has seen since. :class:`OnlineCovScale` keeps,
for each future step and each scale of a fixed grid, the summed log-likelihood of every scored position
at that step under the mixture with every Cholesky factor times that scale (the means and weights as
predicted), and serves each step the scale of the highest sum. It uses the past only: what a forecast at
time t gets was learnt from positions seen before t.

:meth:`hstorch.Predictor.predict` applies it with ``Predictor(..., online_cov_scale=True)``;
:func:`online_nll` replays a benchmark's windows in time order to measure what it gives (``hst eval
--online-cov-scale``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ..data.dataset import SceneBatch, WindowDataset, collate_scenes, require_scene_points
from ..models.registry import Forecaster
from ..prediction import Prediction
from .collision import CollisionMap, collision_metrics, collision_skill
from .metrics import coverage_key, hdr_level
from .runner import BucketBatchSampler, MetricAccumulator, checked_prediction, metrics_result, score_batch

SCALES: tuple[float, ...] = tuple(float(s) for s in np.exp(np.linspace(math.log(0.25), math.log(4.0), 49)))
"""The scales tried: 0.25 to 4, 49 of them evenly spaced in log (about 6% apart); 1 is among them."""

MIN_POINTS = 20.0
"""Scored positions at a future step (20 people's) needed before that step's scale leaves 1."""

HALF_LIFE = 600.0
"""Seconds after which a scored position counts half: a robot that moves on to another place forgets the
last one in tens of minutes."""


def scale_log_likelihood(points: torch.Tensor, means: torch.Tensor, tril: torch.Tensor, log_w: torch.Tensor,
                         scales: Sequence[float] = SCALES) -> torch.Tensor:
    """``[N, S]`` log density of ``points`` ``[N, 2]`` under 2-D mixtures of ``means`` ``[N, M, 2]``, lower
    Cholesky factors ``tril`` ``[N, M, 2, 2]`` and log weights ``log_w`` ``[N, M]`` (normalised), with every
    Cholesky factor times each of ``scales``: ``log sum_m w_m N(x; mu_m, s^2 Sigma_m)``."""
    a, b, c = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]  # [N, M]
    d = points[:, None] - means  # [N, M, 2]
    z1 = d[..., 0] / a
    z2 = (d[..., 1] - b * z1) / c
    q = z1 * z1 + z2 * z2  # [N, M] squared Mahalanobis distance at scale 1
    base = log_w - torch.log(a * c) - math.log(2 * math.pi)  # [N, M]
    s = torch.as_tensor(scales, dtype=q.dtype, device=q.device)  # [S]
    return torch.logsumexp(base[:, None] - 2 * torch.log(s)[None, :, None]
                           - 0.5 * q[:, None] / (s * s)[None, :, None], -1)  # [N, S]


class OnlineCovScale:
    """For each of ``steps`` future steps, the covariance scale of highest log-likelihood over the scored
    positions at that step seen so far (each counting ``0.5 ** (age / half_life)``); 1 at a step until
    ``min_points`` of them (in that count) are in. The steps get scales of their own: a model can be too
    sure of the next second and not sure enough of the fifth (on the ETH/UCY validation splits one scale
    per step gave 0.04 to 0.08 nats more than one for all, docs/results.md)."""

    def __init__(self, steps: int = 1, scales: Sequence[float] = SCALES, min_points: float = MIN_POINTS,
                 half_life: float | None = HALF_LIFE) -> None:
        if not scales or min(scales) <= 0:
            raise ValueError(f"scales must be positive numbers, got {scales!r}")
        if half_life is not None and not half_life > 0:
            raise ValueError(f"half_life must be positive seconds or None, got {half_life!r}")
        if not (isinstance(steps, int) and steps >= 1):
            raise ValueError(f"steps must be a whole number >= 1, got {steps!r}")
        self.steps, self.scales = steps, np.asarray(scales, dtype=np.float64)
        self.min_points, self.half_life = float(min_points), half_life
        self.reset()

    def reset(self) -> None:
        """Forget every scored position."""
        self.log_likelihood = np.zeros((self.steps, len(self.scales)))  # [F, S] summed (decayed) per step
        self.points = np.zeros(self.steps)  # [F] their (decayed) counts
        self.time: float | None = None

    def __repr__(self) -> str:
        sc = self.scale
        return (f"OnlineCovScale({self.steps} step(s), scale {sc[0]:.3g}" + (f" .. {sc[-1]:.3g}" if self.steps > 1
                else "") + f", from {self.points.sum():.0f} scored positions)")

    def state_dict(self) -> dict:
        """What it has learnt, as plain numbers (``json.dumps`` takes it): a robot that restarts in the
        same place picks up where it stopped with :meth:`load_state_dict`."""
        return {"steps": self.steps, "scales": self.scales.tolist(), "log_likelihood": self.log_likelihood.tolist(),
                "points": self.points.tolist(), "time": self.time, "min_points": self.min_points,
                "half_life": self.half_life}

    def load_state_dict(self, state: dict) -> None:
        """Take up a :meth:`state_dict`; its steps and scales must be this one's."""
        saved = np.asarray(state["scales"], dtype=np.float64)
        if saved.shape != self.scales.shape or not np.allclose(saved, self.scales, rtol=1e-9, atol=0):
            raise ValueError("the saved calibration was learnt over other scales: "
                             f"{len(saved)} from {saved[0]:g} to {saved[-1]:g}, "
                             f"here {len(self.scales)} from {self.scales[0]:g} to {self.scales[-1]:g}")
        if state["steps"] != self.steps:
            raise ValueError(f"the saved calibration is for {state['steps']} future steps, this one for {self.steps}")
        self.log_likelihood = np.asarray(state["log_likelihood"], dtype=np.float64).reshape(self.steps, -1)
        self.points = np.asarray(state["points"], dtype=np.float64)
        self.time, self.min_points, self.half_life = state["time"], float(state["min_points"]), state["half_life"]

    def decay_to(self, t: float) -> None:
        """Age the sums to time ``t`` (seconds; never backwards)."""
        if self.time is not None and self.half_life is not None and t > self.time:
            f = 0.5 ** ((t - self.time) / self.half_life)
            self.log_likelihood *= f
            self.points *= f
        self.time = t if self.time is None else max(self.time, t)

    def add(self, t: float, log_likelihood: np.ndarray, points: np.ndarray) -> None:
        """Add, at time ``t``, the summed log-likelihoods ``[F, S]`` of ``points`` ``[F]`` scored positions
        at each step."""
        self.decay_to(t)
        self.log_likelihood += np.asarray(log_likelihood, dtype=np.float64).reshape(self.steps, -1)
        self.points += np.asarray(points, dtype=np.float64).reshape(self.steps)

    def observe(self, t: float, points: torch.Tensor, means: torch.Tensor, tril: torch.Tensor,
                log_w: torch.Tensor, step: torch.Tensor) -> None:
        """Score the positions ``points`` ``[N, 2]`` seen at (or by) time ``t`` against their forecasts
        (:func:`scale_log_likelihood`'s arguments), each at its future ``step`` ``[N]`` (0-based)."""
        if len(points):
            ll = scale_log_likelihood(points.double(), means.double(), tril.double(), log_w.double(), self.scales)
            step = step.long()
            sums = torch.zeros(self.steps, len(self.scales), dtype=torch.float64).index_add_(0, step, ll)
            self.add(t, sums.numpy(), torch.bincount(step, minlength=self.steps).numpy())

    @property
    def index(self) -> np.ndarray:
        """``[F]`` the index in ``scales`` of the scale served now at each step."""
        one = int(np.argmin(np.abs(np.log(self.scales))))
        return np.where(self.points >= self.min_points, self.log_likelihood.argmax(-1), one)

    @property
    def scale(self) -> np.ndarray:
        """``[F]`` the scale to multiply every mode's Cholesky factor by at each step now (its covariance by
        the square)."""
        return self.scales[self.index]


def served_scales(calib: OnlineCovScale, log_likelihood: np.ndarray, points: np.ndarray, now: np.ndarray,
                  known: np.ndarray) -> np.ndarray:
    """``[W, F]`` the index (in ``calib.scales``) of the scale each window is served at each step, replayed
    in time order: window w, made at time ``now[w]``, gets the scales learnt from the windows whose futures
    were over by then (``known[v] <= now[w]``, each adding its summed log-likelihoods ``[F, S]`` and its
    ``points`` ``[F]`` at ``known[v]``). ``calib`` ends with all of them in."""
    by_known = np.argsort(known, kind="stable")
    out = np.empty((len(now), calib.steps), np.int64)
    j = 0
    for w in np.argsort(now, kind="stable"):
        while j < len(by_known) and known[by_known[j]] <= now[w]:  # futures over by now: known to the robot
            v = by_known[j]
            calib.add(float(known[v]), log_likelihood[v], points[v])
            j += 1
        calib.decay_to(float(now[w]))
        out[w] = calib.index
    for v in by_known[j:]:
        calib.add(float(known[v]), log_likelihood[v], points[v])
    return out


@torch.no_grad()
def online_nll(model: Forecaster, dataset: WindowDataset, batch_size: int = 64, agent_budget: int | None = 256,
               progress: bool = True, desc: str = "online", scales: Sequence[float] = SCALES,
               min_points: float = MIN_POINTS, half_life: float | None = HALF_LIFE,
               coverage: Sequence[float] = (), on_batch: Callable[[list, SceneBatch, Prediction], None] | None = None,
               collision_radius: float | None = None, collision_map: CollisionMap | None = None) -> dict:
    """The NLL of ``model`` over ``dataset`` (per scored agent-step, as ``evaluate``'s ``nll``) with the
    covariance scales :class:`OnlineCovScale` serves, one calibration per recording replayed in time order:
    the window whose current step is k gets the scales learnt from the windows whose futures ended by
    step k. Returns ``nll`` (scale 1, the protocol's figure), ``nll_online``, ``num_positions`` (the scored
    agent-steps both average over), ``cov_scale_online_steps`` (``[F]``, each step's last scale, the
    geometric mean over recordings) and ``cov_scale_online`` (their geometric mean over the steps); for
    each level P of ``coverage``, ``coverage_<100 P>_online``: how often the truth lies inside the P
    highest-density region of the mixture at the scales served (once a recording's scales are known, from
    its predictions kept in memory: one recording's at a time). ``on_batch(keys, batch, prediction)`` sees
    every batch's checked prediction, with its windows' ``(recording, timestamp, agent_ids)``
    (:func:`evaluate_online` scores them as ``evaluate`` would). ``collision_radius``: also the
    calibration of the chance of a collision at the scales served (:func:`~.collision.collision_metrics`'
    figures with ``_online`` after them: ``collision_predicted_online``, ...)."""
    H, T, F = dataset.spec.num_hist, dataset.spec.num_steps, dataset.spec.num_future
    dt = float(dataset.dt or 1.0)
    one = int(np.argmin(np.abs(np.log(np.asarray(scales)))))
    total, total_one, count, finals = 0.0, 0.0, 0, []
    inside = np.zeros(len(coverage))  # [P] scored positions inside each region
    collisions = MetricAccumulator()  # at the scales served (collision_radius)
    bar = tqdm(total=len(dataset), desc=desc, unit="window", disable=not progress, leave=False)
    for r, index in enumerate(dataset.indices):
        windows = dataset.windows_of(r)
        if not len(windows):
            continue
        ll = np.zeros((len(windows), F, len(scales)))  # [W, F, S] summed over each window's scored agents
        n = np.zeros((len(windows), F))  # [W, F]
        batches = BucketBatchSampler(np.asarray(index.agent_counts()), batch_size, agent_budget)
        kept: list[tuple[list[int], torch.Tensor, torch.Tensor, torch.Tensor, Prediction]] = []  # for below
        for idx, keys, batch, pred in _predictions(model, dataset, windows, batches, bar):
            if on_batch is not None:
                on_batch(keys, batch, pred)
            future, mask = batch.future(), batch.future_mask()
            if coverage or collision_radius is not None:
                kept.append((idx, batch.history(), future, mask, pred))
            b, a, f = torch.nonzero(mask, as_tuple=True)  # scored and seen
            curve = scale_log_likelihood(future[b, a, f].double(), pred.means[b, a, f].double(),
                                         pred.scale_tril[b, a, f].double(),
                                         torch.log_softmax(pred.logits.double(), -1)[b], scales)  # [K, S]
            cell = b * F + f
            sums = torch.zeros(len(idx) * F, len(scales), dtype=torch.float64).index_add_(0, cell, curve)
            ll[idx] = sums.view(len(idx), F, -1).numpy()
            n[idx] = torch.bincount(cell, minlength=len(idx) * F).view(len(idx), F).numpy()
        calib = OnlineCovScale(F, scales, min_points, half_life)
        starts = np.asarray(index.starts)
        k = served_scales(calib, ll, n, (starts + H - 1) * dt, (starts + T - 1) * dt)  # [W, F]
        total += float(np.take_along_axis(ll, k[..., None], -1).sum())
        total_one += float(ll[..., one].sum())
        count += int(n.sum())
        finals.append(calib.scale)
        for idx, history, future, mask, pred in kept:  # each step's Cholesky factors times the scale it was served
            factor = torch.as_tensor(calib.scales[k[idx]], dtype=pred.scale_tril.dtype)  # [B, F]
            scaled = Prediction(pred.means, pred.scale_tril * factor[:, None, :, None, None, None], pred.logits)
            if coverage:
                level = hdr_level(scaled, future, mask)[mask]  # [K]
                inside += (level[None] <= torch.as_tensor(coverage)[:, None]).sum(1).numpy()
            if collision_radius is not None:
                collisions.update(collision_metrics(scaled.means, scaled.scale_tril, scaled.probs, future, mask,
                                                    collision_radius, history, collision_map))
    bar.close()
    if not count:
        raise ValueError("the dataset has no scored future positions")
    steps = np.exp(np.mean(np.log(finals), 0))  # [F]
    online_collisions = {}
    if collision_radius is not None:
        figures = collisions.result()
        figures.update(collision_skill(figures, collisions.counts))
        online_collisions = {f"{key}_online": v for key, v in figures.items()
                             if "_bin" not in key and not key.endswith(("_pairs", "_steps"))}
    return {**online_collisions, "nll": -total_one / count, "nll_online": -total / count, "num_positions": count,
            "cov_scale_online_steps": steps.tolist(), "cov_scale_online": float(np.exp(np.mean(np.log(steps)))),
            **{f"{coverage_key(c)}_online": float(i / count) for c, i in zip(coverage, inside, strict=True)}}


def _predictions(model: Forecaster, dataset: WindowDataset, windows: range, batches: BucketBatchSampler,
                 bar: tqdm) -> Iterator[tuple[list[int], list, SceneBatch, Prediction]]:
    """Each batch of ``windows`` (their indices among them, their ``(recording, timestamp, agent_ids)``, the
    batch, the model's checked prediction), those with nobody to score left out."""
    require_scene_points(getattr(model, "cfg", None), dataset)
    for idx in batches:
        scenes = [dataset[windows[i]] for i in idx]
        batch = collate_scenes(scenes)
        bar.update(len(idx))
        if batch.score_mask.any():
            keys = [(sc.recording, sc.timestamp, sc.agent_ids) for sc in scenes]
            yield idx, keys, batch, checked_prediction(model.forecast(batch), batch, model)


def evaluate_online(model: Forecaster, dataset: WindowDataset, horizons_s: Sequence[float] = (),
                    k: int | None = None, batch_size: int = 64, progress: bool = True, desc: str = "eval",
                    agent_budget: int | None = 256, coverage: Sequence[float] = (),
                    per_agent: list | None = None, acc: MetricAccumulator | None = None,
                    collision_radius: float | None = None, collision_map: CollisionMap | None = None
                    ) -> tuple[dict, dict]:
    """``evaluate(model, dataset, ...)`` and :func:`online_nll` of it from one forward pass per window (``hst
    eval --online-cov-scale``; the two ran the model once each). ``acc``: the accumulator the figures go
    into (to pool several datasets' after). Returns both results."""
    acc = MetricAccumulator() if acc is None else acc
    scored = 0

    def take(keys: list, batch: SceneBatch, pred: Prediction) -> None:
        nonlocal scored
        scored += score_batch(acc, batch, pred, horizons_s, k, coverage, per_agent, keys, collision_radius,
                              collision_map)

    online = online_nll(model, dataset, batch_size, agent_budget, progress, desc, coverage=coverage, on_batch=take,
                        collision_radius=collision_radius, collision_map=collision_map)
    return metrics_result(acc, scored, len(dataset), model, k), online
