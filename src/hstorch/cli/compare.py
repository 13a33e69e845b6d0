"""``hst compare``: two models' ``hst eval --per-agent`` files, paired agent by agent."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from ..data import eth_ucy
from ..eval.compare import (
    DESCRIPTORS,
    SPEED_BINS,
    extreme_cases,
    pair_rows,
    paired_by_group,
    paired_difference,
    read_rows,
)
from ._common import image_out, positive


def _named(spec: str) -> tuple[str, str]:
    """``NAME=FILE`` or ``FILE`` (named by its stem)."""
    name, sep, path = spec.partition("=")
    return (name, path) if sep and name else (Path(spec).stem, spec)


def _print_table(res: dict, name_a: str, name_b: str, first: tuple[str, ...] = ("",)) -> None:
    """:func:`paired_difference`'s figures as a text table, a row per key (a scene, or a tuple of labels)."""
    head = [*first, "agent-windows", "people", name_a, name_b, "difference", "interval", f"{name_b} lower in"]
    table = [head] + [[*(key if isinstance(key, tuple) else (key,)), f"{r['rows']:,}", f"{r['people']:,}",
                       f"{r[name_a]:.3f}", f"{r[name_b]:.3f}", f"{r['difference']:+.3f}",
                       f"[{r['low']:+.3f}, {r['high']:+.3f}]", f"{r['lower_share']:.0%}"] for key, r in res.items()]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    for row in table:
        print("  ".join(c.ljust(w) if i < len(first) else c.rjust(w)
                        for i, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip())


def cmd_compare(args: argparse.Namespace) -> int:
    if args.bins is not None and not args.by:
        raise SystemExit("hst compare: --bins groups the --by column; pass --by too")
    plot = image_out("compare --plot", args.plot) if args.plot else None  # a bad path refused before the work
    named = [_named(spec) for spec in (args.first, *args.others)]
    names = [n for n, _ in named]
    if len(set(names)) < len(names):  # the same stem twice: number them
        names = [f"{n} ({i + 1})" if names.count(n) > 1 else n for i, n in enumerate(names)]
    if args.scene:
        args.scene = [x for part in args.scene for x in part.split(",") if x]
    tables = []
    for name, (_, path) in zip(names, named, strict=True):
        rows = read_rows(path)
        if args.scene:  # the scenes asked for, in every file
            unknown = sorted(set(args.scene) - set(rows["scene"].astype(str)))
            if unknown:
                raise SystemExit(f"hst compare: {path} ({name}) has no scene {', '.join(map(repr, unknown))} (its "
                                 f"scenes: {', '.join(map(str, rows['scene'].unique()))})")
            rows = rows[rows["scene"].astype(str).isin(args.scene)]
        tables.append(rows)
    several = len(named) > 2
    results = []
    for k in range(1, len(named)):  # each later model against the first
        pair_plot = plot
        if several:
            print(("\n" if k > 1 else "") + f"== {names[k]} against {names[0]} ==")
            if plot is not None:
                pair_plot = plot.with_name(f"{plot.stem}-{_slug(names[k])}{plot.suffix}")
        results.append(_compare_pair(args, tables[0], tables[k], (names[0], names[k]),
                                     (named[0][1], named[k][1]), pair_plot))
    if args.output_json:
        out = Path(args.output_json)
        out.parent.mkdir(parents=True, exist_ok=True)
        doc = results[0] if not several else {"metric": args.metric, "first": results[0]["first"],
                                              "comparisons": results}
        out.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {out}")
    return 0


def _slug(name: str) -> str:
    """``name`` as a piece of a file name."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _compare_pair(args: argparse.Namespace, a: pd.DataFrame, b: pd.DataFrame, names: tuple[str, str],
                  paths: tuple[str, str], plot: Path | None) -> dict:
    """One pair's tables, groups, cases and plots, printed; its figures as the JSON document of one pair."""
    name_a, name_b = names
    pair = pair_rows(a, b, args.metric, names, keep=[args.by] if args.by else [])
    res = paired_difference(pair, args.metric, names, resamples=args.resamples, seed=args.seed, level=args.level)
    print(f"{args.metric}: {name_b} - {name_a}, over the agent-windows both score (negative: {name_b} lower); "
          f"{args.level:.0%} interval from {args.resamples} draws of each scene's people")
    _print_table(res, name_a, name_b)
    if "average" in res:
        print("average: the mean of the scenes' figures (the benchmark's), its interval from the same draws")
    groups = {}
    if args.by:
        edges = args.bins if args.bins is not None else (SPEED_BINS if args.by == "speed" else None)
        groups = paired_by_group(pair, args.metric, args.by, names, edges=edges, resamples=args.resamples,
                                 seed=args.seed, level=args.level)
        unit = " (m/s, between the last two observed positions)" if args.by == "speed" else ""
        print(f"\nby {args.by}{unit}: each group's people drawn on their own")
        _print_table({(label, scene): r for label, part in groups.items() for scene, r in part.items()},
                     name_a, name_b, first=(args.by, "scene"))
    cases = extreme_cases(pair, args.metric, names, args.cases) if args.cases else {}
    for side, rows in cases.items():
        print(f"\nthe {len(rows)} {'person' if len(rows) == 1 else 'people'} for whom {name_b} is "
              f"{'furthest above' if side == 'worse' else 'furthest below'} {name_a}, each in its most extreme window:")
        shown = rows.assign(timestamp=rows["timestamp"].map("{:g}".format))
        print(shown.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if cases:
        top = cases["worse"].iloc[0]
        data = (f"--dataset eth_ucy --scene {top['scene']} --data-root DIR" if top["scene"] in eth_ucy.SCENES
                else "--dataset ... --data-root DIR")
        print(f"to plot one: hst study modes --model {name_a}=... --model {name_b}=... {data} --recording "
              f"{top['recording']} --timestamp {top['timestamp']:g} --agent {top['agent_id']} --out case.png")
    if plot:
        from ..viz import plot_grouped_difference, plot_paired_difference

        print(f"wrote {plot_paired_difference(res, plot, args.metric, names, args.level)}")
        if groups:  # beside it: <name>-by-<column>.png
            path = plot_grouped_difference(groups, plot.with_name(f"{plot.stem}-by-{args.by}{plot.suffix}"),
                                           args.metric, names, args.by, args.level)
            print(f"wrote {path}")
    return {"metric": args.metric, "first": {"name": name_a, "path": paths[0]},
            "second": {"name": name_b, "path": paths[1]}, "resamples": args.resamples, "seed": args.seed,
            "level": args.level, "scenes": res, **({"by": args.by, "groups": groups} if args.by else {}),
            **({"cases": {side: rows.to_dict(orient="records") for side, rows in cases.items()}} if cases else {})}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    c = sub.add_parser("compare", help="two models' hst eval --per-agent files, paired agent by agent: the "
                                       "difference of a metric, with an interval by people")
    c.add_argument("first", metavar="[NAME=]FILE", help="the first model's hst eval --per-agent file")
    c.add_argument("others", nargs="+", metavar="[NAME=]FILE",
                   help="the second's, of the same windows (or several: each compared with the first, as "
                        "ablations with the full model; --plot then writes one per model, named after it)")
    c.add_argument("--metric", default="min_ade",
                   help="a column of the files: min_ade (default), min_fde, ml_ade, ml_fde, joint_min_ade, "
                        "joint_min_fde, nll")
    c.add_argument("--resamples", type=positive(int), default=1000, help="bootstrap draws of people (default 1000)")
    c.add_argument("--level", type=float, default=0.95, help="the interval's level (default 0.95)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--output-json", help="write the figures to this JSON file")
    c.add_argument("--plot", metavar="PNG", help="draw each scene's difference and interval (with --by, also "
                                                 "each group's, beside it as PNG's name with -by-<column>)")
    c.add_argument("--scene", action="append", metavar="SCENE[,SCENE]",
                   help="these scenes of the files only (the 'scene' column: eth, hotel, ... or table; repeat, or "
                        "separate by commas)")
    c.add_argument("--by", choices=list(DESCRIPTORS),
                   help="also the difference within groups of this column: speed (m/s between the last two "
                        "observed positions, in bins), observed (history steps seen), keypoint_steps (history "
                        "steps with a pose) or future_steps")
    c.add_argument("--bins", type=float, nargs="+", metavar="EDGE",
                   help="--by: the groups' edges (default for speed: " + " ".join(f"{e:g}" for e in SPEED_BINS)
                        + "; for the others each value its own group)")
    c.add_argument("--cases", type=positive(int), metavar="N",
                   help="also list the N agent-windows where the second is furthest above the first and the N "
                        "where it is furthest below (to plot with hst study modes --recording --timestamp --agent)")
    c.set_defaults(func=cmd_compare)
