"""Plots of scenes and predictions: histories, ground truth, the predicted modes and their uncertainty."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import LineCollection, PatchCollection  # noqa: E402
from matplotlib.colors import PowerNorm, to_rgba  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402
from tqdm import tqdm  # noqa: E402

from ._summary import count  # noqa: E402
from .data.dataset import SceneBatch  # noqa: E402
from .data.schema import Recording  # noqa: E402
from .deploy.predictor import Forecast  # noqa: E402
from .eval.collision import BINS as COLLISION_BINS  # noqa: E402
from .prediction import Prediction  # noqa: E402


def _ellipse(mean: np.ndarray, cov: np.ndarray, color: str, alpha: float) -> Ellipse:
    """The 1-sigma ellipse of a 2-D Gaussian."""
    vals, vecs = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * np.sqrt(np.maximum(vals[::-1], 0))
    return Ellipse(mean, w, h, angle=angle, facecolor=color, edgecolor="none", alpha=alpha)


def plot_predictions(batch: SceneBatch, predictions: dict[str, Prediction], path: str | Path,
                     index: int = 0, max_modes: int = 20, title: str = "", agent: int | None = None) -> Path:
    """One panel per model for scene ``index`` of ``batch``: history (solid), ground truth (dashed),
    modes (thin, opacity by weight), the most likely mode (thick) and 1-sigma ellipses at the last step, over
    the batch's scene points (grey: walls, or a scene memory) where it has them.

    ``agent`` (an agent's row in the scene) draws that agent's modes only, the others as grey context, zooms
    onto it and names its minADE / minFDE in each panel's title."""
    pos = batch.positions[index].numpy()  # [A, T, 2]
    H = batch.num_hist
    real = np.isfinite(pos[:, :H]).all(-1).any(-1)
    scored = batch.score_mask[index].numpy()
    if agent is not None and not (0 <= agent < len(pos) and real[agent]):
        raise ValueError(f"agent row {agent} is not an agent seen in this scene's history")
    # one scale for every panel, so that the models' fans compare at a glance
    fig, axes = plt.subplots(1, len(predictions), figsize=(6 * len(predictions), 6), squeeze=False, sharex=True,
                             sharey=True)
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    zoom = []  # with ``agent``: the points the panels must show
    walls = None if batch.scene_points is None else batch.scene_points[index].numpy()  # [P, 2], NaN = padding
    walls = None if walls is None else walls[np.isfinite(walls).all(-1)]
    for ax, (name, pred) in zip(axes[0], predictions.items(), strict=True):
        means = pred.means[index].numpy()  # [A, F, M, 2]
        cov = pred.covariance[index].numpy()  # [A, F, M, 2, 2]
        w = pred.probs[index].numpy()  # [M]
        ml = int(pred.most_likely_mode()[index])
        order = np.argsort(-w)[:max_modes]
        for a in np.flatnonzero(real):
            c = colors[a % 10] if agent is None else colors[0]
            if agent is not None and a != agent:  # context
                ax.plot(*pos[a, :H].T, "-", color="0.55", lw=1.2)
                ax.plot(*pos[a, H - 1], "o", color="0.55", ms=3)
                ax.plot(*pos[a, H - 1:].T, "--", color="0.55", lw=0.8, alpha=0.6)
                continue
            ax.plot(*pos[a, :H].T, "-", color=c, lw=2)
            ax.plot(*pos[a, H - 1], "o", color=c, ms=4)
            ax.plot(*pos[a, H - 1:].T, "--", color="k", lw=1, alpha=0.6)
            if not scored[a] and agent is None:
                continue
            for m in order:
                track = np.vstack([pos[a, H - 1], means[a, :, m]])
                ax.plot(*track.T, "-", color=c, lw=0.8, alpha=0.25 + 0.75 * w[m] / w.max())
                ax.add_patch(_ellipse(means[a, -1, m], cov[a, -1, m], c, 0.08))
            ax.plot(*np.vstack([pos[a, H - 1], means[a, :, ml]]).T, "-", color=c, lw=2.5)
        label = f"{name} ({pred.num_modes} mode{'s' if pred.num_modes > 1 else ''})"
        if agent is not None:
            zoom += [pos[agent], means[agent][:, order].reshape(-1, 2)]
            label += "\n" + _agent_errors(batch, pred, index, agent)
        ax.set_title(label)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
        ax.yaxis.set_tick_params(labelleft=True)
    if walls is not None and len(walls):  # beneath the rest, leaving the view as the people set it
        (x0, x1), (y0, y1) = axes[0, 0].get_xlim(), axes[0, 0].get_ylim()
        for ax in axes[0]:
            ax.plot(walls[:, 0], walls[:, 1], "s", color="0.65", ms=1.5, zorder=0)
        axes[0, 0].set_xlim(x0, x1)
        axes[0, 0].set_ylim(y0, y1)
    if zoom:  # the agent, its truth and its modes, with a margin
        pts = np.concatenate(zoom)
        pts = pts[np.isfinite(pts).all(-1)]
        (x0, y0), (x1, y1) = pts.min(0) - 1.5, pts.max(0) + 1.5
        axes[0, 0].set_xlim(x0, x1)
        axes[0, 0].set_ylim(y0, y1)
    (x0, x1), (y0, y1) = axes[0, 0].get_xlim(), axes[0, 0].get_ylim()  # the shared limits: a height to fit them
    fig.set_size_inches(6 * len(predictions), min(max(6 * (y1 - y0) / max(x1 - x0, 1e-6), 3.0), 12.0) + 1.0)
    fig.suptitle(title or "history (solid), ground truth (dashed black), predictions (thin; thick = most likely)")
    return save_figure(fig, path)


def _agent_errors(batch: SceneBatch, pred: Prediction, index: int, agent: int) -> str:
    """The minADE / minFDE / ML-ADE of agent row ``agent`` of scene ``index`` (as the evaluation computes
    them, over its known future steps, scored or not) as a line of text."""
    from .eval.metrics import compute_metrics

    gt = batch.future()  # [B, A, F, 2]
    m = compute_metrics(pred, gt, torch.isfinite(gt).all(-1), batch.dt)
    ade, fde, ml = (float(m[k][index, agent]) for k in ("min_ade", "min_fde", "ml_ade"))
    if not np.isfinite(ade):
        return "no future step known"
    return f"minADE {ade:.2f} m" + (f", minFDE {fde:.2f} m" if np.isfinite(fde) else "") + f", ML-ADE {ml:.2f} m"


def plot_reliability(rows: dict[str, dict[str, float]], path: str | Path, title: str = "") -> Path:
    """Coverage against the mass of the mixture's highest-density region, one line per entry of ``rows``
    (``hst eval``'s results: keys ``coverage_5`` .. ``coverage_95``; an ``average`` entry is dashed). On the
    diagonal the uncertainty is calibrated; below it the regions are too small (over-confident), above it
    too large. Rows with ``coverage_5_online`` .. (``hst eval --online-cov-scale --coverage``) get a second
    panel: the same at the covariance scales learnt online."""
    panels = [(suffix, label) for suffix, label in (("", "as predicted"), ("_online", "scales learnt online"))
              if any(_coverage_points(r, suffix) for r in rows.values())]
    if not panels:
        raise ValueError("no coverage_* figures to plot: evaluate with coverage levels (hst eval --coverage)")
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 5.5), squeeze=False)
    for ax, (suffix, label) in zip(axes[0], panels, strict=True):
        ax.plot([0, 100], [0, 100], ":", color="k", lw=1, label="calibrated")
        for name, r in rows.items():
            if pts := _coverage_points(r, suffix):
                x, y = zip(*pts, strict=True)
                ax.plot([0, *x, 100], [0, *y, 100], "--" if name == "average" else "-o", ms=3, lw=1.5, label=name)
        ax.set_xlabel("mass of the highest-density region [%]")
        ax.set_ylabel("true positions inside it [%]")
        ax.set_xlim(0, 100)
        ax.set_ylim(0, 100)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        head = title or "calibration of the predicted uncertainty"
        ax.set_title(head if len(panels) == 1 else f"{head}\n{label}", fontsize=9)
        ax.text(98, 2, "below the diagonal: over-confident", ha="right", va="bottom", fontsize=7, color="0.4")
    return save_figure(fig, path)


def plot_collision_reliability(rows: dict[str, dict[str, float]], path: str | Path, title: str = "") -> Path:
    """The chance of a collision predicted against how often it happened, one line per entry of ``rows``
    (``hst eval --collision-radius``'s results: the pairs grouped by predicted chance, each bin's mean
    chance against the share of its pairs that came that close; a bin of fewer than 30 pairs is left
    out); log axes, from a thousandth up. On the diagonal the chances are calibrated; below it they are
    too high, above it too low. Where the rows have the strangers' bins (``collision_strangers_bin*``), a
    second panel draws the pairs of strangers alone."""
    panels = {"all pairs": _reliability_lines(rows, "collision_bin"),
              "strangers only (a robot's case)": _reliability_lines(rows, "collision_strangers_bin")}
    panels = {k: v for k, v in panels.items() if v}
    if not panels:
        raise ValueError("no collision_bin* figures to plot: evaluate with hst eval --collision-radius")
    title = title or "calibration of the chance of a collision"
    if len(panels) == 1:  # the one panel under the title
        return _reliability_figure({title: next(iter(panels.values()))}, path)
    return _reliability_figure(panels, path, title)


def plot_collision_map(panels: dict[str, dict[str, dict[str, float]]], path: str | Path, title: str = "",
                       xlabel: str = "predicted chance that the other person comes within the radius",
                       ylabel: str = "share of those pairs that did") -> Path:
    """``hst calibrate --collision-plot``: a panel per radius (``panels``: its title -> {line name: a
    reliability table, :func:`hstorch.eval.collision.binned`}), the chances as forecast and as mapped against
    how often the pairs came that close; as :func:`plot_collision_reliability` draws them (``xlabel``,
    ``ylabel``: whose chance it is, the robot's pairs' or ``hst replay``'s chance of anyone)."""
    drawn = {k: _reliability_lines(rows, "collision_bin") for k, rows in panels.items()}
    drawn = {k: v for k, v in drawn.items() if v}
    if not drawn:
        raise ValueError("no bin of 30 pairs or more to plot")
    return _reliability_figure(drawn, path, title or "the chance of a collision, as forecast and as mapped",
                               xlabel, ylabel)


def _reliability_figure(panels: dict[str, dict[str, list[tuple[float, float]]]], path: str | Path,
                        title: str = "", xlabel: str = "predicted chance that the other person comes within the "
                        "radius", ylabel: str = "share of those pairs that did") -> Path:
    """A reliability panel per entry of ``panels`` (its title -> lines), side by side, ``title`` over them."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 5.5), squeeze=False)
    for ax, (label, lines) in zip(axes[0], panels.items(), strict=True):
        _reliability_panel(ax, lines, label, xlabel, ylabel)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _reliability_lines(rows: dict[str, dict[str, float]], prefix: str) -> dict[str, list[tuple[float, float]]]:
    """Each row's bins ``<prefix><i>_predicted`` / ``_observed`` as points, bins of fewer than 30 pairs out."""
    lines = {}
    for name, r in rows.items():
        pts = [(r.get(f"{prefix}{i}_predicted"), r.get(f"{prefix}{i}_observed"), r.get(f"{prefix}{i}_n"))
               for i in range(len(COLLISION_BINS) - 1)]
        pts = [(x, y) for x, y, n in pts if x is not None and y is not None and np.isfinite([x, y]).all()
               and (n is None or n >= 30)]
        if pts:
            lines[name] = pts
    return lines


def _reliability_panel(ax: plt.Axes, lines: dict[str, list[tuple[float, float]]], title: str, xlabel: str,
                       ylabel: str) -> None:
    lo = 1e-4
    ax.plot([lo, 1], [lo, 1], ":", color="k", lw=1, label="calibrated")
    for name, pts in lines.items():
        x, y = zip(*pts, strict=True)
        ax.plot(np.maximum(x, lo), np.maximum(y, lo), "--" if name == "average" else "-o", ms=3, lw=1.5, label=name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo, 1)
    ax.set_ylim(lo, 1)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3, which="both")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.text(0.95, 2e-4, "below the diagonal: too high", ha="right", va="bottom", fontsize=7, color="0.4")


def plot_paired_difference(results: dict[str, dict[str, float]], path: str | Path, metric: str,
                           names: tuple[str, str], level: float = 0.95) -> Path:
    """:func:`hstorch.eval.compare.paired_difference`'s ``results``: per scene (and ``average``, last) the
    difference second minus first with its interval as a bar, and zero, where the two are level."""
    if not results:
        raise ValueError("no scene to plot")
    fig, ax = plt.subplots(figsize=(6.5, 0.9 + 0.45 * len(results)))
    _forest(ax, results)
    ax.set_xlabel(f"{metric}: {names[1]} - {names[0]}  (mean, {level:.0%} interval by people)")
    ax.set_title(f"{names[1]} against {names[0]}: left of the line, {names[1]} is lower", fontsize=9)
    return save_figure(fig, path)


def plot_grouped_difference(groups: dict[str, dict[str, dict[str, float]]], path: str | Path, metric: str,
                            names: tuple[str, str], by: str, level: float = 0.95) -> Path:
    """:func:`hstorch.eval.compare.paired_by_group`'s ``groups``: a panel per scene (and ``average``), in
    each the difference second minus first and its interval for every group of ``by``."""
    scenes = list(dict.fromkeys(scene for part in groups.values() for scene in part))
    if not scenes:
        raise ValueError("no group to plot")
    cols = min(len(scenes), 3)
    rows = -(-len(scenes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 0.9 + 0.42 * len(groups) * rows), squeeze=False,
                             sharex=True)
    for ax, scene in zip(axes.flat, scenes, strict=False):
        _forest(ax, {label: part[scene] for label, part in groups.items() if scene in part})
        ax.set_title(scene, fontsize=9)
    for ax in list(axes.flat)[len(scenes):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel(f"{metric}: {names[1]} - {names[0]}", fontsize=8)
    fig.suptitle(f"{names[1]} against {names[0]} by {by} (mean, {level:.0%} interval by people; left of the "
                 f"dotted line, {names[1]} is lower)", fontsize=9)
    return save_figure(fig, path)


def _forest(ax: plt.Axes, results: dict[str, dict[str, float]]) -> None:
    """Rows of a difference and its interval, the first on top: blue where the second model is lower
    beyond the interval, red where higher, grey where the interval holds zero."""
    labels = list(results)[::-1]
    for y, label in enumerate(labels):
        r = results[label]
        color = "C0" if r["high"] < 0 else "C3" if r["low"] > 0 else "0.5"  # lower, higher, level
        ax.plot([r["low"], r["high"]], [y, y], color=color, lw=2.5, solid_capstyle="butt")
        ax.plot(r["difference"], y, "D" if label == "average" else "o", color=color, ms=6)
    ax.axvline(0, color="k", lw=1, ls=":")
    ax.set_yticks(range(len(labels)), [f"{s} ({results[s]['people']:,} people)" for s in labels], fontsize=8)
    ax.grid(axis="x", alpha=0.3)


def plot_cov_scales(times: np.ndarray, scales: np.ndarray, path: str | Path, dt: float = 0.4,
                    title: str = "") -> Path:
    """The covariance scale served at each future step over a replay (``Predictor(online_cov_scale=True)``,
    ``hst replay --online-cov-scale``): ``scales`` ``[P, F]`` at ``times`` ``[P]`` (seconds), one line per
    step coloured by its horizon (step f is ``f * dt`` ahead), on a log axis around 1 (as predicted)."""
    times, scales = np.asarray(times, dtype=float), np.asarray(scales, dtype=float)
    if scales.ndim != 2 or len(times) != len(scales) or not len(times):
        raise ValueError(f"need scales [P, F] at P times, got {scales.shape} and {times.shape}")
    F = scales.shape[1]
    minutes = (times - times[0]) / 60
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    ax.axhline(1.0, color="k", lw=1, ls=":", label="as predicted")
    colors = plt.cm.viridis(np.linspace(0, 0.9, F))
    for f in range(F):
        label = f"{(f + 1) * dt:.1f} s ahead" if f in (0, F // 2 - 1, F - 1) or F <= 4 else None
        ax.step(minutes, scales[:, f], where="post", color=colors[f], lw=1.3, label=label)
    ax.set_yscale("log")
    lo, hi = min(scales.min(), 1.0) / 1.2, max(scales.max(), 1.0) * 1.2
    ax.set_ylim(lo, hi)
    ax.set_yticks([t for t in (0.25, 0.35, 0.5, 0.7, 1, 1.4, 2, 2.8, 4) if lo <= t <= hi])
    ax.yaxis.set_major_formatter(plt.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(plt.NullFormatter())
    ax.set_xlabel("minutes into the replay")
    ax.set_ylabel("covariance scale (times the Cholesky factor)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or "online covariance scale per future step (1: as predicted, until enough is seen)",
                 fontsize=9)
    return save_figure(fig, path)


def _coverage_points(r: dict[str, float], suffix: str) -> list[tuple[int, float]]:
    """``(level %, coverage %)`` of the keys ``coverage_<level><suffix>`` of one row, by level."""
    pts = []
    for k, v in r.items():
        level = k.removeprefix("coverage_").removesuffix(suffix) if k.startswith("coverage_") else ""
        if level.isdigit() and k.endswith(suffix) and isinstance(v, float) and np.isfinite(v):
            pts.append((int(level), 100 * v))
    return sorted(pts)


def _fit_aspect(xr: tuple[float, float], yr: tuple[float, float], pad: float = 1.0, most: float = 2.0
                ) -> tuple[tuple[float, float], tuple[float, float]]:
    """Map limits around the x and y ranges, ``pad`` metres beyond them, the shorter side widened about its
    centre so that neither side is more than ``most`` times the other (people along one line 300 m long
    made a figure 40 times as tall as wide)."""
    (x0, x1), (y0, y1) = (xr[0] - pad, xr[1] + pad), (yr[0] - pad, yr[1] + pad)
    w, h = x1 - x0, y1 - y0
    if h > most * w:
        c, w = (x0 + x1) / 2, h / most
        x0, x1 = c - w / 2, c + w / 2
    elif w > most * h:
        c, h = (y0 + y1) / 2, w / most
        y0, y1 = c - h / 2, c + h / 2
    return (float(x0), float(x1)), (float(y0), float(y1))


def _map_size(lim: tuple[tuple[float, float], tuple[float, float]], width: float = 7.0) -> tuple[float, float]:
    """Figure inches for a map of these limits at equal scale: ``width`` wide, the height to match (plus the
    title's room)."""
    (x0, x1), (y0, y1) = lim
    return width, width * (y1 - y0) / max(x1 - x0, 1e-6) * 0.9 + 0.7


def image_path(path: str | Path) -> Path:
    """The file an image is written to: a path without a suffix gets ``.png``; a folder, or a suffix
    matplotlib cannot write, is refused (a folder became ``DIR.png`` beside it). Commands check their
    ``--out`` with it before the work, not after."""
    from matplotlib.backend_bases import FigureCanvasBase

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder: name the image file, e.g. {path / 'plot.png'}")
    if not path.suffix:
        path = path.with_suffix(".png")
    kinds = FigureCanvasBase.get_supported_filetypes()
    if path.suffix[1:].lower() not in kinds:
        raise ValueError(f"{path}: matplotlib writes no '{path.suffix}' images; use one of "
                         f"{', '.join('.' + k for k in sorted(kinds))}")
    return path


def save_figure(fig: plt.Figure, path: str | Path, dpi: int = 110) -> Path:
    """Lay out, write (making the folder) and close a figure; returns the file (:func:`image_path`)."""
    try:
        path = image_path(path)
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
    return path


BOX_STYLES = {"crop": ("lime", "-"), "pose": ("lime", "-"), "no pose": ("red", "-"), "occluded": ("orange", "--"),
              "small": ("deepskyblue", ":"), "outside": ("0.6", "--"), "other camera": ("violet", "-.")}


def plot_image_boxes(image: np.ndarray, boxes: list[tuple[np.ndarray, str, str]], path: str | Path,
                     title: str = "") -> Path:
    """An RGB image with boxes ``(u0, v0, u1, v1)``, each labelled and styled by its kind (``BOX_STYLES``:
    a crop, a pose found or not, occluded, too small, partly out of view, posed from another camera)."""
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(8.0, 8.0 * h / max(w, 1) + 0.6))
    ax.imshow(image)
    seen = set()
    for (u0, v0, u1, v1), label, kind in boxes:
        color, style = BOX_STYLES.get(kind, ("white", "-"))
        ax.add_patch(plt.Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, edgecolor=color, linestyle=style,
                                   linewidth=1.6, label=None if kind in seen else kind))
        seen.add(kind)
        ax.text(u0 + 2, v0 + 2, label, color="black", fontsize=7, va="top",
                bbox={"facecolor": color, "edgecolor": "none", "pad": 1})
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    if seen:
        ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    ax.set_title(title, fontsize=8)
    return save_figure(fig, path)


def _time_label(t: float) -> str:
    """``t = 12.40 s``; seconds since the Unix epoch (a robot's log, after 2001) as a UTC date and time."""
    if t > 1e9:
        import datetime

        stamp = datetime.datetime.fromtimestamp(t, datetime.UTC)
        return f"{stamp:%Y-%m-%d %H:%M:%S}.{stamp.microsecond // 10000:02d} UTC"
    return f"t = {t:.2f} s"


def _draw_forecast(ax: plt.Axes, f: Forecast, paths: dict, color_of: dict, lim: tuple, occupancy: float | None,
                   max_modes: int) -> None:
    """One forecast on ``ax``: each track's ``paths[track_id] = (past [P, 2], future [Q, 2] or None)``
    (solid, and dashed grey), the modes (thin, opacity by weight), the most likely one (thick) with its
    1-sigma ellipses every third step, and beneath them, with ``occupancy`` (a cell size in metres), the
    people per square metre over the horizon."""
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    if occupancy and len(f):
        gx = np.arange(lim[0][0], lim[0][1] + occupancy, occupancy)
        gy = np.arange(lim[1][0], lim[1][1] + occupancy, occupancy)
        cost = f.occupancy(gx, gy).mean(0)  # [Ny, Nx] people per m^2, over the horizon
        # a power scale: the first steps' narrow peaks would leave the rest of the horizon white
        ax.imshow(cost, origin="lower", extent=(gx[0], gx[-1], gy[0], gy[-1]), cmap="Greys",
                  norm=PowerNorm(0.3, vmin=0, vmax=max(float(cost.max()), 1e-9)), alpha=0.85,
                  interpolation="bilinear")
    order = np.argsort(-f.weights)[:max_modes]
    best = int(np.argmax(f.weights)) if len(f.weights) else 0
    alphas = 0.15 + 0.6 * f.weights[order] / f.weights.max() if len(order) else order
    ellipses = []
    # one collection per track for its modes and one for all the ellipses, not an artist each: a busy frame
    # holds hundreds of modes, and making and drawing an artist apiece was most of a replay GIF's time
    for a, track_id in enumerate(f.track_ids):
        c = color_of.get(track_id, colors[a % 10])
        past, future = paths.get(track_id, (None, None))
        if past is not None and len(past):
            ax.plot(past[:, 0], past[:, 1], "-", color=c, lw=2)
            ax.plot(past[-1, 0], past[-1, 1], "o", color=c, ms=5)
        if future is not None:
            ax.plot(future[:, 0], future[:, 1], "--", color="0.4", lw=1)
        rgba = np.tile(to_rgba(c), (len(order), 1))
        rgba[:, 3] = alphas
        ax.add_collection(LineCollection(f.means[a][:, order].transpose(1, 0, 2), colors=rgba, linewidths=0.7,
                                         zorder=2), autolim=False)  # [M, F, 2] segments
        ax.plot(f.most_likely[a, :, 0], f.most_likely[a, :, 1], "-", color=c, lw=2.5)
        ellipses += [_ellipse(f.means[a, step, best], f.covariances[a, step, best], c, 0.12)
                     for step in range(2, len(f.times), 3)]
    if ellipses:
        ax.add_collection(PatchCollection(ellipses, match_original=True, zorder=1), autolim=False)
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_forecast(forecast: Forecast, path: str | Path, history: tuple | dict | None = None,
                  occupancy: float | None = None, max_modes: int = 20, title: str = "") -> Path:
    """One forecast of :meth:`Predictor.predict <hstorch.Predictor.predict>` as a PNG, in the caller's frame:
    each track's history (solid; ``history`` as :meth:`Predictor.history` returns it, or ``{track_id: [H,
    2]}``), the modes (thin, opacity by weight), the most likely one (thick) with 1-sigma ellipses, and
    with ``occupancy`` (a cell size in metres) the people per square metre over the horizon beneath."""
    if occupancy is not None and occupancy <= 0:
        raise ValueError(f"occupancy is a cell size in metres, > 0; got {occupancy!r}")
    if isinstance(history, tuple):  # Predictor.history(): ids, positions [A, H, 2], ...
        history = dict(zip(history[0], history[1], strict=True))
    paths = {}
    for track_id, xy in (history or {}).items():
        xy = np.asarray(xy, np.float64)
        paths[track_id] = (xy[np.isfinite(xy).all(-1)], None)
    pts = [forecast.means.reshape(-1, 2)] + [p for p, _ in paths.values()]
    pts = np.concatenate(pts) if len(forecast) or paths else np.zeros((1, 2))
    pts = pts[np.isfinite(pts).all(-1)] if np.isfinite(pts).any() else np.zeros((1, 2))
    lim = _fit_aspect((pts[:, 0].min(), pts[:, 0].max()), (pts[:, 1].min(), pts[:, 1].max()))
    fig, ax = plt.subplots(figsize=_map_size(lim))
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    _draw_forecast(ax, forecast, paths, {t: colors[i % 10] for i, t in enumerate(forecast.track_ids)}, lim,
                   occupancy, max_modes)
    ax.set_title((title + "\n" if title else "")
                 + f"{_time_label(forecast.timestamp)}, {count(len(forecast), 'track')}: "
                 "history (solid), modes (thin), most likely (thick, 1-sigma)"
                 + ("\ngrey: people per m^2 over the horizon" if occupancy else ""), fontsize=9)
    return save_figure(fig, path)


def scene_points_shown(recording: Recording, lim: tuple | None = None, margin: float = 1.0, cell: float = 0.05,
                       most: int = 50_000) -> np.ndarray | None:
    """``[P, 2]``: the recording's static scene points (:meth:`Recording.scene_points`) to draw, one per
    ``cell``-metre square (a lidar map holds far more than a plot can show), within ``lim`` ((x0, x1), (y0, y1))
    and ``margin`` metres beyond, at most ``most`` of them (evenly taken); None without any."""
    pts = recording.scene_points()
    if pts is None:
        return None
    pts = pts[np.isfinite(pts).all(-1)]
    if lim is not None:
        (x0, x1), (y0, y1), m = *lim, margin
        pts = pts[(pts[:, 0] >= x0 - m) & (pts[:, 0] <= x1 + m) & (pts[:, 1] >= y0 - m) & (pts[:, 1] <= y1 + m)]
    pts = np.unique(np.round(pts / cell), axis=0) * cell if len(pts) else pts
    if len(pts) > most:
        pts = pts[np.linspace(0, len(pts) - 1, most).astype(np.int64)]
    return pts if len(pts) else None


def animate_forecasts(recording: Recording, forecasts: list[Forecast], path: str | Path, num_hist: int = 8,
                      dt: float = 0.4, fps: float = 4.0, max_modes: int = 20, occupancy: float | None = None,
                      progress: bool = False) -> Path:
    """A GIF with one frame per forecast: each track's recent history (solid), what it really did next
    (dashed grey), the predicted modes (thin, opacity by weight), the most likely one (thick) and its
    1-sigma ellipses every few steps, the robot (a black square) where the recording carries its path
    (``meta["robot"]``), and the static scene (grey dots: walls, a lidar map) where it carries one
    (``meta["scene_points"]``). ``occupancy``: a cell size in metres, to draw beneath them the
    people per square metre over the whole horizon (``Forecast.occupancy`` averaged over the future
    steps), the cost map a planner would read. ``progress``: a progress bar over the frames."""
    from matplotlib.animation import PillowWriter

    df = recording.tracks[np.isfinite(recording.tracks["x"]) & np.isfinite(recording.tracks["y"])]
    by_agent = {a: g.sort_values("timestamp")[["timestamp", "x", "y"]].to_numpy()
                for a, g in df.groupby("agent_id", sort=False)}
    xs = [df["x"].min(), df["x"].max()]
    ys = [df["y"].min(), df["y"].max()]
    for f in forecasts:
        if len(f):
            xs += [np.nanmin(f.means[..., 0]), np.nanmax(f.means[..., 0])]
            ys += [np.nanmin(f.means[..., 1]), np.nanmax(f.means[..., 1])]
    from .deploy.replay import robot_positions

    robot = robot_positions(recording, np.array([f.timestamp for f in forecasts], np.float64))  # [K, 2] or None
    if robot is not None and len(robot):
        xs += [robot[:, 0].min(), robot[:, 0].max()]
        ys += [robot[:, 1].min(), robot[:, 1].max()]
    lim = _fit_aspect((min(xs), max(xs)), (min(ys), max(ys)))
    fig, ax = plt.subplots(figsize=_map_size(lim))
    walls = scene_points_shown(recording, lim)  # (beyond the map's limits a point is not seen)
    if walls is not None:  # drawn once, beneath the rest, and kept from frame to frame
        walls = ax.scatter(walls[:, 0], walls[:, 1], s=2, c="0.6", marker="s", linewidths=0, zorder=0)
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    color_of = {a: colors[i % 10] for i, a in enumerate(by_agent)}  # stable across runs
    horizon = len(forecasts[0].times) * dt if forecasts else 0.0
    if occupancy is not None and occupancy <= 0:
        raise ValueError(f"occupancy is a cell size in metres, > 0; got {occupancy!r}")

    def draw(k: int) -> None:
        # the last frame's artists go, the axes stay: clearing them re-made every tick, a third of a frame's time
        for artist in [*ax.lines, *ax.collections, *ax.patches, *ax.images]:
            if artist is not walls:
                artist.remove()
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        f = forecasts[k]
        paths = {}
        for track_id in f.track_ids:
            obs = by_agent.get(track_id)
            if obs is not None:
                past = obs[(obs[:, 0] <= f.timestamp + 1e-9) & (obs[:, 0] >= f.timestamp - (num_hist - 1) * dt - 1e-9)]
                future = obs[(obs[:, 0] >= f.timestamp - 1e-9) & (obs[:, 0] <= f.timestamp + horizon + 1e-9)]
                paths[track_id] = (past[:, 1:], future[:, 1:])
        _draw_forecast(ax, f, paths, color_of, lim, occupancy, max_modes)
        if robot is not None:  # where the robot is (the path the recording carries): who it sees, how near
            ax.plot(robot[k, 0], robot[k, 1], "s", color="k", ms=8, label="robot")
            ax.legend(loc="upper right", fontsize=7)
        ax.set_title(f"{recording.name}  {_time_label(f.timestamp)}  ({count(len(f), 'track')})\n"
                     "history (solid), what happened (dashed), modes (thin), most likely (thick, 1-sigma)"
                     + ("\ngrey: people per m^2 over the horizon" if occupancy else ""), fontsize=9)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps)  # each frame drawn once (FuncAnimation drew each twice, and the first thrice)
    try:
        with writer.saving(fig, str(path), dpi=80):
            for k in tqdm(range(len(forecasts)), desc=path.name, unit="frame", disable=not progress):
                draw(k)
                writer.grab_frame()
    finally:
        plt.close(fig)
    return path
