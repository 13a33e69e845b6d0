"""The chance that a person comes within a distance of a point, from a forecast's mixtures: what a planner
needs to score its candidate paths (:meth:`hstorch.deploy.Forecast.collision_probability`), and how well
it is calibrated on a benchmark (:func:`collision_metrics`, ``hst eval --collision-radius``).

One person's position at one future step, under one mode, is a 2-D Gaussian; the chance it lies within
``radius`` of the robot's position is the Gaussian's mass on that disc, which has no closed form unless the
Gaussian is round. :func:`disc_probability` computes it as a one-dimensional integral: in the Gaussian's
own axes, the coordinate along its narrow axis is integrated numerically, and for each value of it the mass
along the wide axis inside the disc's chord is a difference of two normal CDFs. Where the chord holds all
of that mass (to 8.5 standard deviations), the integral is itself a difference of CDFs; only the two bands
where the chord's ends cross the wide axis's mass are left to Gauss-Legendre quadrature (48 nodes each,
after a sine substitution that smooths the square root at the disc's edge). Against the exact mass of a
round Gaussian (a non-central chi-square CDF) the error is below 1e-7 from 0.1 mm to 100 m of spread."""

from __future__ import annotations

import numpy as np
import torch

NODES = 48  # Gauss-Legendre nodes per band
REACH = 8.5  # standard deviations beyond which a Gaussian's mass is taken as none (below 1e-16)
CHUNK = 1 << 14  # Gaussians per pass of the quadrature: [CHUNK, NODES] arrays (6 MiB each)
_X, _W = np.polynomial.legendre.leggauss(NODES)
_THETA, _WEIGHT = _X * np.pi / 2, _W * np.pi / 2  # nodes on (-pi/2, pi/2) for the sine substitution
_SIN = torch.from_numpy(np.sin(_THETA))
_WEIGHT_COS = torch.from_numpy(_WEIGHT * np.cos(_THETA) / np.sqrt(2 * np.pi))  # with the normal density's constant


def disc_probability(means: np.ndarray, covariances: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """``[...]``: the probability that ``X ~ N(mean, covariance)`` lies within ``radius`` metres of
    ``centre``, for ``means`` ``[..., 2]``, ``covariances`` ``[..., 2, 2]`` and ``centres`` ``[..., 2]``
    broadcast against each other. NaN where a mean, a covariance or a centre is NaN."""
    check_radius(radius)
    mu, cov, c = (np.asarray(v, dtype=np.float64) for v in (means, covariances, centres))
    if mu.shape[-1:] != (2,) or c.shape[-1:] != (2,) or cov.shape[-2:] != (2, 2):
        raise ValueError(f"means and centres must be [..., 2] and covariances [..., 2, 2], got {mu.shape}, "
                         f"{c.shape} and {cov.shape}")
    shape = np.broadcast_shapes(mu.shape[:-1], c.shape[:-1], cov.shape[:-2])
    d = np.broadcast_to(mu - c, (*shape, 2)).reshape(-1, 2)  # the person's offset from the centre
    cov = np.broadcast_to(cov, (*shape, 2, 2)).reshape(-1, 2, 2)
    a, b, cc = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    known = np.isfinite(d).all(1) & np.isfinite(cov).all((1, 2))
    if (bad := known & ~((a >= 0) & (cc >= 0) & (a * cc - b * b >= -1e-12 * (a * cc + 1e-300)))).any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"covariance {cov[i].tolist()} is not positive semi-definite")
    # the Gaussian's axes: wide (the larger variance) and narrow
    half, diff = (a + cc) / 2, np.hypot((a - cc) / 2, b)
    wide, narrow = np.sqrt(np.maximum(half + diff, 1e-18)), np.sqrt(np.maximum(half - diff, 1e-18))
    angle = 0.5 * np.arctan2(2 * b, a - cc)
    co, si = np.cos(angle), np.sin(angle)
    dw = np.abs(d[:, 0] * co + d[:, 1] * si)  # offset along the wide axis (its sign does not matter)
    dn = -d[:, 0] * si + d[:, 1] * co  # and along the narrow one
    out = np.where(known, 0.0, np.nan)
    # the disc lies in the half-plane within ``radius`` of its centre towards the mean, whose mass is
    # Phi((radius - |d|) / s) with ``s`` the spread along d: beyond REACH of those, none
    dist = np.hypot(d[:, 0], d[:, 1])
    along = np.sqrt(np.maximum(a * d[:, 0] ** 2 + 2 * b * d[:, 0] * d[:, 1] + cc * d[:, 1] ** 2, 0)) / np.maximum(
        dist, 1e-300)
    near = np.flatnonzero(known & ~(dist - radius > REACH * np.maximum(along, 1e-9)))
    for start in range(0, len(near), CHUNK):
        k = near[start:start + CHUNK]
        out[k] = _near(dw[k], dn[k], wide[k], narrow[k], radius)
    return np.clip(out, 0.0, 1.0).reshape(shape)


def _near(dw: np.ndarray, dn: np.ndarray, sw: np.ndarray, sn: np.ndarray, r: float) -> np.ndarray:
    """The disc's mass for Gaussians of standard deviations ``sw`` >= ``sn`` along their axes, whose means
    lie ``dw`` >= 0 and ``dn`` from the disc's centre along them. Along the narrow axis, at ``u`` from the
    centre, the disc's chord is ``|v| <= s = sqrt(r^2 - u^2)``: it holds all the wide axis's mass for ``|u|
    < ua``, none of it for ``|u| > ub``, and part of it in the bands between. (torch's normal CDF, float64:
    4x scipy's on this CPU.)"""
    dw, dn, sw, sn = (torch.from_numpy(np.ascontiguousarray(v)) for v in (dw, dn, sw, sn))
    ua = (r * r - (dw + REACH * sw) ** 2).clamp(min=0).sqrt()
    ub = (r * r - (dw - REACH * sw).clamp(min=0) ** 2).clamp(min=0).sqrt()
    ndtr = torch.special.ndtr
    total = torch.where(ua > 0, ndtr((ua - dn) / sn) - ndtr((-ua - dn) / sn), 0.0)  # the chords holding it all
    dw, dn, sw, sn = dw[:, None], dn[:, None], sw[:, None], sn[:, None]
    for u0, u1 in ((ua, ub), (-ub, -ua)):  # the two bands, in the narrow axis's standard units
        lo = ((u0[:, None] - dn) / sn).clamp(-REACH, REACH)
        hi = ((u1[:, None] - dn) / sn).clamp(-REACH, REACH)
        half = (hi - lo) / 2
        z = (lo + hi) / 2 + half * _SIN  # [n, NODES]
        u = dn + sn * z
        s = (r * r - u * u).clamp(min=0).sqrt()
        chord = ndtr((s - dw) / sw) - ndtr((-s - dw) / sw)
        total = total + ((-0.5 * z * z).exp() * chord) @ _WEIGHT_COS * half[:, 0]
    return total.numpy()


def check_radius(radius: object) -> None:
    if isinstance(radius, bool) or not isinstance(radius, int | float | np.floating | np.integer) \
            or not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number of metres, got {radius!r}")


def anyone_within(p: np.ndarray, weights: np.ndarray, axis: int) -> np.ndarray:
    """The chance that at least one person is within reach, from each person's chance ``p`` under each mode
    (the modes last, ``[..., M]``; the people along ``axis``) and the scene's mode ``weights`` (``[M]``, or
    any shape that broadcasts against ``p`` without its people, modes last): the modes weighted, the people
    independent within a mode (the joint distribution of a model whose mode weights are the scene's)."""
    return ((1.0 - np.prod(1.0 - p, axis=axis)) * np.asarray(weights, dtype=np.float64)).sum(-1)


def chances_around(means: np.ndarray, covariances: np.ndarray, truth: np.ndarray, centre: np.ndarray,
                   radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each person's chance under each mode of being within ``radius`` of ``centre`` at each step, and how
    far they truly were: ``means`` ``[..., A, F, M, 2]``, ``covariances`` ``[..., A, F, M, 2, 2]``,
    ``truth`` ``[..., A, F, 2]`` (NaN unknown: left out, chance 0), ``centre`` ``[..., F, 2]`` (NaN: chance 0).
    Returns the chances ``[..., A, F, M]``, the distances ``[..., A, F]`` (inf where unknown) and which
    true positions are known ``[..., A, F]``."""
    known = np.isfinite(truth).all(-1)
    mu = np.where(known[..., None, None], means, np.nan)  # (disc_probability skips NaN means)
    p = np.nan_to_num(disc_probability(mu, covariances, centre[..., None, :, None, :], radius))
    dist = np.linalg.norm(np.nan_to_num(truth - centre[..., None, :, :], nan=np.inf), axis=-1)
    return p, np.where(known, dist, np.inf), known


def brier_skill(observed: float, brier: float) -> float | None:
    """The Brier score's skill over always predicting the rate ``observed`` (1 perfect, 0 no better, below 0
    worse); None where that rate is 0 or 1 (nothing to beat)."""
    ref = observed * (1 - observed)
    return 1 - brier / ref if ref > 0 else None


COMPANION_DISTANCE = 1.5
"""Metres: two people this close at every step of the history where both were seen (at least two, the
current one among them) walked together: companions; any other pair are strangers (a robot walks with
nobody, so the strangers are the robot's case)."""


def companions(history: np.ndarray, centre: np.ndarray, distance: float = COMPANION_DISTANCE) -> np.ndarray:
    """``[..., A]`` bool: which of the people whose ``history`` is ``[..., A, H, 2]`` (NaN unseen; the
    current step last) walked with the one whose history is ``centre`` ``[..., H, 2]``: within ``distance``
    metres of them at every step where both were seen, two steps or more, the current one among them."""
    d = np.linalg.norm(history - centre[..., None, :, :], axis=-1)  # [..., A, H] NaN where either unseen
    both = np.isfinite(d)
    return both[..., -1] & (both.sum(-1) >= 2) & np.where(both, d <= distance, True).all(-1)


ROBOTS_AT_ONCE = 64  # robots whose pairs are scored in one pass of collision_metrics
BINS = (0.0, 0.001, 0.01, 0.05, 0.2, 0.5, 1.0)
"""The bins of predicted chance the pairs are grouped by (``collision_bin<i>_*``: a reliability table)."""


def collision_metrics(means: torch.Tensor, scale_tril: torch.Tensor, probs: torch.Tensor, gt: torch.Tensor,
                      mask: torch.Tensor, radius: float,
                      history: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """How well calibrated the chance of a collision is, on a benchmark's windows: each scored agent whose
    whole future is known (``mask`` ``[B, A, F]`` all true) stands in for a robot, its true path the plan.
    For every other agent of its window and future step where that agent's true position (``gt`` ``[B, A,
    F, 2]``, NaN unknown) is known: the chance its mixture (``means`` ``[B, A, F, M, 2]``, ``scale_tril``,
    the scene's ``probs`` ``[B, M]``) gives of it being within ``radius`` of the robot, and whether it was;
    for every robot and step with anyone known, the chance of anyone (:func:`anyone_within`) and whether
    anyone was. Flat float64 tensors, one value per pair-step (``collision_predicted``,
    ``collision_observed``, ``collision_brier``: the squared difference) and per robot-step (the same
    with ``collision_anyone_``); and for each bin ``i`` of :data:`BINS`, ``collision_bin<i>_predicted``
    and ``_observed``: the pairs' values where the chance falls in it, NaN elsewhere. With the agents'
    ``history`` (``[B, A, H, 2]``, the current step last), the same split by :func:`companions`:
    ``collision_strangers_*`` (the pairs' values where the two are strangers, NaN at companions'),
    ``collision_strangers_anyone_*`` (the chance of any stranger, at the robot-steps with one known),
    ``collision_companions_*`` (the companions' pairs) and ``collision_strangers_bin<i>_*`` (the strangers'
    pairs by bin)."""
    check_radius(radius)
    F = means.shape[2]
    g = gt[:, :, :F].double().numpy()  # [B, A, F, 2]
    mu = means.double().numpy()  # [B, A, F, M, 2]
    cov = (scale_tril.double() @ scale_tril.double().transpose(-1, -2)).numpy()  # [B, A, F, M, 2, 2]
    w = probs.double().numpy()  # [B, M]
    h = history.double().numpy() if history is not None else None  # [B, A, H, 2]
    robots = torch.nonzero(mask[:, :, :F].all(-1)).numpy()  # [R, 2]: (window, agent)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("p", "o", "pa", "oa", "s", "sa", "osa")}
    for start in range(0, len(robots), ROBOTS_AT_ONCE):
        b, r = robots[start:start + ROBOTS_AT_ONCE].T  # [n] each
        others = g[b]  # [n, A, F, 2] the others' true positions
        others[np.arange(len(b)), r] = np.nan  # (not the robot itself)
        p, dist, known = chances_around(mu[b], cov[b], others, g[b, r], radius)  # [n, A, F, M], [n, A, F] x 2
        hit = dist <= radius
        pair = np.einsum("naFm,nm->naF", p, w[b])  # [n, A, F]
        out["p"].append(pair[known])
        out["o"].append(hit[known])
        steps = known.any(1)  # [n, F]: someone else known there
        out["pa"].append(anyone_within(p, w[b][:, None], axis=1)[steps])  # [n, F] -> the known steps
        out["oa"].append(hit.any(1)[steps])
        if h is not None:
            stranger = ~companions(h[b], h[b, r])  # [n, A] (the robot itself: a companion, and unknown anyway)
            out["s"].append(np.broadcast_to(stranger[..., None], known.shape)[known])
            near = known & stranger[..., None]  # [n, A, F]
            steps = near.any(1)  # [n, F]: a stranger known there
            out["sa"].append(anyone_within(p * near[..., None], w[b][:, None], axis=1)[steps])
            out["osa"].append((hit & near).any(1)[steps])
    flat = {k: torch.from_numpy(np.concatenate(v).astype(np.float64)) if v else torch.zeros(0, dtype=torch.float64)
            for k, v in out.items()}
    res = {"collision_predicted": flat["p"], "collision_observed": flat["o"],
           "collision_brier": (flat["p"] - flat["o"]) ** 2, "collision_anyone_predicted": flat["pa"],
           "collision_anyone_observed": flat["oa"], "collision_anyone_brier": (flat["pa"] - flat["oa"]) ** 2}
    if history is not None:
        stranger = flat["s"].bool()
        for kind, keep in (("strangers_", stranger), ("companions_", ~stranger)):
            for key in ("predicted", "observed", "brier"):
                res[f"collision_{kind}{key}"] = torch.where(keep, res[f"collision_{key}"], torch.nan)
        res["collision_strangers_anyone_predicted"] = flat["sa"]
        res["collision_strangers_anyone_observed"] = flat["osa"]
        res["collision_strangers_anyone_brier"] = (flat["sa"] - flat["osa"]) ** 2
    for i, (lo, hi) in enumerate(zip(BINS[:-1], BINS[1:], strict=True)):
        inside = (flat["p"] >= lo) & ((flat["p"] < hi) if hi < 1 else (flat["p"] <= hi))
        res[f"collision_bin{i}_predicted"] = torch.where(inside, flat["p"], torch.nan)
        res[f"collision_bin{i}_observed"] = torch.where(inside, flat["o"], torch.nan)
        if history is not None:
            for key, v in (("predicted", flat["p"]), ("observed", flat["o"])):
                res[f"collision_strangers_bin{i}_{key}"] = torch.where(inside & stranger, v, torch.nan)
    return res


def collision_skill(res: dict[str, float], counts: dict[str, int]) -> dict[str, float]:
    """``collision_skill`` and ``collision_anyone_skill`` of a result with :func:`collision_metrics`' means
    (the Brier score's skill over always predicting the rate observed: 1 perfect, 0 no better, below 0
    worse), ``collision_pairs`` and ``collision_robot_steps`` (how many values each mean is of) and each
    bin's ``collision_bin<i>_n`` (``counts``: the values behind each mean)."""
    out: dict[str, float] = {}
    if "collision_predicted" in counts:
        out["collision_pairs"] = counts["collision_predicted"]
        out["collision_robot_steps"] = counts["collision_anyone_predicted"]
        out.update({f"collision_bin{i}_n": counts.get(f"collision_bin{i}_predicted", 0) for i in range(len(BINS) - 1)})
        for kind in ("strangers", "companions"):
            if f"collision_{kind}_predicted" in counts:
                out[f"collision_{kind}_pairs"] = counts[f"collision_{kind}_predicted"]
        if "collision_strangers_predicted" in counts:
            out.update({f"collision_strangers_bin{i}_n": counts.get(f"collision_strangers_bin{i}_predicted", 0)
                        for i in range(len(BINS) - 1)})
    for kind in ("", "anyone_", "strangers_", "strangers_anyone_", "companions_"):
        obs, brier = res.get(f"collision_{kind}observed"), res.get(f"collision_{kind}brier")
        if obs is not None and brier is not None:
            skill = brier_skill(obs, brier)
            out[f"collision_{kind}skill"] = float("nan") if skill is None else skill
    return out
