"""The paper's studies as functions: error against observed history (Figure 7), feature parity (Table III),
and predicted modes of a scene (Figures 5 and 6).

Every study takes named forecasters (an HST checkpoint, a shipped model or a baseline), so the same
command runs on the synthetic crowd (``--dataset crowd``), converted JRDB (``--dataset jrdb``), an ETH/UCY
split (``--dataset eth_ucy``) and your own recordings (``--dataset table``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from ..data.dataset import WindowDataset, collate_scenes  # noqa: E402
from ..data.schema import Recording  # noqa: E402
from ..data.transforms import Compose, ObservedSteps, Transform  # noqa: E402
from ..data.windows import WindowSpec  # noqa: E402
from ..models.registry import Forecaster  # noqa: E402
from ..viz import save_figure  # noqa: E402
from .runner import evaluate  # noqa: E402

STUDY_KEYS = ("min_ade", "min_fde", "ml_ade", "nll")


def resolve_spec(spec: str) -> tuple[str, str]:
    """``("baseline" | "pretrained" | "path", name)`` for a study's model spec; a spec that is none of them
    (no such file either) is refused with the names it could have meant."""
    from .. import list_models
    from .._summary import did_you_mean
    from ..models.hst.pretrained import list_pretrained

    baselines = [m for m in list_models() if m != "hst"]
    if spec in baselines:
        return "baseline", spec
    if spec.startswith("pretrained:"):
        return "pretrained", spec.split(":", 1)[1]
    if spec in list_pretrained():  # a shipped model's bare name
        if Path(spec).exists():
            raise FileNotFoundError(f"{spec}: both a shipped model and a file or folder here; say which: "
                                    f"pretrained:{spec} or ./{spec}")
        return "pretrained", spec
    if Path(spec).exists():
        return "path", spec
    known = baselines + [f"pretrained:{n}" for n in list_pretrained()]
    raise FileNotFoundError(f"{spec}: no such run folder or model file, and not a baseline ({', '.join(baselines)}) "
                            f"or a shipped model (pretrained:NAME, `hst models`){did_you_mean([spec], known)}")


def load_forecaster(spec: str) -> Forecaster:
    """A registered baseline (``constant-velocity``), a shipped model (``pretrained:eth_ucy-zara1``, or its bare
    name) or an HST run folder / checkpoint."""
    from .. import create_model
    from ..models.hst.pretrained import load_pretrained
    from ..train.checkpoint import load_model

    kind, name = resolve_spec(spec)
    if kind == "baseline":
        return create_model(name)
    if kind == "pretrained":
        return load_pretrained(name)
    return load_model(name)


def model_dt(spec: str) -> float | None:
    """Seconds per step of the model :func:`load_forecaster` loads from ``spec``, as its training recorded
    (None for a baseline, or when unknown)."""
    from ..train.checkpoint import weights_dt

    kind, name = resolve_spec(spec)
    return None if kind == "baseline" else weights_dt(name)


def history_study(models: dict[str, Forecaster], recordings: Sequence[Recording], spec: WindowSpec,
                  base_transform: Transform | None = None, steps: Sequence[int] | None = None,
                  horizons_s: Sequence[float] = (), batch_size: int = 64, every: int = 1, progress: bool = True
                  ) -> dict[str, dict[str, dict[str, float]]]:
    """``{model: {"k": metrics}}`` for exactly k = 1..H observed steps, plus ``"all"`` (every scored agent
    with the history it has). ``every``: evaluate every n-th window only (a fixed, data-blind thinning)."""
    from torch.utils.data import Subset

    steps = list(steps or range(1, spec.num_hist + 1))
    out: dict[str, dict[str, dict[str, float]]] = {name: {} for name in models}
    for k in [None, *steps]:
        ts = [t for t in (base_transform, None if k is None else ObservedSteps(k)) if t is not None]
        ds = WindowDataset(list(recordings), spec, transform=Compose(ts) if ts else None)
        if every > 1:
            ds = Subset(ds, list(range(0, len(ds), every)))
        for name, model in models.items():
            key = "all" if k is None else str(k)
            out[name][key] = evaluate(model, ds, horizons_s, batch_size=batch_size, progress=progress,
                                      desc=f"{name} k={key}")
    return out


def plot_history_study(results: dict[str, dict[str, dict[str, float]]], path: str | Path, dt: float,
                       title: str = "") -> Path:
    """minADE and minFDE against the number of observed steps, one line per model (Figure 7)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in zip(axes, ("min_ade", "min_fde"), ("minADE [m]", "minFDE [m]"), strict=True):
        for name, per_k in results.items():
            ks = sorted(int(k) for k in per_k if k != "all")
            ys = [per_k[str(k)][key] for k in ks]
            ax.plot(ks, ys, "o-", label=name)
        ax.set_xlabel(f"observed steps (x {dt:.2f} s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.set_xticks(ks)
    axes[0].legend()
    fig.suptitle(title or "error against the number of observed history steps")
    return save_figure(fig, path)


def study_table(results: dict[str, dict[str, dict[str, float]]], keys: Sequence[str] = STUDY_KEYS) -> str:
    """A Markdown table: each model with every agent ("all") and at exactly 1 observed step (Table III)."""
    cols = [f"{k} ({w})" for w in ("all", "1 step") for k in keys]
    lines = ["| model | agents (all / 1 step) | " + " | ".join(cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for name, per_k in results.items():
        row = [f"{per_k['all']['num_agents_scored']} / {per_k.get('1', {}).get('num_agents_scored', '-')}"]
        for w in ("all", "1"):
            for k in keys:
                v = per_k.get(w, {}).get(k)
                row.append(f"{v:.3f}" if isinstance(v, float) and math.isfinite(v) else "-")
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def write_history_study(results: dict, out: str | Path, dt: float, meta: dict | None = None) -> dict[str, Path]:
    """history.json, history.png and history.md under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "history.json", "png": out / "history.png", "md": out / "history.md"}
    paths["json"].write_text(json.dumps({**(meta or {}), "results": results}, indent=2) + "\n")
    plot_history_study(results, paths["png"], dt)
    paths["md"].write_text(study_table(results) + "\n")
    return paths


def pick_window(dataset: WindowDataset, max_windows: int = 400) -> int:
    """A window worth plotting: the most scored agents among the first ``max_windows`` windows."""
    best, best_n = 0, -1
    for i in range(min(len(dataset), max_windows)):
        n = int(dataset[i].score_mask.sum())
        if n > best_n:
            best, best_n = i, n
    return best


def plot_modes(models: dict[str, Forecaster], dataset: WindowDataset, path: str | Path, index: int | None = None,
               title: str = "", agent_id: object = None) -> Path:
    """Predicted modes and their 1-sigma ellipses of one window, one panel per model (Figures 5 and 6);
    with ``agent_id`` that agent's alone (an id of the window's, compared as text: 8, 8.0 and "8" alike)."""
    from ..viz import plot_predictions
    from .compare import id_text

    i = pick_window(dataset) if index is None else index
    if not 0 <= i < len(dataset):
        raise ValueError(f"window {i} is out of range: the dataset has {len(dataset)} windows")
    scene = dataset[i]
    row = None
    if agent_id is not None:
        ids = list(id_text(pd.Series(scene.agent_ids)))
        want = id_text(pd.Series([agent_id]))[0]
        if want not in ids:
            shown = ", ".join(ids[:12]) + (f", ... ({len(ids)} in all)" if len(ids) > 12 else "")
            raise ValueError(f"agent {agent_id} is not in window {i} ({scene.recording}, {scene.timestamp:g} s; "
                             f"its agents: {shown})")
        row = ids.index(want)
    batch = collate_scenes([scene])
    preds = {name: m.forecast(batch) for name, m in models.items()}
    return plot_predictions(batch, preds, path, agent=row, title=title or f"window {i}")
