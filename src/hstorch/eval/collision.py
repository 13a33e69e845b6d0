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

import json
from dataclasses import dataclass
from pathlib import Path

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


MAP_RADII = (0.5, 0.6, 1.0)
"""Metres: the radii ``hst calibrate --collision-map`` fits a :class:`CollisionMap` at by default (0.6: the ROS
nodes' ``collision_radius``; 0.5 and 1: those docs/deploy.md measures)."""
MAP_CLIP = 1e-6  # chances clipped to MAP_CLIP .. 1 - MAP_CLIP in the fit's log-loss (not where a map is applied)
MAP_VERSION = 1
PAIRS = ("strangers", "robot")  # whose chances a map is fitted on


def _logit(p: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(p) - np.log1p(-p)


@dataclass(frozen=True)
class CollisionMap:
    """A recalibration of the chance of a collision, ``logit(p') = a + b logit(p)``, fitted at each of
    ``radii`` on a robot's own recordings (or a benchmark's validation split): on the robot's own pairs with
    the people where they carry its path, else on the pairs of strangers (``pairs``); other
    radii are refused: a map does not carry from one radius to another (``a`` interpolated linearly between
    0.5 and 1 m made the Brier score worse at 0.75 m on 2 of the 5 ETH/UCY validation splits, docs/deploy.md),
    so fit one at the robot's own. A chance of 0 or 1 stays so. ``hst calibrate --collision-map`` fits
    one (:func:`fit_collision_map`); :meth:`hstorch.deploy.Forecast.collision_probability`, ``hst eval``,
    ``hst serve``, ``hst replay`` and the ROS nodes apply it where they are given one. Place-dependent: a
    map fitted in one place can be wrong in another (docs/deploy.md)."""

    radii: tuple[float, ...]
    a: tuple[float, ...]
    b: tuple[float, ...]
    pair_steps: tuple[int, ...] = ()  # the pair-steps each radius was fitted on
    happened: tuple[float, ...] = ()  # how often they came within the radius
    fitted_on: str = ""  # what it was fitted on, in words (the model, the recordings)
    pairs: str = "strangers"  # whose chances: "strangers" (people taken for a robot) or "robot" (the robot's own)
    model: str = ""  # the model it was fitted for, as named to hst calibrate (a pretrained name, a file)

    def __post_init__(self) -> None:
        r, a, b = (np.asarray(v, dtype=np.float64) for v in (self.radii, self.a, self.b))
        if r.ndim != 1 or not len(r) or r.shape != a.shape or r.shape != b.shape:
            raise ValueError(f"a collision map needs one a and one b per radius, got {len(r)} radii, "
                             f"{a.size} a and {b.size} b")
        if not (np.isfinite(r).all() and np.isfinite(a).all() and np.isfinite(b).all()):
            raise ValueError("a collision map's radii, a and b must be finite numbers")
        if (r <= 0).any() or (np.diff(r) <= 0).any():
            raise ValueError(f"a collision map's radii must be positive and increasing, got {r.tolist()}")
        if (b <= 0).any():
            raise ValueError(f"a collision map's b must be positive (a larger chance stays larger), got {b.tolist()}")
        if self.pairs not in PAIRS:
            raise ValueError(f"a collision map's pairs are {' or '.join(map(repr, PAIRS))}, got {self.pairs!r}")

    def coefficients(self, radius: float) -> tuple[float, float]:
        """``(a, b)`` fitted at ``radius`` (one of :attr:`radii`, to a part in a million)."""
        check_radius(radius)
        r = np.asarray(self.radii)
        near = np.flatnonzero(np.abs(r - radius) <= 1e-6 * max(1.0, float(radius)))
        if not len(near):
            fitted = ", ".join(f"{x:g}" for x in r)
            raise ValueError(f"this collision map was fitted at {fitted} m, not at {radius:g} m (a map does not "
                             f"carry between radii: fit one at it, hst calibrate --collision-map FILE "
                             f"--collision-radii {radius:g})")
        return float(self.a[near[0]]), float(self.b[near[0]])

    def __call__(self, p: np.ndarray, radius: float) -> np.ndarray:
        """The mapped chances of ``p`` (any shape; NaN stays NaN) within ``radius``."""
        a, b = self.coefficients(radius)
        p = np.asarray(p, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            out = 1.0 / (1.0 + np.exp(-(a + b * _logit(p))))
        return np.where((p <= 0) | (p >= 1), np.clip(p, 0.0, 1.0), out)

    def per_mode(self, p: np.ndarray, weights: np.ndarray, radius: float) -> np.ndarray:
        """Each person's chances under each mode (``p`` ``[..., M]``, the scene's mode ``weights``
        broadcasting against it) scaled by ``map(P) / P``, ``P`` the person's mixture chance, so that the
        mapped mixture chance is ``map(P)`` (a mode's chance capped at 1). What the chance of anyone is
        computed from (:func:`anyone_within`)."""
        p = np.asarray(p, dtype=np.float64)
        mix = (p * weights).sum(-1, keepdims=True)  # [..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(mix > 0, self(mix, radius) / mix, 1.0)
        return np.clip(p * scale, 0.0, 1.0)

    def to_dict(self) -> dict:
        return {"format": "hstorch.collision_map", "version": MAP_VERSION, "radii": list(self.radii),
                "a": list(self.a), "b": list(self.b), "pair_steps": list(self.pair_steps),
                "happened": list(self.happened), "fitted_on": self.fitted_on, "pairs": self.pairs,
                "model": self.model}

    @classmethod
    def from_dict(cls, d: dict, where: str = "a collision map") -> CollisionMap:
        if not isinstance(d, dict) or d.get("format") != "hstorch.collision_map":
            raise ValueError(f"{where}: not a collision map (hst calibrate --collision-map writes one)")
        if d.get("version") != MAP_VERSION:
            raise ValueError(f"{where}: collision map version {d.get('version')!r}; this hstorch reads "
                             f"version {MAP_VERSION}")
        missing = [k for k in ("radii", "a", "b") if k not in d]
        if missing:
            raise ValueError(f"{where}: the field(s) {', '.join(missing)} are missing")
        try:
            return cls(tuple(map(float, d["radii"])), tuple(map(float, d["a"])), tuple(map(float, d["b"])),
                       tuple(map(int, d.get("pair_steps", ()))), tuple(map(float, d.get("happened", ()))),
                       str(d.get("fitted_on", "")), str(d.get("pairs", "strangers")), str(d.get("model", "")))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: {e}") from None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> CollisionMap:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such collision map") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}, line {e.lineno}: not JSON ({e.msg})") from None
        return cls.from_dict(d, str(path))

    def __repr__(self) -> str:
        coef = ", ".join(f"{r:g} m: a {a:+.2f} b {b:.2f}" for r, a, b in zip(self.radii, self.a, self.b, strict=True))
        whose = "strangers'" if self.pairs == "strangers" else "the robot's"
        return f"CollisionMap({coef}; {whose} pairs)"


def model_note(cmap: CollisionMap, where: str, model: str) -> str | None:
    """A note where the map ``where`` was fitted for another model than ``model`` (as named), else None."""
    if cmap.model and model and cmap.model != model:
        return (f"note: {where} was fitted for {cmap.model}; here it maps the chances of {model} (a map fits the "
                "model it was fitted on: an export of the same model is fine)")
    return None


def as_collision_map(spec: CollisionMap | str | Path | None) -> CollisionMap | None:
    """A :class:`CollisionMap`, the path of one's JSON file, or None (no map)."""
    return spec if spec is None or isinstance(spec, CollisionMap) else CollisionMap.load(spec)


def fit_map_coefficients(chance: np.ndarray, hit: np.ndarray) -> tuple[float, float]:
    """``(a, b)`` of ``logit(p') = a + b logit(p)`` by log-loss on pairs whose chance was ``chance`` and
    which did or did not come within the radius (``hit``), the chances clipped to :data:`MAP_CLIP`."""
    from scipy.optimize import minimize

    chance, hit = np.asarray(chance, dtype=np.float64), np.asarray(hit, dtype=np.float64)
    if len(chance) != len(hit) or not len(chance):
        raise ValueError(f"a map needs pairs to fit on: {len(chance)} chances and {len(hit)} outcomes")
    if not hit.any():
        raise ValueError(f"none of the {len(hit):,} pair-steps came within the radius: nothing to fit a map on "
                         f"(more recordings, or a larger radius)")
    x = _logit(np.clip(chance, MAP_CLIP, 1 - MAP_CLIP))

    def loss(ab: np.ndarray) -> tuple[float, np.ndarray]:
        z = ab[0] + ab[1] * x
        q = 1.0 / (1.0 + np.exp(-z))
        g = q - hit
        return float(np.mean(np.logaddexp(0.0, z) - hit * z)), np.array([g.mean(), (g * x).mean()])

    res = minimize(loss, np.array([0.0, 1.0]), jac=True, method="L-BFGS-B",
                   bounds=[(None, None), (1e-3, None)], options={"ftol": 1e-14, "gtol": 1e-10, "maxiter": 500})
    return float(res.x[0]), float(res.x[1])


def fit_collision_map(pairs: dict[float, tuple[np.ndarray, np.ndarray]], fitted_on: str = "",
                      drop_empty: bool = False, kind: str = "strangers", model: str = "") -> CollisionMap:
    """A :class:`CollisionMap` from the strangers' pair-steps at each radius: ``{radius: (chances,
    came_within)}`` (:func:`~hstorch.eval.calibrate.stranger_pairs`, or ``kind`` "robot":
    :func:`~hstorch.eval.calibrate.robot_pairs`). A radius nobody came within is refused, or with
    ``drop_empty`` left out of the map (so long as one radius is left)."""
    radii = sorted(r for r in pairs if not drop_empty or np.any(pairs[r][1]))
    if not radii:
        raise ValueError(f"nobody came within {max(pairs):g} m of anyone in the {len(pairs[max(pairs)][1]):,} "
                         "pair-steps: nothing to fit a map on (more recordings, or a larger radius)")
    coef = [fit_map_coefficients(*pairs[r]) for r in radii]
    return CollisionMap(tuple(float(r) for r in radii), tuple(c[0] for c in coef), tuple(c[1] for c in coef),
                        tuple(len(pairs[r][1]) for r in radii),
                        tuple(float(np.mean(pairs[r][1])) for r in radii), fitted_on, kind, model)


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
                      mask: torch.Tensor, radius: float, history: torch.Tensor | None = None,
                      collision_map: CollisionMap | None = None) -> dict[str, torch.Tensor]:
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
    pairs by bin). With a ``collision_map``, the chances are its (:meth:`CollisionMap.per_mode`: every
    pair's, a robot having no companions)."""
    check_radius(radius)
    if collision_map is not None:
        collision_map.coefficients(radius)  # (refuses a radius it was not fitted for, before any work)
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
        if collision_map is not None:
            p = collision_map.per_mode(p, w[b][:, None, None], radius)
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
    for i, inside in enumerate(in_bins(flat["p"])):
        res[f"collision_bin{i}_predicted"] = torch.where(inside, flat["p"], torch.nan)
        res[f"collision_bin{i}_observed"] = torch.where(inside, flat["o"], torch.nan)
        if history is not None:
            for key, v in (("predicted", flat["p"]), ("observed", flat["o"])):
                res[f"collision_strangers_bin{i}_{key}"] = torch.where(inside & stranger, v, torch.nan)
    return res


def in_bins(p: torch.Tensor | np.ndarray) -> list:
    """For each bin of :data:`BINS`, which of the chances ``p`` fall in it (the last bin holds 1)."""
    return [(p >= lo) & ((p < hi) if hi < 1 else (p <= hi)) for lo, hi in zip(BINS[:-1], BINS[1:], strict=True)]


def binned(chance: np.ndarray, hit: np.ndarray) -> dict[str, float]:
    """A reliability table of pairs whose chance was ``chance`` and which did or did not come within the
    radius (``hit``), as :func:`collision_skill` gives it for ``hst eval``: each bin's ``collision_bin<i>_n``,
    and where it holds any, its mean chance ``_predicted`` and the share that came that close ``_observed``
    (:func:`hstorch.viz.plot_collision_reliability` and :func:`hstorch.viz.plot_collision_map` draw them)."""
    chance, hit = np.asarray(chance, dtype=np.float64), np.asarray(hit, dtype=np.float64)
    out: dict[str, float] = {}
    for i, inside in enumerate(in_bins(chance)):
        out[f"collision_bin{i}_n"] = int(inside.sum())
        if inside.any():
            out[f"collision_bin{i}_predicted"] = float(chance[inside].mean())
            out[f"collision_bin{i}_observed"] = float(hit[inside].mean())
    return out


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
