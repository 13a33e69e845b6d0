"""Two models compared agent by agent: the rows of ``hst eval --per-agent``, paired, and the difference of a
metric with a confidence interval that resamples people.

A person is scored in every window its track spans, windows a step apart share all but one of their steps,
and its errors in them go together, so a bootstrap over rows would give intervals far too narrow:
:func:`paired_difference` draws people (a scene's ``recording`` and ``agent_id``) with replacement, each with
all its windows.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ..data.schema import DataFormatError

KEYS = ("scene", "recording", "timestamp", "agent_id")
PERSON = ("recording", "agent_id")
DESCRIPTORS = ("observed", "keypoint_steps", "speed", "future_steps")
"""The columns of ``hst eval --per-agent`` that describe an agent-window rather than score it."""
SPEED_BINS = (0.0, 0.1, 0.3, 0.6, 1.0, 1.5)
"""Default edges (m/s) of ``hst compare --by speed``: standing, shuffling, slow, walking, brisk, fast."""


def read_rows(path: str | Path) -> pd.DataFrame:
    """A file of ``hst eval --per-agent`` (Parquet for a ``.parquet`` name, else CSV), its key columns
    checked."""
    path = Path(path)
    text = {c: str for c in ("scene", "recording", "agent_id")}  # ids as written ("007" is not 7)
    rows = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path, dtype=text)
    missing = [c for c in KEYS if c not in rows.columns]
    if missing:
        raise DataFormatError(f"no column {', '.join(map(repr, missing))}: not a file of hst eval --per-agent",
                              path=path)
    rows["agent_id"] = id_text(rows["agent_id"])
    rows["timestamp"] = rows["timestamp"].astype(float).round(6)
    dup = rows.duplicated(list(KEYS))
    if dup.any():
        raise DataFormatError(f"{int(dup.sum())} rows repeat a scene, recording, timestamp and agent_id (first: "
                              f"{_key_text(rows[dup].iloc[0])})", path=path)
    return rows


def _key_text(row: pd.Series) -> str:
    return f"scene {row['scene']}, recording {row['recording']}, {row['timestamp']:g} s, agent {row['agent_id']}"


def id_text(ids: pd.Series) -> pd.Series:
    """Track ids as text, a whole number in a float's form without its decimal point: a Parquet file keeps
    the type that was written, a CSV file is read as text, and 8, 8.0, "8" and "8.0" are one id ("007" and
    "7" are two)."""
    if pd.api.types.is_numeric_dtype(ids):
        num = ids.astype(float)
        if (num == num.round()).all():
            return num.astype("int64").astype(str)
        return ids.astype(str)
    text = ids.astype(str)
    return text.str.replace(r"^([+-]?\d+)\.0*$", r"\1", regex=True)


def pair_rows(a: pd.DataFrame, b: pd.DataFrame, metric: str, names: tuple[str, str] = ("a", "b"),
              keep: Sequence[str] = ()) -> pd.DataFrame:
    """The rows of ``a`` and ``b`` side by side (``metric`` as ``<metric>_<name>``), refused unless both score
    the same agent-windows (models evaluated on other windows, splits or protocols cannot be paired), and
    each row's ``weight`` in a mean: its known future steps for an NLL (the table's NLL averages over
    agent-steps), else 1. ``keep``: columns that describe the windows (``speed``, ``observed``), taken from
    ``a``."""
    if names[0] == names[1]:
        raise ValueError(f"the two models need two names, got {names[0]!r} twice")
    if metric in DESCRIPTORS or metric in KEYS:
        raise ValueError(f"{metric} describes the windows, it does not score them: group by it with --by {metric}"
                         if metric in DESCRIPTORS else f"{metric} is a key of the rows, not a metric")
    for rows, name in ((a, names[0]), (b, names[1])):
        if metric not in rows.columns:
            metrics = sorted(set(rows.columns) - {*KEYS, *DESCRIPTORS})
            raise ValueError(f"{name}: no column {metric!r} (its metrics: {', '.join(metrics)})")
    missing = [c for c in keep if c not in a.columns]
    if missing:
        raise ValueError(f"{names[0]}: no column {', '.join(map(repr, missing))} (a file of an older hst eval "
                         "--per-agent? evaluate again)")
    by_steps = metric == "nll" and "future_steps" in a.columns  # the table's NLL: a mean over agent-steps
    cols = list(dict.fromkeys([*KEYS, metric, *(["future_steps"] if by_steps else []), *keep]))
    pair = a[cols].merge(
        b[[*KEYS, metric]], on=list(KEYS), how="outer", suffixes=[f"_{n}" for n in names], indicator=True)
    for side, name, other in (("left_only", names[0], names[1]), ("right_only", names[1], names[0])):
        only = pair[pair["_merge"] == side]
        if len(only):
            raise ValueError(f"{len(only)} agent-windows of {name} are not in {other} (first: "
                             f"{_key_text(only.iloc[0])}): compare evaluations of the same windows "
                             "(the same data, split, --score and model step)")
    weight = pair["future_steps"].astype(float) if by_steps else 1.0
    if by_steps and "future_steps" not in keep:
        pair = pair.drop(columns="future_steps")
    return pair.drop(columns="_merge").assign(weight=weight)


def paired_difference(pair: pd.DataFrame, metric: str, names: tuple[str, str] = ("a", "b"), resamples: int = 1000,
                      seed: int = 0, level: float = 0.95) -> dict[str, dict[str, float]]:
    """Per scene of :func:`pair_rows`' ``pair``: the mean of ``metric`` for each model and of the difference
    second minus first over the agent-windows where both have a value (an FDE has none for an agent not seen
    at the last step), its ``level`` interval from ``resamples`` draws of the scene's people, and the share of
    agent-windows where the second is lower. With several scenes also ``average``: the mean of the scenes'
    means (the benchmark's average), its interval from the same draws, every scene drawn on its own. Means
    are weighted by the pair's ``weight`` (known steps, for the NLL)."""
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    a, b = (f"{metric}_{n}" for n in names)
    pair = pair[pair[a].notna() & pair[b].notna()]
    if pair.empty:
        raise ValueError(f"no agent-window has {metric} in both")
    rng = np.random.default_rng(seed)
    tails = [50 * (1 - level), 100 - 50 * (1 - level)]
    out, draws = {}, []
    for scene, rows in pair.groupby("scene", sort=False):
        w = rows["weight"]
        diff = rows[b] - rows[a]
        person = pd.DataFrame({"sum": diff * w, "weight": w}).groupby([rows[c] for c in PERSON]).sum()
        pick = rng.integers(0, len(person), (resamples, len(person)))  # [R, people]
        means = person["sum"].to_numpy()[pick].sum(1) / person["weight"].to_numpy()[pick].sum(1)  # [R]
        draws.append(means)
        lo, hi = np.percentile(means, tails)
        out[str(scene)] = {"rows": len(rows), "people": len(person), names[0]: float(np.average(rows[a], weights=w)),
                           names[1]: float(np.average(rows[b], weights=w)),
                           "difference": float(np.average(diff, weights=w)), "low": float(lo), "high": float(hi),
                           "lower_share": float((diff < 0).mean())}
    if len(out) > 1:
        lo, hi = np.percentile(np.mean(draws, 0), tails)
        out["average"] = {"rows": int(sum(r["rows"] for r in out.values())),
                          "people": int(sum(r["people"] for r in out.values())),
                          **{k: float(np.mean([r[k] for r in out.values()])) for k in (*names, "difference")},
                          "low": float(lo), "high": float(hi),
                          "lower_share": float(np.mean([r["lower_share"] for r in out.values()]))}
    return out


def extreme_cases(pair: pd.DataFrame, metric: str, names: tuple[str, str] = ("a", "b"), n: int = 5
                  ) -> dict[str, pd.DataFrame]:
    """The ``n`` people of :func:`pair_rows`' ``pair`` for whom the second model's ``metric`` is furthest
    above the first's (``"worse"``, largest difference first) and furthest below (``"better"``), each in
    the window where it is so (windows a step apart are nearly one case: one per person), with its keys,
    both values and the ``difference`` (second minus first)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    a, b = (f"{metric}_{m}" for m in names)
    rows = pair[pair[a].notna() & pair[b].notna()][[*KEYS, a, b]]
    rows = rows.assign(difference=rows[b] - rows[a])
    person = ["scene", *PERSON]
    return {side: rows.sort_values("difference", ascending=side == "better", kind="stable")
            .drop_duplicates(person).head(n).reset_index(drop=True) for side in ("worse", "better")}


def group_labels(values: pd.Series, edges: Sequence[float] | None = None) -> pd.Series:
    """Each value's group as an ordered categorical: the bin of ``edges`` it falls in (``"[0.1, 0.3)"``,
    ``"[1.5, inf)"``, ``"(-inf, 0)"``), or with no ``edges`` the value itself (at most 24 distinct values: a
    column such as ``observed``); ``"unknown"`` for NaN (the speed of an agent seen once)."""
    known = values.notna()
    if edges is None:
        distinct = np.sort(values[known].unique())
        if len(distinct) > 24:
            raise ValueError(f"{values.name}: {len(distinct)} distinct values; group it into bins (--bins)")
        labels = [_num(v) if isinstance(v, (int, float, np.number)) else str(v) for v in distinct]
        out = values.map(dict(zip(distinct, labels, strict=True)))
    else:
        e = np.asarray(sorted(set(map(float, edges))))
        if not len(e):
            raise ValueError("bins: give at least one edge")
        ends = [-np.inf, *e, np.inf]
        labels = [f"{'(' if lo == -np.inf else '['}{_num(lo)}, {_num(hi)})" for lo, hi in zip(ends[:-1], ends[1:],
                                                                                              strict=True)]
        idx = np.searchsorted(e, values.to_numpy(float), side="right")  # 0: below the first edge
        out = pd.Series(np.asarray(labels, dtype=object)[np.clip(idx, 0, len(labels) - 1)], index=values.index)
        used = set(out[known])
        labels = [lab for lab in labels if lab in used]
    out = out.where(known, "unknown")
    order = labels + (["unknown"] if (~known).any() else [])
    return pd.Series(pd.Categorical(out, categories=order, ordered=True), index=values.index, name=values.name)


def _num(x: float) -> str:
    """``x`` as the shortest text that reads back as it (``0.1``, ``1``, ``inf``)."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def paired_by_group(pair: pd.DataFrame, metric: str, column: str, names: tuple[str, str] = ("a", "b"),
                    edges: Sequence[float] | None = None, **kwargs: object) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`paired_difference` within each group of ``column`` (:func:`group_labels` with ``edges``): per
    group, per scene and their average, the difference and its interval by people, in the groups' order."""
    groups = group_labels(pair[column], edges)
    out = {}
    for label in groups.cat.categories:
        rows = pair[(groups == label).to_numpy()]
        a, b = (f"{metric}_{n}" for n in names)
        if (rows[a].notna() & rows[b].notna()).any():
            out[str(label)] = paired_difference(rows, metric, names, **kwargs)
    return out
