"""hst compare: two models' per-agent rows paired, the difference with an interval by people."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.cli import main
from hstorch.eval.compare import group_labels, pair_rows, paired_by_group, paired_difference, read_rows


def rows(people=10, windows=20, scenes=("s1",), seed=0, spread=0.0):
    """Per-agent rows: each person in ``windows`` windows; min_ade a person's level plus ``spread`` noise."""
    rng = np.random.default_rng(seed)
    out = []
    for scene in scenes:
        for p in range(people):
            level = rng.uniform(0.1, 1.0)
            for w in range(windows):
                out.append((scene, "rec", 0.4 * (w + p), p, level + spread * rng.normal()))
    return pd.DataFrame(out, columns=["scene", "recording", "timestamp", "agent_id", "min_ade"])


def compared(a, b, **kw):
    return paired_difference(pair_rows(a, b, "min_ade", ("a", "b")), "min_ade", ("a", "b"), **kw)


def test_the_same_rows_differ_by_nothing_and_rows_lower_by_c_by_exactly_c():
    a = rows()
    same = compared(a, a.copy())["s1"]
    assert (same["difference"], same["low"], same["high"], same["lower_share"]) == (0.0, 0.0, 0.0, 0.0)
    b = a.assign(min_ade=a["min_ade"] - 0.1)
    lower = compared(a, b)["s1"]
    assert lower["difference"] == pytest.approx(-0.1) and lower["low"] == pytest.approx(-0.1)
    assert lower["high"] == pytest.approx(-0.1) and lower["lower_share"] == 1.0
    assert (lower["rows"], lower["people"]) == (200, 10)
    assert lower["a"] == pytest.approx(a["min_ade"].mean()) and lower["b"] == pytest.approx(b["min_ade"].mean())


def test_the_interval_resamples_people_not_rows():
    """Each person's windows go together: a difference that is a person's own (the same in all 20 of its
    windows) is as uncertain as 10 draws, not 200; an interval over rows would be about sqrt(20) narrower."""
    a = rows(people=10, windows=20, seed=1)
    person_effect = np.random.default_rng(2).normal(0, 0.1, 10)
    b = a.assign(min_ade=a["min_ade"] + person_effect[a["agent_id"]])
    r = compared(a, b, resamples=4000)["s1"]
    d = person_effect - person_effect.mean()
    want = 2 * 1.96 * np.sqrt((d ** 2).mean() / 10)  # the normal interval of a mean of 10 people
    assert 0.75 * want < r["high"] - r["low"] < 1.25 * want


@settings(max_examples=25, deadline=None)
@given(shift=st.floats(-1.0, 1.0), seed=st.integers(0, 1000), scenes=st.integers(1, 3))
def test_shifting_the_second_model_shifts_the_difference_and_its_interval(shift, seed, scenes):
    a = rows(people=6, windows=5, scenes=tuple(f"s{k}" for k in range(scenes)), seed=seed)
    b = rows(people=6, windows=5, scenes=tuple(f"s{k}" for k in range(scenes)), seed=seed + 1, spread=0.2)
    base, moved = compared(a, b, seed=3), compared(a, b.assign(min_ade=b["min_ade"] + shift), seed=3)
    assert set(base) == {f"s{k}" for k in range(scenes)} | ({"average"} if scenes > 1 else set())
    for key in base:
        for f in ("difference", "low", "high"):
            assert moved[key][f] == pytest.approx(base[key][f] + shift, abs=1e-9)
        assert base[key]["low"] <= base[key]["high"]
    if scenes > 1:
        assert base["average"]["difference"] == pytest.approx(np.mean([base[f"s{k}"]["difference"]
                                                                       for k in range(scenes)]))


def test_only_the_same_windows_pair_up_and_missing_values_are_left_out():
    a = rows()
    first = r"1 agent-windows of a are not in b \(first: scene s1, recording rec, 0 s, agent 0\)"
    with pytest.raises(ValueError, match=first):
        pair_rows(a, a.iloc[1:], "min_ade", ("a", "b"))
    with pytest.raises(ValueError, match="a: no column 'min_fde' \\(its metrics: min_ade\\)"):
        pair_rows(a, a, "min_fde", ("a", "b"))
    with pytest.raises(ValueError, match="two names"):
        pair_rows(a, a, "min_ade", ("a", "a"))
    b = a.copy()
    b.loc[:49, "min_ade"] = np.nan  # an FDE of agents not seen at the end: no value
    assert compared(a, b)["s1"]["rows"] == 150


def test_read_rows_takes_csv_and_parquet_alike_and_names_a_wrong_file(tmp_path):
    a = rows().assign(agent_id=lambda r: r["agent_id"].astype(float))  # ids written as 3.0 in Parquet
    a.to_parquet(tmp_path / "a.parquet")
    a.assign(agent_id=lambda r: r["agent_id"].astype(int)).to_csv(tmp_path / "a.csv", index=False)
    pq, csv = read_rows(tmp_path / "a.parquet"), read_rows(tmp_path / "a.csv")
    assert len(pair_rows(pq, csv, "min_ade", ("pq", "csv"))) == len(a)  # 3.0 and 3 are one id
    a.assign(agent_id=lambda r: r["agent_id"].map("{:.1f}".format)).to_csv(tmp_path / "b.csv", index=False)
    assert len(pair_rows(pq, read_rows(tmp_path / "b.csv"), "min_ade", ("pq", "b"))) == len(a)  # "3.0" too
    # ids as written: "007" and "7" are two people, in a CSV file as in a Parquet one
    z = rows(people=2, windows=1).assign(agent_id=["007", "7"], recording="0042")
    z.to_csv(tmp_path / "z.csv", index=False)
    z.to_parquet(tmp_path / "z.parquet")
    for f in ("z.csv", "z.parquet"):
        got = read_rows(tmp_path / f)
        assert list(got["agent_id"]) == ["007", "7"] and set(got["recording"]) == {"0042"}
    a.drop(columns="recording").to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(ValueError, match=r"bad.csv.*no column 'recording'"):
        read_rows(tmp_path / "bad.csv")
    pd.concat([a, a.iloc[:1]]).to_csv(tmp_path / "twice.csv", index=False)
    with pytest.raises(ValueError, match="twice.csv.*1 rows repeat"):
        read_rows(tmp_path / "twice.csv")


def test_hst_compare_of_two_evaluations(tmp_path, capsys):
    from test_calibrate import recording

    rec = recording(seed=1, agents=5, frames=50)
    rec.tracks = rec.tracks[~((rec.tracks.agent_id == 0) & (rec.tracks.frame > 35))].reset_index(drop=True)
    rec.to_parquet(tmp_path / "log.parquet")  # a track that ends early: windows with fewer known steps
    for model, out in (("constant-velocity", "cv.csv"), ("constant-velocity-sampled", "cvs.parquet")):
        assert main(["eval", "--model", model, "--files", str(tmp_path / "log.parquet"), "--per-agent",
                     str(tmp_path / out), "--output-json", str(tmp_path / f"{out}.json")]) == 0
    capsys.readouterr()
    assert main(["compare", f"cv={tmp_path / 'cv.csv'}", str(tmp_path / "cvs.parquet"), "--metric", "ml_ade",
                 "--output-json", str(tmp_path / "c.json"), "--plot", str(tmp_path / "c.png")]) == 0
    said = capsys.readouterr().out
    assert "ml_ade: cvs - cv" in said and "table" in said
    from PIL import Image

    with Image.open(tmp_path / "c.png") as im:
        assert im.size[0] > 400 and im.size[1] > 80  # a bar for the one scene
    got = json.loads((tmp_path / "c.json").read_text())
    r = got["scenes"]["table"]
    cv, cvs = (json.loads((tmp_path / f"{f}.json").read_text())["ml_ade"] for f in ("cv.csv", "cvs.parquet"))
    assert (r["cv"], r["cvs"]) == (pytest.approx(cv), pytest.approx(cvs))
    assert r["difference"] == pytest.approx(cvs - cv) and r["low"] <= r["difference"] <= r["high"]
    # the NLL weighs agent-steps, as the table's does
    assert main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.parquet"), "--metric", "nll",
                 "--output-json", str(tmp_path / "n.json")]) == 0
    r = json.loads((tmp_path / "n.json").read_text())["scenes"]["table"]
    cv, cvs = (json.loads((tmp_path / f"{f}.json").read_text())["nll"] for f in ("cv.csv", "cvs.parquet"))
    assert (r["cv"], r["cvs"], r["difference"]) == (pytest.approx(cv), pytest.approx(cvs), pytest.approx(cvs - cv))
    assert main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.parquet"), "--metric", "speedy"]) == 2
    assert "no column 'speedy'" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.parquet"), "--metric", "speed"]) == 2
    assert "speed describes the windows, it does not score them: group by it with --by speed" in capsys.readouterr().err


def test_the_extreme_cases_one_per_person_and_their_plot(tmp_path, capsys, monkeypatch):
    """hst compare --cases names the people where the second model is furthest from the first, and hst study
    modes plots the window a row names, with that agent's own figures in the title."""
    from test_calibrate import recording

    import hstorch.viz as viz

    recording(seed=2, agents=6, frames=60).to_parquet(tmp_path / "log.parquet")
    for model, out in (("constant-velocity", "cv.csv"), ("constant-velocity-sampled", "cvs.csv")):
        assert main(["eval", "--model", model, "--files", str(tmp_path / "log.parquet"), "--per-agent",
                     str(tmp_path / out)]) == 0
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.csv"), "--cases", "2",
                 "--output-json", str(tmp_path / "c.json")]) == 0
    said = capsys.readouterr().out
    assert "the 2 people for whom cvs is furthest above cv" in said and "to plot one: hst study modes" in said
    cases = json.loads((tmp_path / "c.json").read_text())["cases"]
    a, b = read_rows(tmp_path / "cv.csv"), read_rows(tmp_path / "cvs.csv")
    diff = pair_rows(a, b, "min_ade", ("cv", "cvs")).eval("min_ade_cvs - min_ade_cv")
    worse, better = cases["worse"], cases["better"]
    assert worse[0]["difference"] == pytest.approx(diff.max()) and better[0]["difference"] == pytest.approx(diff.min())
    assert worse[0]["difference"] >= worse[1]["difference"] and len({c["agent_id"] for c in worse}) == 2

    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    case = better[0]
    assert main(["study", "modes", "--files", str(tmp_path / "log.parquet"), "--model", "cv=constant-velocity",
                 "--model", "cvs=constant-velocity-sampled", "--recording", case["recording"], "--timestamp",
                 str(case["timestamp"]), "--agent", str(case["agent_id"]), "--out", str(tmp_path / "m.png")]) == 0
    (fig,) = figures
    titles = [ax.get_title() for ax in fig.axes]
    # the sampled baseline draws the same modes for this agent-window as in the evaluation
    assert titles[0].startswith(f"cv (1 mode)\nminADE {case['min_ade_cv']:.2f} m")
    assert titles[1].startswith(f"cvs (20 modes)\nminADE {case['min_ade_cvs']:.2f} m")
    assert f"at {case['timestamp']:g} s, agent {case['agent_id']}" in fig._suptitle.get_text()
    viz.plt.close(fig)
    base = ["study", "modes", "--files", str(tmp_path / "log.parquet"), "--model", "constant-velocity",
            "--out", str(tmp_path / "m.png")]
    for extra, match in ((["--window", "0", "--timestamp", "4"], "not both"),
                         (["--recording", case["recording"]], "--recording needs --timestamp"),
                         (["--timestamp", "-50"], "has no window at -50 s"),
                         (["--window", "0", "--agent", "no-one"], "agent no-one is not in window 0"),
                         (["--agent", "no-one"], "agent no-one is scored in no window of any recording")):
        with pytest.raises(SystemExit, match=match):
            main(base + extra)
    capsys.readouterr()
    assert main(base + ["--agent", str(case["agent_id"])]) == 0  # the agent alone: its first scored window
    first = a[a["agent_id"] == str(case["agent_id"])]["timestamp"].min()
    assert f"agent {case['agent_id']}: its first scored window, {case['recording']} at {first:g} s" in \
        capsys.readouterr().out


def test_hst_compare_of_some_scenes_only(tmp_path, capsys):
    a = rows(scenes=("s1", "s2"), seed=3)
    b = a.assign(min_ade=a["min_ade"] + np.where(a["scene"] == "s2", 0.5, 0.1))
    a.to_csv(tmp_path / "a.csv", index=False)
    b.to_csv(tmp_path / "b.csv", index=False)
    assert main(["compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--scene", "s2", "--cases", "1",
                 "--output-json", str(tmp_path / "c.json")]) == 0
    got = json.loads((tmp_path / "c.json").read_text())
    assert list(got["scenes"]) == ["s2"] and got["scenes"]["s2"]["difference"] == pytest.approx(0.5)
    assert {c["scene"] for side in got["cases"].values() for c in side} == {"s2"}
    with pytest.raises(SystemExit, match=r"a.csv \(a\) has no scene 'eth' \(its scenes: s1, s2\)"):
        main(["compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--scene", "s1,eth"])
    assert main(["compare", "--scene", "s1", "--scene", "s2", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"),
                 "--output-json", str(tmp_path / "d.json")]) == 0  # before the files, and repeated
    assert list(json.loads((tmp_path / "d.json").read_text())["scenes"]) == ["s1", "s2", "average"]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.floats(-1, 5), st.just(float("nan"))), min_size=1, max_size=60),
       st.lists(st.floats(0, 3), min_size=1, max_size=5, unique=True))
def test_group_labels_put_every_value_in_the_one_bin_that_holds_it(values, edges):
    v = pd.Series(values, name="speed")
    g = group_labels(v, edges)
    e = sorted(edges)
    ends = [-math.inf, *e, math.inf]
    for x, label in zip(values, g, strict=True):
        if np.isnan(x):
            assert label == "unknown"
            continue
        lo, hi = (float(t) for t in label[1:-1].split(", "))  # "[0.1, 0.3)", "(-inf, 0)", "[1.5, inf)"
        k = ends.index(lo)
        assert ends[k + 1] == hi and lo <= x < hi and label[0] == ("(" if lo == -math.inf else "[")
    assert list(g.cat.categories) == [c for c in g.cat.categories if (g == c).any()]  # no empty group
    assert g.cat.ordered


def test_groups_without_bins_are_the_values_and_too_many_are_refused():
    g = group_labels(pd.Series([8, 3, 8, 1], name="observed"))
    assert list(g) == ["8", "3", "8", "1"] and list(g.cat.categories) == ["1", "3", "8"]
    with pytest.raises(ValueError, match="speed: 100 distinct values; group it into bins"):
        group_labels(pd.Series(np.linspace(0, 1, 100), name="speed"))


def test_the_difference_within_groups_is_each_groups_own():
    a = rows(people=30, windows=10, scenes=("s1", "s2"), seed=5)
    a["speed"] = np.where(a["agent_id"] % 2 == 0, 0.05, 1.2)  # standing and walking people
    b = a.assign(min_ade=a["min_ade"] + np.where(a["speed"] < 0.1, 0.3, -0.1))
    got = paired_by_group(pair_rows(a, b, "min_ade", ("a", "b"), keep=["speed"]), "min_ade", "speed",
                          ("a", "b"), edges=(0.0, 0.1, 1.0), resamples=200)
    assert list(got) == ["[0, 0.1)", "[1, inf)"]  # no one between 0.1 and 1 m/s
    for label, shift in (("[0, 0.1)", 0.3), ("[1, inf)", -0.1)):
        assert set(got[label]) == {"s1", "s2", "average"}
        for r in got[label].values():
            assert r["difference"] == pytest.approx(shift) and r["low"] == pytest.approx(shift)
        assert got[label]["s1"]["people"] == 15
    with pytest.raises(ValueError, match="a: no column 'speed' .*evaluate again"):
        pair_rows(a.drop(columns="speed"), b, "min_ade", ("a", "b"), keep=["speed"])


def test_hst_compare_by_speed_and_by_observed(tmp_path, capsys):
    from test_calibrate import recording

    rec = recording(seed=3, agents=6, frames=60)
    rec.tracks = rec.tracks[~((rec.tracks.agent_id == 0) & (rec.tracks.frame < 30))].reset_index(drop=True)
    rec.to_parquet(tmp_path / "log.parquet")  # agent 0 comes into view: windows with fewer observed steps
    for model, out in (("constant-velocity", "cv.csv"), ("constant-velocity-sampled", "cvs.csv")):
        assert main(["eval", "--model", model, "--files", str(tmp_path / "log.parquet"), "--score", "future",
                     "--per-agent", str(tmp_path / out)]) == 0
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.csv"), "--by", "speed", "--output-json",
                 str(tmp_path / "c.json"), "--plot", str(tmp_path / "p.png")]) == 0
    said = capsys.readouterr().out
    assert "by speed (m/s, between the last two observed positions)" in said and "p-by-speed.png" in said
    from PIL import Image

    for f in ("p.png", "p-by-speed.png"):
        with Image.open(tmp_path / f) as im:
            assert im.size[0] > 300 and im.size[1] > 80
    got = json.loads((tmp_path / "c.json").read_text())
    a = read_rows(tmp_path / "cv.csv")
    labels = group_labels(a["speed"], (0.0, 0.1, 0.3, 0.6, 1.0, 1.5))
    assert got["by"] == "speed" and list(got["groups"]) == [c for c in labels.cat.categories if (labels == c).any()]
    assert sum(g["table"]["rows"] for g in got["groups"].values()) == len(a)
    assert main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.csv"), "--by", "observed",
                 "--output-json", str(tmp_path / "o.json")]) == 0
    groups = json.loads((tmp_path / "o.json").read_text())["groups"]
    assert set(groups) == {f"{k}" for k in a["observed"].unique()} and "1" in groups  # --score future: from 1 step
    with pytest.raises(SystemExit, match=r"compare --plot: .*writes no '\.txt' images"):
        main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.csv"), "--plot", str(tmp_path / "p.txt")])
    with pytest.raises(SystemExit, match="--bins groups the --by column"):
        main(["compare", str(tmp_path / "cv.csv"), str(tmp_path / "cvs.csv"), "--bins", "0", "1"])


def test_several_models_each_against_the_first(tmp_path, capsys):
    """hst compare FULL A B: each later model against the first (an ablation table), one plot each."""
    full = rows(scenes=("s1", "s2"), seed=4)
    full.to_csv(tmp_path / "full.csv", index=False)
    for name, shift in (("no_fsa", 0.05), ("no interaction", -0.02)):
        full.assign(min_ade=full["min_ade"] + shift).to_csv(tmp_path / f"{name}.csv", index=False)
    assert main(["compare", str(tmp_path / "full.csv"), str(tmp_path / "no_fsa.csv"),
                 f"noint={tmp_path / 'no interaction.csv'}", "--output-json", str(tmp_path / "c.json"),
                 "--plot", str(tmp_path / "p.png")]) == 0
    said = capsys.readouterr().out
    assert "== no_fsa against full ==" in said and "== noint against full ==" in said
    got = json.loads((tmp_path / "c.json").read_text())
    assert got["first"]["name"] == "full" and [c["second"]["name"] for c in got["comparisons"]] == ["no_fsa", "noint"]
    for c, shift in zip(got["comparisons"], (0.05, -0.02), strict=True):
        assert c["scenes"]["average"]["difference"] == pytest.approx(shift)
    assert (tmp_path / "p-no_fsa.png").is_file() and (tmp_path / "p-noint.png").is_file()
    assert not (tmp_path / "p.png").exists()
    # two files: the JSON of one pair, as before
    assert main(["compare", str(tmp_path / "full.csv"), str(tmp_path / "no_fsa.csv"), "--output-json",
                 str(tmp_path / "two.json")]) == 0
    assert json.loads((tmp_path / "two.json").read_text())["second"]["name"] == "no_fsa"
