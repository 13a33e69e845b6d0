"""Plots of scenes and predictions: histories, ground truth, the predicted modes and their uncertainty."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from .data.dataset import SceneBatch  # noqa: E402
from .prediction import Prediction  # noqa: E402


def _ellipse(mean: np.ndarray, cov: np.ndarray, color: str, alpha: float) -> Ellipse:
    """The 1-sigma ellipse of a 2-D Gaussian."""
    vals, vecs = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * np.sqrt(np.maximum(vals[::-1], 0))
    return Ellipse(mean, w, h, angle=angle, facecolor=color, edgecolor="none", alpha=alpha)


def plot_predictions(batch: SceneBatch, predictions: dict[str, Prediction], path: str | Path,
                     index: int = 0, max_modes: int = 20, title: str = "") -> Path:
    """One panel per model for scene ``index`` of ``batch``: history (solid), ground truth (dashed),
    modes (thin, opacity by weight), the most likely mode (thick) and 1-sigma ellipses at the last step."""
    pos = batch.positions[index].numpy()  # [A, T, 2]
    H = batch.num_hist
    real = np.isfinite(pos[:, :H]).all(-1).any(-1)
    scored = batch.score_mask[index].numpy()
    fig, axes = plt.subplots(1, len(predictions), figsize=(6 * len(predictions), 6), squeeze=False)
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    for ax, (name, pred) in zip(axes[0], predictions.items(), strict=True):
        means = pred.means[index].numpy()  # [A, F, M, 2]
        cov = pred.covariance[index].numpy()  # [A, F, M, 2, 2]
        w = pred.probs[index].numpy()  # [M]
        ml = int(pred.most_likely_mode()[index])
        order = np.argsort(-w)[:max_modes]
        for a in np.flatnonzero(real):
            c = colors[a % 10]
            ax.plot(*pos[a, :H].T, "-", color=c, lw=2)
            ax.plot(*pos[a, H - 1], "o", color=c, ms=4)
            ax.plot(*pos[a, H - 1:].T, "--", color="k", lw=1, alpha=0.6)
            if not scored[a]:
                continue
            for m in order:
                track = np.vstack([pos[a, H - 1], means[a, :, m]])
                ax.plot(*track.T, "-", color=c, lw=0.8, alpha=0.25 + 0.75 * w[m] / w.max())
                ax.add_patch(_ellipse(means[a, -1, m], cov[a, -1, m], c, 0.08))
            ax.plot(*np.vstack([pos[a, H - 1], means[a, :, ml]]).T, "-", color=c, lw=2.5)
        ax.set_title(f"{name} ({pred.num_modes} mode{'s' if pred.num_modes > 1 else ''})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    fig.suptitle(title or "history (solid), ground truth (dashed black), predictions (thin; thick = most likely)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
