import json
import types

import numpy as np
import pandas as pd
import pytest
from test_calibrate import recording

from hstorch.cli import main
from hstorch.data.readers import read_recording
from hstorch.data.schema import Recording
from hstorch.models.hst.pretrained import pretrained_path


def test_demo_writes_plot_metrics_and_recording(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "constant-velocity-sampled" in out and "min_ade" in out
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((tmp_path / "demo_metrics.json").read_text())
    # best-of-20 can only help on this scene, and the shipped HST model does better still
    assert metrics["constant-velocity-sampled"]["min_ade"] < metrics["constant-velocity"]["min_ade"]
    assert metrics["hst (eth_ucy-zara1)"]["min_ade"] < metrics["constant-velocity-sampled"]["min_ade"]
    assert Recording.from_parquet(tmp_path / "demo_recording.parquet").num_rows > 100
    page = (tmp_path / "replay" / "replay.html").read_text()  # the scene as a robot would see it, every frame
    assert "replay.html" in out and page.startswith("<!doctype html>")
    summary = json.loads((tmp_path / "replay" / "summary.json").read_text())
    assert summary["model"] == "eth_ucy-zara1" and page.count('"t":') == summary["predictions"] > 50


def test_demo_of_a_crowd_model_runs_it_on_the_crowd_with_pose(tmp_path, capsys):
    """A shipped model of the synthetic crowd reads keypoints at 1/3 s steps: its demo is a minute of the
    crowd under the JRDB protocol, replayed with the people's keypoints through the Predictor."""
    assert main(["demo", "--out", str(tmp_path), "--pretrained", "crowd-pose"]) == 0
    out = capsys.readouterr().out
    assert "(7 observed -> 12 predicted steps, dt=0.333 s)" in out
    metrics = json.loads((tmp_path / "demo_metrics.json").read_text())
    assert metrics["hst (crowd-pose)"]["min_ade"] < metrics["constant-velocity-sampled"]["min_ade"]
    assert metrics["hst (crowd-pose)"]["num_agents_scored"] == metrics["constant-velocity"]["num_agents_scored"] > 50
    assert f"{metrics['constant-velocity']['num_agents_scored']} scored agent-windows" in out  # the 7 m rule's
    rec = Recording.from_parquet(tmp_path / "demo_recording.parquet")
    assert np.isfinite(rec.keypoints()).all((-1, -2)).any()  # the demo's people carry keypoints
    summary = json.loads((tmp_path / "replay" / "summary.json").read_text())
    assert summary["model"] == "crowd-pose" and summary["predictions"] > 50


def test_eval_json(eth_ucy_root, tmp_path, capsys):
    out = tmp_path / "cv.json"
    assert main(["eval", "--model", "constant-velocity", "--dataset", "eth_ucy", "--scene", "eth",
                 "--split", "test", "--data-root", str(eth_ucy_root), "--output-json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["num_agents_scored"] == 364 and r["k"] == 1
    assert r["min_ade"] == pytest.approx(1.075, abs=1e-3) and r["min_fde"] == pytest.approx(2.282, abs=1e-3)
    assert {"ml_ade", "nll", "min_ade@1.2s", "min_fde@4.8s"} <= set(r)
    assert "eth" in capsys.readouterr().out


def test_eval_all_scenes_sampled(eth_ucy_root, tmp_path, capsys):
    out = tmp_path / "all.json"
    assert main(["eval", "--model", "constant-velocity-sampled", "--scene", "all", "--split", "val",
                 "--data-root", str(eth_ucy_root), "--output-json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["scenes"]) == {"eth", "hotel", "univ", "zara1", "zara2"} and r["average"]["k"] == 20
    assert "average" in capsys.readouterr().out


def test_eval_pretrained(eth_ucy_root, tmp_path):
    out = tmp_path / "p.json"
    assert main(["eval", "--pretrained", "eth_ucy-zara1", "--split", "test",  # its own held-out scene
                 "--data-root", str(eth_ucy_root), "--output-json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["scene"] == "zara1" and r["num_agents_scored"] == 2356 and r["k"] == 20
    assert r["min_ade"] < 0.281  # CV-20 on this split
    with pytest.raises(SystemExit, match="pass --scene"):
        main(["eval", "--pretrained", "eth_ucy-zara1", "--scene", "all", "--data-root", str(eth_ucy_root)])


def test_eval_missing_root(tmp_path, capsys):
    with pytest.raises(SystemExit, match="hst data download"):
        main(["eval", "--data-root", str(tmp_path / "nope")])
    for split in ("train", "val", "test"):  # one scene's folder passed for the root
        (tmp_path / "zara1" / split).mkdir(parents=True)
    assert main(["eval", "--data-root", str(tmp_path / "zara1"), "--scene", "zara1"]) == 2
    assert f"looks like one scene's folder: pass the folder above it, --data-root {tmp_path}" in capsys.readouterr().err


def test_a_benchmark_file_scored_as_a_table_says_which_command_is_the_benchmark(eth_ucy_root, capsys):
    zara = str(eth_ucy_root / "zara1" / "test" / "crowds_zara01.txt")
    assert main(["eval", "--model", "constant-velocity", "--files", zara]) == 0
    assert f"benchmark's protocol (score=full): hst eval --dataset eth_ucy --scene zara1 --split test --data-root " \
           f"{eth_ucy_root}" in capsys.readouterr().err
    assert main(["eval", "--model", "constant-velocity", "--files", zara, "--score", "full"]) == 0  # the same rule
    assert "benchmark" not in capsys.readouterr().err


def test_convert_folder_and_file(eth_ucy_root, tmp_path, capsys):
    assert main(["data", "convert", str(eth_ucy_root / "eth" / "test"), "--out", str(tmp_path / "o")]) == 0
    rec = Recording.from_parquet(tmp_path / "o" / "biwi_eth.parquet")
    assert rec.dt == pytest.approx(0.4) and rec.num_rows == 5492
    csv = tmp_path / "t.csv"
    pd.DataFrame({"timestamp": [0.0, 0.5], "agent_id": [1, 1], "x": [0, 1], "y": [0, 0]}).to_csv(csv, index=False)
    assert main(["data", "convert", str(csv), "--out", str(tmp_path / "t.parquet")]) == 0
    assert "dt=0.5" in capsys.readouterr().out


def test_convert_never_overwrites_an_input_or_writes_one_output_twice(tmp_path, capsys):
    """An output folder inside the input folder is no input on the next run; a file written over itself,
    two inputs with one output (log.csv and log.txt) and a folder into one .parquet are refused before
    anything is written; an --out that is some other file is refused by name."""
    src = tmp_path / "logs"
    for sub in ("a", "b"):
        (src / sub).mkdir(parents=True)
        recording(1, agents=2, frames=25).to_parquet(src / sub / "log.parquet")
    out = src / "converted"
    for _ in range(2):
        assert main(["data", "convert", str(src), "--out", str(out)]) == 0
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.parquet")) == ["a/log.parquet", "b/log.parquet"]
    converted = [line.split(" -> ")[0] for line in capsys.readouterr().out.splitlines()]
    assert sorted(converted) == sorted(2 * [str(src / "a" / "log.parquet"), str(src / "b" / "log.parquet")])
    with pytest.raises(SystemExit, match="a/log.parquet would be written over itself"):
        main(["data", "convert", str(src / "a" / "log.parquet"), "--out", str(src / "a" / "log.parquet")])
    with pytest.raises(SystemExit, match="would be written over itself"):
        main(["data", "convert", str(src / "a"), "--out", str(src / "a")])
    pd.DataFrame({"timestamp": [0.0, 0.4], "agent_id": [1, 1], "x": [0, 1], "y": [0, 0]}).to_csv(
        src / "b" / "log.csv", index=False)
    before = (src / "b" / "log.parquet").read_bytes()
    with pytest.raises(SystemExit, match=r"log\.csv and .*log\.parquet would both be written to"):
        main(["data", "convert", str(src / "b"), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists() and (src / "b" / "log.parquet").read_bytes() == before
    with pytest.raises(SystemExit, match="is a folder; --out names the folder"):
        main(["data", "convert", str(src / "a"), "--out", str(tmp_path / "one.parquet")])
    with pytest.raises(SystemExit, match=r"--out .*log\.csv is a file"):
        main(["data", "convert", str(src / "a" / "log.parquet"), "--out", str(src / "b" / "log.csv")])
    # several inputs at once: files and folders into one folder, and the same refusals across them
    recording(2, agents=2, frames=25).to_parquet(tmp_path / "day2.parquet")
    capsys.readouterr()
    assert main(["data", "convert", str(tmp_path / "day2.parquet"), str(src / "a"), "--out", str(tmp_path / "m")]) == 0
    assert sorted(p.name for p in (tmp_path / "m").glob("*.parquet")) == ["day2.parquet", "log.parquet"]
    assert len(capsys.readouterr().out.splitlines()) == 2
    with pytest.raises(SystemExit, match=r"a/log\.parquet and .*b/log\.parquet would both be written to"):
        main(["data", "convert", str(src / "a"), str(src / "b" / "log.parquet"), "--out", str(tmp_path / "m2")])
    assert not (tmp_path / "m2").exists()
    with pytest.raises(SystemExit, match=r"one \.parquet file for 2 inputs"):
        main(["data", "convert", str(tmp_path / "day2.parquet"), str(src / "a"), "--out", str(tmp_path / "x.parquet")])
    with pytest.raises(SystemExit, match=r"nope: no such file or folder"):
        main(["data", "convert", str(tmp_path / "day2.parquet"), str(tmp_path / "nope"), "--out", str(tmp_path / "m3")])
    with pytest.raises(SystemExit, match="name the files or folders to convert"):
        main(["data", "convert", "--out", str(tmp_path / "m3")])


def test_pose_and_export_refuse_to_write_over_their_input(tmp_path):
    tracks = tmp_path / "tracks.csv"
    tracks.write_text("timestamp,agent_id,image,u0,v0,u1,v1\n0.0,1,f0.png,0,0,10,20\n")
    before = tracks.read_bytes()
    with pytest.raises(SystemExit, match=r"--out .*tracks\.csv is the input file itself"):
        main(["pose", "--images", str(tmp_path), "--tracks", str(tracks), "--out", str(tracks)])
    assert tracks.read_bytes() == before
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(pretrained_path("eth_ucy-zara1").read_bytes())
    with pytest.raises(SystemExit, match="is the input file itself"):
        main(["export", "--checkpoint", str(weights), "--out", str(weights)])
    assert weights.read_bytes() == pretrained_path("eth_ucy-zara1").read_bytes()


def test_synth_refuses_negative_counts_and_nothing_to_write(tmp_path, capsys):
    out = str(tmp_path / "crowd")
    with pytest.raises(SystemExit):  # argparse: "must be 0 or more" (it crashed in zip())
        main(["data", "synth", "--out", out, "--train", "-1"])
    assert "--train: must be 0 or more, got -1" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="all 0: nothing to write"):
        main(["data", "synth", "--out", out, "--train", "0", "--val", "0", "--test", "0"])


@pytest.mark.parametrize("args, said", [
    (["eval", "--model", "constant-velocity", "--files", "x.csv", "--dt", "-1"], "--dt: must be above zero"),
    (["eval", "--model", "constant-velocity", "--files", "x.csv", "--resample", "0"], "--resample: must be above zero"),
    (["eval", "--model", "constant-velocity", "--files", "x.csv", "--num-hist", "0"], "--num-hist: must be above zero"),
    (["replay", "--pretrained", "eth_ucy-zara1", "--recording", "x.csv", "--out", "o", "--gif-frames", "-1"],
     "--gif-frames: must be 0 or more"),
    (["train", "--files", "x.csv", "--out", "o", "--lr", "-0.1"], "--lr: must be above zero"),
])
def test_numbers_out_of_range_are_refused_by_the_flag_that_took_them(args, said, capsys):
    """(--dt -1 read as "time goes backwards"; --gif-frames -1 failed in numpy.)"""
    with pytest.raises(SystemExit):
        main(args)
    assert said in capsys.readouterr().err


def test_convert_reports_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("0 1 1 2\n10 1 x 2\n")
    assert main(["data", "convert", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "bad.txt, line 2, column 'x': non-numeric" in err


def test_convert_of_a_folder_converts_every_good_file_and_names_the_bad_ones(tmp_path, capsys):
    """One unreadable log among many: the others are converted, each error is printed, and the run fails
    naming the files left out."""
    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    for name in ("a.csv", "sub/c.csv"):
        (src / name).write_text("timestamp,agent_id,x,y\n0,1,0,0\n0.4,1,0.4,0\n0.8,2,1,1\n")
    (src / "b.csv").write_text("timestamp,agent_id,x,y\n0,1,0,0\n0.4,1,abc,0\n")
    with pytest.raises(SystemExit, match=r"converted 2 of 3 files; 1 could not be read .*b\.csv"):
        main(["data", "convert", str(src), "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert "b.csv, line 3, column 'x': non-numeric value 'abc'" in err
    assert "3 rows, 2 agents" in out
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*.parquet")) == [
        "a.parquet", "sub/c.parquet"]
    assert len(read_recording(tmp_path / "out" / "sub" / "c.parquet").tracks) == 3


def test_download_offline_names_url_and_data_root(tmp_path, capsys):
    code = main(["data", "download", "eth_ucy", "--to", str(tmp_path), "--base-url", "http://127.0.0.1:9/x"])
    assert code == 1
    err = capsys.readouterr().err
    assert "http://127.0.0.1:9/x/eth/" in err and "--data-root" in err
    assert not list(tmp_path.rglob("*.part"))


def test_download_from_a_mirror(eth_ucy_root, tmp_path):
    assert main(["data", "download", "eth_ucy", "--to", str(tmp_path),
                 "--base-url", eth_ucy_root.resolve().as_uri()]) == 0
    for f in eth_ucy_root.glob("*/*/*.txt"):
        assert (tmp_path / f.relative_to(eth_ucy_root)).read_bytes() == f.read_bytes()


def test_export_torchscript_from_pretrained(tmp_path, capsys):
    import torch

    out = tmp_path / "zara1.pt"
    assert main(["export", "--pretrained", "eth_ucy-zara1", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "torchscript" in said and "H = 8 steps of 0.4 s" in said
    extra = {"hstorch.json": ""}  # what the file records beside the graph: config, inputs, the model's step
    means, tril, logits = torch.jit.load(str(out), _extra_files=extra)(torch.randn(1, 3, 8, 2).cumsum(2))
    meta = json.loads(extra["hstorch.json"])
    assert float(meta["hstorch_dt"]) == 0.4 and meta["hstorch_inputs"] == "history"
    assert json.loads(meta["hstorch_config"])["num_modes"] == 20
    assert means.shape == (1, 3, 12, 20, 2) and logits.shape == (1, 20)
    with pytest.raises(SystemExit, match="exactly one"):
        main(["export", "--out", str(out)])
    # bf16 weights: float32 outputs within centimetres of the float32 export; not for ONNX
    out16 = tmp_path / "zara1-bf16.pt"
    assert main(["export", "--pretrained", "eth_ucy-zara1", "--out", str(out16), "--bf16"]) == 0
    x = torch.randn(1, 3, 8, 2).cumsum(2)
    ref, got = torch.jit.load(str(out))(x)[0], torch.jit.load(str(out16))(x)[0]
    assert got.dtype == torch.float32 and 0 < (got - ref).abs().max() < 0.1
    with pytest.raises(SystemExit, match="stays float32"):
        main(["export", "--pretrained", "eth_ucy-zara1", "--out", str(tmp_path / "m.onnx"), "--bf16"])


def _cv_val(root, tmp_path, scene: str, flag: str, values: tuple[str, ...]) -> dict[str, dict]:
    """Constant velocity on SCENE's validation split once per value of FLAG: {value: the --output-json}."""
    runs = {}
    for v in values:
        out = tmp_path / f"cv-{v}.json"
        assert main(["eval", "--model", "constant-velocity", "--scene", scene, "--split", "val",
                     flag, v, "--data-root", str(root), "--output-json", str(out)]) == 0
        runs[v] = json.loads(out.read_text())
    return runs


def test_eval_time_scale_stretches_the_split(eth_ucy_root, tmp_path):
    runs = _cv_val(eth_ucy_root, tmp_path, "hotel", "--time-scale", ("1", "1.667"))
    assert runs["1.667"]["time_scale"] == 1.667
    # fewer steps, so fewer scored agents, and 12 steps now span 1.67x the time: constant velocity errs more
    assert runs["1.667"]["num_agents_scored"] < runs["1"]["num_agents_scored"]
    assert runs["1.667"]["min_ade"] > 1.3 * runs["1"]["min_ade"]
    with pytest.raises(SystemExit, match="the test split is scored as released"):  # a protocol change at test time
        main(["eval", "--model", "constant-velocity", "--scene", "hotel", "--time-scale", "1.667",
              "--data-root", str(eth_ucy_root)])


def test_eval_score_short_scores_the_people_just_come_into_view(eth_ucy_root, tmp_path):
    """--score short on ETH/UCY: agents with a whole future and a history seen at 1..7 steps, none of the
    protocol's; constant velocity knows less of them (one observed step: no velocity), so it errs more."""
    runs = _cv_val(eth_ucy_root, tmp_path, "zara1", "--score", ("full", "short"))
    assert runs["full"]["score"] == "full" and runs["short"]["score"] == "short"
    assert runs["short"]["num_agents_scored"] == 1812 and runs["full"]["num_agents_scored"] > 1812
    assert runs["short"]["min_ade"] > runs["full"]["min_ade"]


def test_eval_reliability_plot_and_coverage(tmp_path, capsys):
    """--reliability-plot implies --coverage: the JSON holds coverage_5 .. coverage_95, rising with the
    region's mass, the table prints coverage_50 and coverage_90, and the plot is written; without either
    flag nothing of it appears."""
    rec = tmp_path / "walk.parquet"
    recording(3, agents=5, frames=50).to_parquet(rec)
    base = ["eval", "--model", "constant-velocity-sampled", "--dataset", "table", "--files", str(rec)]
    plot, js = tmp_path / "rel.png", tmp_path / "c.json"
    assert main([*base, "--reliability-plot", str(plot), "--output-json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "coverage_50" in out and "coverage_90" in out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads(js.read_text())
    cover = [res[f"coverage_{p}"] for p in range(5, 100, 5)]
    assert all(0 <= c <= 1 for c in cover) and cover == sorted(cover) and cover[-1] > cover[0]
    assert main([*base, "--output-json", str(tmp_path / "plain.json")]) == 0
    assert not any(k.startswith("coverage") for k in json.loads((tmp_path / "plain.json").read_text()))


def test_eval_scores_the_chance_of_a_collision_and_plots_it(tmp_path, capsys):
    """--collision-radius: a second table of the chance of a collision against what happened, its figures in
    the JSON (counts included; the bins' pairs add up to all of them); --collision-plot writes the
    reliability diagram, and is refused without a radius before anything is evaluated."""
    rec = tmp_path / "walk.parquet"
    recording(3, agents=6, frames=50).to_parquet(rec)
    base = ["eval", "--model", "constant-velocity-sampled", "--dataset", "table", "--files", str(rec)]
    plot, js = tmp_path / "collisions.png", tmp_path / "c.json"
    assert main([*base, "--collision-radius", "1.5", "--collision-plot", str(plot), "--output-json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "chance of a collision within 1.5 m" in out and "collision_anyone_skill" in out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads(js.read_text())
    assert res["collision_radius"] == 1.5 and res["collision_pairs"] > 0 and res["collision_robot_steps"] > 0
    assert sum(res[f"collision_bin{i}_n"] for i in range(6)) == res["collision_pairs"]
    assert 0 <= res["collision_predicted"] <= 1 and 0 < res["collision_observed"] < 1
    assert res["collision_skill"] <= 1
    assert "pairs of strangers only" in out and "for the companions" in out
    assert res["collision_strangers_pairs"] + res["collision_companions_pairs"] == res["collision_pairs"]
    assert res["collision_strangers_pairs"] > 0
    assert sum(res[f"collision_strangers_bin{i}_n"] for i in range(6)) == res["collision_strangers_pairs"]
    with pytest.raises(SystemExit, match="--collision-radius"):
        main([*base, "--collision-plot", str(tmp_path / "no.png")])


def test_eval_k_above_the_models_modes_says_it_scores_all_of_them(tmp_path, capsys):
    """`--k 50` on a 20-mode model is best-of-20: said on stderr, and the JSON's k is 20; a k within the
    modes says nothing."""
    rec = tmp_path / "walk.parquet"
    recording(3, agents=5, frames=50).to_parquet(rec)
    base = ["eval", "--model", "constant-velocity-sampled", "--num-modes", "4", "--files", str(rec)]
    assert main([*base, "--k", "9", "--output-json", str(tmp_path / "k9.json")]) == 0
    err = capsys.readouterr().err
    assert "--k 9 is more than the model's 4 modes" in err
    assert json.loads((tmp_path / "k9.json").read_text())["k"] == 4
    assert main([*base, "--k", "3", "--output-json", str(tmp_path / "k3.json")]) == 0
    assert "more than the model's" not in capsys.readouterr().err
    assert json.loads((tmp_path / "k3.json").read_text())["k"] == 3


def test_eval_on_recordings_too_short_names_them(tmp_path, capsys):
    rec = tmp_path / "short.parquet"
    recording(0, agents=3, frames=12).to_parquet(rec)  # 12 frames: no window of 8 + 12 steps
    with pytest.raises(SystemExit, match=r"no window of 20 steps .*short\.parquet"):
        main(["eval", "--model", "constant-velocity", "--dataset", "table", "--files", str(rec)])


def test_eval_puts_a_table_on_the_models_own_grid(tmp_path, capsys):
    """A 0.4 s model on a 10 Hz log: the windows are cut on 0.4 s steps (as on the log resampled by hand),
    never on the log's own 0.1 s steps; --resample may not ask for another step than the model's."""
    from hstorch.data.resample import to_grid

    fine = recording(2, agents=4, frames=100)
    fine = Recording(fine.tracks.assign(timestamp=fine.tracks.timestamp / 4), dt=0.1, name="fast")
    fine.to_parquet(tmp_path / "fast.parquet")
    to_grid(fine, 0.4).to_parquet(tmp_path / "slow.parquet")
    runs = {}
    for name in ("fast", "slow"):
        js = tmp_path / f"{name}.json"
        assert main(["eval", "--pretrained", "eth_ucy-zara1", "--dataset", "table", "--files",
                     str(tmp_path / f"{name}.parquet"), "--output-json", str(js)]) == 0
        assert "dt=0.4 s" in capsys.readouterr().out
        runs[name] = json.loads(js.read_text())
        assert runs[name].pop("paths") == [str(tmp_path / f"{name}.parquet")]
    assert runs["fast"] == runs["slow"]
    with pytest.raises(SystemExit, match="predicts steps of 0.4 s"):
        main(["eval", "--pretrained", "eth_ucy-zara1", "--dataset", "table", "--files",
              str(tmp_path / "fast.parquet"), "--resample", "0.1"])


def test_convert_puts_a_log_with_no_grid_on_one(tmp_path, capsys):
    from test_resample import jittered_log

    jittered_log(3, 40, 0.1, 0.01, seed=2).drop(columns="frame").to_csv(tmp_path / "log.csv", index=False)
    assert main(["data", "convert", str(tmp_path / "log.csv"), "--out", str(tmp_path / "a.parquet")]) == 0
    assert "dt=0.1 s (resampled from 0.1 s)" in capsys.readouterr().out
    assert Recording.from_parquet(tmp_path / "a.parquet").on_grid()
    assert main(["data", "convert", str(tmp_path / "log.csv"), "--out", str(tmp_path / "b.parquet"),
                 "--resample", "0.4"]) == 0
    b = Recording.from_parquet(tmp_path / "b.parquet")
    assert b.dt == 0.4 and b.on_grid() and 3 <= b.num_rows <= 3 * 11
    capsys.readouterr()  # a file already on the grid asked for is written as it is
    assert main(["data", "convert", str(tmp_path / "b.parquet"), "--out", str(tmp_path / "c.parquet"),
                 "--resample", "0.4"]) == 0
    assert "resampled" not in capsys.readouterr().out
    pd.testing.assert_frame_equal(Recording.from_parquet(tmp_path / "c.parquet").tracks, b.tracks)


def test_data_info_describes_a_recording(tmp_path, capsys):
    from test_resample import jittered_log

    jittered_log(3, 40, 0.1, 0.01, seed=2).drop(columns="frame").to_csv(tmp_path / "log.csv", index=False)
    assert main(["data", "info", str(tmp_path / "log.csv")]) == 0
    out = capsys.readouterr().out
    assert "120 rows, 3 agents" in out and "dt 0.1 s" in out and "not on a common grid" in out
    assert "rows per agent: median 40, max 40" in out
    with pytest.raises(SystemExit, match="nope.csv: no such file"):
        main(["data", "info", str(tmp_path / "nope.csv")])
    (tmp_path / "more").mkdir()
    (tmp_path / "log.csv").rename(tmp_path / "more" / "log.csv")
    assert main(["data", "info", str(tmp_path)]) == 0  # a folder: the recordings under it
    assert "log.csv: 120 rows" in capsys.readouterr().out


def test_output_piped_into_head_ends_quietly(tmp_path, monkeypatch, capsys):
    """`hst data info ... | head -1`: the pipe closed under a command is no error (exit code 0, nothing on
    stderr), and the exit's flush goes nowhere."""
    import io
    import sys

    from test_resample import jittered_log

    from hstorch.cli import data as cli_data

    jittered_log(2, 10, 0.1, 0.01, seed=0).drop(columns="frame").to_csv(tmp_path / "log.csv", index=False)

    def closed(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(cli_data, "_print_recording", closed)
    monkeypatch.setattr(sys, "stdout", io.StringIO())  # put back after the test, whatever main() sets
    assert main(["data", "info", str(tmp_path / "log.csv")]) == 0
    assert sys.stdout.name == "/dev/null" and capsys.readouterr().err == ""
    sys.stdout.close()


def test_hst_pose_names_an_unreadable_image_and_a_box_turned_round(tmp_path, capsys):
    """Checked before any pose is run (so without the pose extra too): the file, line and column."""
    from PIL import Image

    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(tmp_path / "ok.png")
    (tmp_path / "broken.png").write_bytes(b"not an image")
    base = {"timestamp": [0.0, 0.4], "frame": [0, 1], "agent_id": [1, 1], "x": [0.0, 0.4], "y": [0.0, 0.0]}
    pd.DataFrame({**base, "image": ["ok.png", "broken.png"]}).to_csv(tmp_path / "a.csv", index=False)
    pd.DataFrame({**base, "image": ["ok.png", "ok.png"], "box_u0": [0, 0], "box_v0": [0, 20], "box_u1": [30, 30],
                  "box_v1": [30, 10]}).to_csv(tmp_path / "b.csv", index=False)
    for table, where, what in (("a.csv", "line 3, column 'image'", "broken.png"),
                               ("b.csv", "line 3, column 'box_v1'", "must be greater than box_v0")):
        assert main(["pose", "--images", str(tmp_path), "--tracks", str(tmp_path / table),
                     "--out", str(tmp_path / "o.parquet")]) == 2
        err = capsys.readouterr().err
        assert f"{table}, {where}" in err and what in err
    assert not (tmp_path / "o.parquet").exists()


def test_hst_pose_stopped_part_way_goes_on_where_it_stopped(tmp_path, monkeypatch, capsys):
    """Ctrl-C during `hst pose` keeps the crops estimated so far (OUT.partial.npz); the same command then
    estimates only the others, and its output is the uninterrupted run's; the file goes once the output is
    written. Another table (other crops) does not take it over. (A stand-in estimator: no pose extra needed.)"""
    from PIL import Image

    import hstorch.pose.tracks as tracks

    calls = []

    class Fake:  # keypoints that tell each crop's image apart
        def __init__(self, min_confidence):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def estimate(self, crops, boxes=None, intrinsics=None, camera_to_world=None):
            calls.append(len(crops))
            if stop_after and sum(calls) > stop_after:
                raise KeyboardInterrupt
            kp = np.stack([np.full((33, 3), float(c.mean()), np.float32) for c in crops])
            kp[:, :, 2] += np.arange(33, dtype=np.float32)  # a skeleton with some depth, for the head yaw
            return types.SimpleNamespace(keypoints=kp)

    monkeypatch.setattr(tracks, "PoseEstimator", Fake)
    monkeypatch.setattr(tracks, "CHUNK", 2)
    for k in range(6):
        Image.fromarray(np.full((32, 32, 3), 10 * k, np.uint8)).save(tmp_path / f"f{k}.png")
    table = pd.DataFrame({"timestamp": 0.4 * np.arange(6), "agent_id": 1, "x": 0.1 * np.arange(6), "y": 0.0,
                          "image": [f"f{k}.png" for k in range(6)]})
    table.to_csv(tmp_path / "t.csv", index=False)
    args = ["pose", "--images", str(tmp_path), "--tracks", str(tmp_path / "t.csv")]
    stop_after = 0
    assert main([*args, "--out", str(tmp_path / "whole.parquet")]) == 0
    whole = Recording.from_parquet(tmp_path / "whole.parquet").tracks
    calls.clear()
    stop_after = 4  # the third chunk is interrupted
    out, partial = tmp_path / "new" / "o.parquet", tmp_path / "new" / "o.parquet.partial.npz"  # a folder to make
    assert main([*args, "--out", str(out)]) == 130
    assert partial.is_file() and not out.exists() and "goes on from there" in capsys.readouterr().err
    calls.clear()
    stop_after = 0
    assert main([*args, "--out", str(out)]) == 0
    assert calls == [2] and "resuming: 4 of 6 crops" in capsys.readouterr().out
    pd.testing.assert_frame_equal(Recording.from_parquet(out).tracks, whole)
    assert not partial.exists()
    # a resume file of other crops is not taken over
    stop_after = 4
    assert main([*args, "--out", str(out)]) == 130
    table.assign(image=table.image[::-1].tolist()).to_csv(tmp_path / "t.csv", index=False)
    calls.clear()
    stop_after = 0
    assert main([*args, "--out", str(out)]) == 0
    assert sum(calls) == 6


def test_box_margin_widens_the_crop_within_the_image():
    from hstorch.pose.tracks import _crop, add_keypoints

    img = np.arange(100 * 200 * 3, dtype=np.uint8).reshape(100, 200, 3)
    crop, box = _crop(img, np.array([50.0, 20.0, 90.0, 80.0]), 0.25)  # 40 x 60 px, 10 and 15 px more a side
    assert box.tolist() == [40, 5, 100, 95] and np.array_equal(crop, img[5:95, 40:100])
    crop, box = _crop(img, np.array([10.0, 10.0, 50.0, 90.0]), 0.5)  # past the top, left and bottom: clipped
    assert box.tolist() == [0, 0, 70, 100] and crop.shape == (100, 70, 3)
    assert _crop(img, np.array([50.0, 20.0, 90.0, 80.0]))[1].tolist() == [50, 20, 90, 80]  # no margin
    with pytest.raises(ValueError, match="box_margin"):
        add_keypoints("t.csv", ".", box_margin=-0.1)


def test_study_history_on_your_own_table_matches_hst_eval(tmp_path, capsys):
    """`hst study history --dataset table`: its "all" row is `hst eval --dataset table` on the same files,
    both on the model's own step (a 0.2 s log is resampled to the model's 0.4 s)."""
    import torch

    from hstorch.data.resample import to_grid
    from hstorch.models.hst import HumanSceneTransformer
    from hstorch.models.hst.config import PRESETS
    from hstorch.train.checkpoint import save_model_file

    torch.manual_seed(0)
    model = HumanSceneTransformer(PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0)).eval()
    save_model_file(model, tmp_path / "m.safetensors", extra={"dt": 0.4})
    fine = to_grid(recording(seed=3, agents=5, frames=40), 0.2)  # the same walkers, stamped every 0.2 s
    fine.to_parquet(tmp_path / "log.parquet")
    model_arg = str(tmp_path / "m.safetensors")
    assert main(["eval", "--dataset", "table", "--files", str(tmp_path / "log.parquet"), "--checkpoint", model_arg,
                 "--output-json", str(tmp_path / "e.json")]) == 0
    assert main(["study", "history", "--dataset", "table", "--files", str(tmp_path / "log.parquet"),
                 "--model", f"hst={model_arg}", "--model", "cv=constant-velocity", "--out", str(tmp_path / "s")]) == 0
    ev = json.loads((tmp_path / "e.json").read_text())
    st = json.loads((tmp_path / "s" / "history.json").read_text())
    hst_all = st["results"]["hst"]["all"]
    for key in ("min_ade", "min_fde", "nll", "num_agents_scored"):
        assert hst_all[key] == pytest.approx(ev[key], rel=1e-6), key
    per_k = st["results"]["hst"]
    assert sorted(k for k in per_k if k != "all") == [str(k) for k in range(1, 9)]
    assert (tmp_path / "s" / "history.png").is_file()
    capsys.readouterr()
    # a baseline's window is --num-hist / --num-future, on the file's own step
    assert main(["study", "history", "--dataset", "table", "--files", str(tmp_path / "log.parquet"), "--model",
                 "constant-velocity", "--num-hist", "3", "--num-future", "5", "--out", str(tmp_path / "b")]) == 0
    st = json.loads((tmp_path / "b" / "history.json").read_text())
    per_k = st["results"]["constant-velocity"]
    assert sorted(k for k in per_k if k != "all") == ["1", "2", "3"]
    with pytest.raises(SystemExit, match="predicts steps of 0.4 s"):
        main(["study", "history", "--dataset", "table", "--files", str(tmp_path / "log.parquet"), "--model",
              model_arg, "--resample", "0.2", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="pass --files"):
        main(["study", "modes", "--dataset", "table", "--model", model_arg, "--out", str(tmp_path / "m.png")])


def test_study_model_specs_are_resolved_or_refused_with_a_suggestion(tmp_path, monkeypatch):
    from hstorch.eval.studies import model_dt, resolve_spec

    monkeypatch.chdir(tmp_path)
    assert resolve_spec("constant-velocity") == ("baseline", "constant-velocity")
    assert model_dt("constant-velocity") is None
    assert resolve_spec("pretrained:eth_ucy-zara1") == resolve_spec("eth_ucy-zara1") == ("pretrained", "eth_ucy-zara1")
    assert model_dt("eth_ucy-zara1") == pytest.approx(0.4)
    (tmp_path / "eth_ucy-zara1").mkdir()  # a run folder of that name here: which one is meant must be said
    with pytest.raises(FileNotFoundError, match="say which: pretrained:eth_ucy-zara1 or ./eth_ucy-zara1"):
        resolve_spec("eth_ucy-zara1")
    assert resolve_spec("./eth_ucy-zara1") == ("path", "./eth_ucy-zara1")
    for typo, meant in (("constant_velocity", "'constant-velocity'"), ("eth_ucy_hotel", "'pretrained:eth_ucy-hotel'")):
        with pytest.raises(FileNotFoundError, match=f"did you mean {meant}"):
            resolve_spec(typo)
    with pytest.raises(FileNotFoundError, match="no such run folder") as e:
        resolve_spec("runs/nothing")
    assert "did you mean" not in str(e.value)


def test_a_model_is_not_scored_on_a_scene_it_trained_on(eth_ucy_root, tmp_path):
    """Leave-one-out: a zara1 model trained on the other scenes' recordings; eval, calibrate and study
    refuse it on them (eth's test file holds what zara1/train took from it)."""
    root = ["--data-root", str(eth_ucy_root)]
    for argv in (["eval", "--pretrained", "eth_ucy-zara1", "--scene", "eth", *root],
                 ["calibrate", "--pretrained", "eth_ucy-zara1", "--scene", "hotel", *root],
                 ["study", "history", "--dataset", "eth_ucy", "--scene", "univ", "--model", "hst=eth_ucy-zara1",
                  "--model", "cv=constant-velocity", "--out", str(tmp_path), *root]):
        with pytest.raises(SystemExit, match="trained with zara1 held out") as e:
            main(argv)
        assert "--pretrained eth_ucy-" in str(e.value)
    # without --scene: the models' own
    assert main(["study", "history", "--dataset", "eth_ucy", "--split", "val", "--model", "hst=eth_ucy-zara1",
                 "--every", "500", "--out", str(tmp_path / "own"), *root]) == 0
    assert json.loads((tmp_path / "own" / "history.json").read_text())["scene"] == "zara1"


def test_a_checkpoint_knows_its_held_out_scene_even_as_a_file_alone(tmp_path):
    import shutil

    import torch

    from hstorch.models.hst import HumanSceneTransformer
    from hstorch.models.hst.config import PRESETS
    from hstorch.train.checkpoint import held_out_scene, save_checkpoint

    torch.manual_seed(0)
    model = HumanSceneTransformer(PRESETS["eth_ucy"].replace(hidden=16, ff=16, num_modes=2))
    save_checkpoint(tmp_path / "run" / "checkpoints" / "best", model, {"dataset": "eth_ucy", "scene": "hotel",
                                                                       "dt": 0.4, "step": 3})
    save_checkpoint(tmp_path / "mine" / "checkpoints" / "best", model, {"dataset": "table", "scene": None, "dt": 0.4})
    shutil.copy(tmp_path / "run" / "checkpoints" / "best" / "model.safetensors", tmp_path / "alone.safetensors")
    assert held_out_scene(tmp_path / "run") == held_out_scene(tmp_path / "alone.safetensors") == "hotel"
    assert held_out_scene(tmp_path / "mine") is None and held_out_scene("eth_ucy-univ") == "univ"


def test_study_history_on_an_eth_ucy_split(eth_ucy_root, tmp_path):
    assert main(["study", "history", "--dataset", "eth_ucy", "--scene", "hotel", "--split", "val", "--data-root",
                 str(eth_ucy_root), "--model", "cv=constant-velocity", "--every", "50", "--out", str(tmp_path)]) == 0
    st = json.loads((tmp_path / "history.json").read_text())
    assert st["scene"] == "hotel" and st["dataset"] == "eth_ucy" and st["split"] == "val"
    assert set(st["results"]["cv"]) == {"all", *map(str, range(1, 9))}
    with pytest.raises(SystemExit, match="pass --scene"):
        main(["study", "history", "--dataset", "eth_ucy", "--data-root", str(eth_ucy_root), "--model",
              "constant-velocity", "--out", str(tmp_path)])


def test_eval_of_several_tables_gives_a_row_per_recording_and_all_pooled(tmp_path, capsys):
    """Each recording's row is `hst eval` of that file alone; the pooled row is one evaluation of every
    window (agents weighted alike, not files)."""
    files = []
    for seed, frames in ((1, 40), (2, 60), (3, 10)):  # the third too short for a window of 20 steps
        files.append(tmp_path / f"log{seed}.parquet")
        recording(seed=seed, agents=3 + seed, frames=frames).to_parquet(files[-1])
    model = ["--model", "constant-velocity"]
    assert main(["eval", "--dataset", "table", "--files", *map(str, files), *model,
                 "--output-json", str(tmp_path / "all.json")]) == 0
    out = capsys.readouterr().out
    assert "no window to score in 1 of the 3 recordings: log3" in out and "all (pooled)" in out
    got = json.loads((tmp_path / "all.json").read_text())
    assert sorted(got["files"]) == ["log1", "log2"]
    assert got["paths"] == list(map(str, files)) and "split" not in got and "scene" not in got  # a table has none
    for f, name in zip(files[:2], ("log1", "log2"), strict=True):
        assert main(["eval", "--dataset", "table", "--files", str(f), *model,
                     "--output-json", str(tmp_path / "1.json")]) == 0
        one = json.loads((tmp_path / "1.json").read_text())
        for key in ("min_ade", "min_fde", "nll", "num_agents_scored", "num_windows"):
            assert got["files"][name][key] == pytest.approx(one[key], rel=1e-9), key
    n = [got["files"][c]["num_agents_scored"] for c in ("log1", "log2")]
    assert got["num_agents_scored"] == sum(n)
    assert got["min_ade"] == pytest.approx(sum(got["files"][c]["min_ade"] * w for c, w in
                                               zip(("log1", "log2"), n, strict=True)) / sum(n), rel=1e-9)


def test_eval_says_how_many_agents_the_fdes_count_when_tracks_end_early(tmp_path, capsys):
    """score=future scores an agent whose track ends inside the future; it has an ADE and no FDE. The
    table and JSON say how many scored agents are seen at the last step (counted here from the windows),
    and a protocol where every scored agent is seen to the end shows no such column."""
    from hstorch.data.dataset import WindowDataset, collate_scenes
    from hstorch.data.windows import WindowSpec

    rec = recording(seed=4, agents=4, frames=40)
    t = rec.tracks
    t = t[~((t.agent_id == 0) & (t.frame > 25)) & ~((t.agent_id == 1) & (t.frame > 30))]  # two end early
    Recording(t.reset_index(drop=True), dt=0.4, name="ends").to_parquet(tmp_path / "ends.parquet")
    ds = WindowDataset([read_recording(tmp_path / "ends.parquet")], WindowSpec(8, 12, stride=1, score="future"))
    batch = collate_scenes([ds.scene(i) for i in range(len(ds))])
    scored, at_end = int(batch.score_mask.sum()), int(batch.future_mask()[..., -1].sum())
    assert 0 < at_end < scored
    js = tmp_path / "ends.json"
    assert main(["eval", "--model", "constant-velocity", "--dataset", "table", "--files",
                 str(tmp_path / "ends.parquet"), "--output-json", str(js)]) == 0
    out = capsys.readouterr().out
    got = json.loads(js.read_text())
    assert (got["num_agents_scored"], got["num_agents_final"]) == (scored, at_end)
    head, row = (line.split() for line in out.splitlines()[1:3])
    assert head[:3] == ["agents", "at", "end"] and row[1:3] == [str(scored), str(at_end)]
    assert "the only ones min_fde and ml_fde count" in out
    assert main(["eval", "--model", "constant-velocity", "--dataset", "table", "--files",
                 str(tmp_path / "ends.parquet"), "--score", "full", "--output-json", str(js)]) == 0
    out = capsys.readouterr().out
    got = json.loads(js.read_text())
    assert got["num_agents_final"] == got["num_agents_scored"] and "at end" not in out


def test_train_on_recordings_too_short_names_them_before_making_the_run(tmp_path, capsys):
    """Training files with no window are refused by name before the run's folder is made; validation
    files with none are named in the note that the last checkpoint will be the model."""
    short, log = tmp_path / "short.parquet", tmp_path / "log.parquet"
    recording(1, agents=3, frames=12).to_parquet(short)  # no window of 8 + 12 steps
    recording(2, agents=5, frames=60).to_parquet(log)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"preset": "eth_ucy", "hidden": 16, "ff": 16, "num_modes": 2, "attention_dropout": 0.0,
                               "train": {"batch_size": 4, "warmup_steps": 0}}))
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match=r"0 training windows of 20 steps in .*short\.parquet, fewer than one batch"):
        main(["train", "--config", str(cfg), "--train-files", str(short), "--out", str(run), "--max-steps", "1"])
    assert not run.exists()
    assert main(["train", "--config", str(cfg), "--train-files", str(log), "--val-files", str(short),
                 "--out", str(run), "--max-steps", "1"]) == 0
    assert f"no validation windows (20 steps) in {short}: the model will be the last" in capsys.readouterr().out


def test_naming_recordings_means_a_table_without_dataset_table(tmp_path, capsys):
    """--files / --train-files with no --dataset: the recordings named, not the eth_ucy default's
    'needs --data-root'."""
    log, val = tmp_path / "log.parquet", tmp_path / "val.parquet"
    recording(1, agents=5, frames=60).to_parquet(log)
    recording(2, agents=5, frames=60).to_parquet(val)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"preset": "eth_ucy", "hidden": 16, "ff": 16, "num_modes": 2, "attention_dropout": 0.0,
                               "anchor": "velocity", "train": {"batch_size": 4, "warmup_steps": 0}}))
    run = str(tmp_path / "run")
    assert main(["train", "--config", str(cfg), "--train-files", str(log), "--val-files", str(val), "--out", run,
                 "--max-steps", "1"]) == 0
    assert json.loads((tmp_path / "run" / "run.json").read_text())["dataset"] == "table"
    assert main(["eval", "--checkpoint", run, "--files", str(val), "--output-json", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["dataset"] == "table"
    assert main(["calibrate", "--checkpoint", run, "--files", str(val), "--grid", "1", "--cov-grid", "1"]) == 0
    assert main(["study", "history", "--files", str(val), "--model", "cv=constant-velocity", "--num-hist", "3",
                 "--num-future", "5", "--out", str(tmp_path / "s")]) == 0
    assert json.loads((tmp_path / "s" / "history.json").read_text())["dataset"] == "table"
    capsys.readouterr()
    with pytest.raises(SystemExit, match="five models, one per held-out ETH/UCY scene"):  # not eth's alone
        main(["eval", "--pretrained", "eth_ucy", "--files", str(val)])


def test_untrained_hst_and_non_positive_counts_are_refused(tmp_path, capsys):
    recording(seed=1).to_parquet(tmp_path / "log.parquet")
    with pytest.raises(SystemExit, match="untrained network"):
        main(["eval", "--dataset", "table", "--files", str(tmp_path / "log.parquet"), "--model", "hst"])
    for argv in (["eval", "--batch-size", "0"], ["data", "synth", "--out", str(tmp_path), "--minutes", "0"],
                 ["study", "history", "--model", "constant-velocity", "--out", str(tmp_path), "--every", "-2"],
                 ["study", "modes", "--model", "constant-velocity", "--out", str(tmp_path), "--observed", "0"]):
        with pytest.raises(SystemExit):
            main(argv)
        assert "must be above zero" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--observed 9: the windows observe 8 steps"):  # more than there are
        main(["study", "modes", "--files", str(tmp_path / "log.parquet"), "--model", "hst=eth_ucy-zara1",
              "--observed", "9", "--out", str(tmp_path / "m.png")])
    assert main(["demo", "--out", str(tmp_path / "log.parquet" / "x")]) == 2  # a file where a folder should be
    assert "hst demo: error:" in capsys.readouterr().err


def test_hst_pose_reads_its_table_as_every_reader_does(tmp_path):
    """Aliases, header case and ';' separators as in `hst data convert`, checked before any pose is run;
    rows without an image keep what they had."""
    (tmp_path / "t.csv").write_text("Time;Track_ID;X;Y;image\n0;7;1,5;0;\n0,4;7;1,9;0;\n0,8;7;2,3;0,25;\n")
    assert main(["pose", "--images", str(tmp_path), "--tracks", str(tmp_path / "t.csv"),
                 "--out", str(tmp_path / "o.parquet")]) == 0
    rec = Recording.from_parquet(tmp_path / "o.parquet")
    np.testing.assert_allclose(rec.tracks[["timestamp", "x", "y"]].to_numpy(), [[0, 1.5, 0], [0.4, 1.9, 0],
                                                                              [0.8, 2.3, 0.25]])
    assert rec.dt == pytest.approx(0.4) and (rec.tracks.agent_id == 7).all() and np.isnan(rec.keypoints()).all()
    (tmp_path / "ms.csv").write_text("timestamp,agent_id,x,y,image\n0,7,1.5,0,\n400,7,1.9,0,\n")
    assert main(["pose", "--images", str(tmp_path), "--tracks", str(tmp_path / "ms.csv"),
                 "--out", str(tmp_path / "o.parquet")]) == 2  # milliseconds: refused with the fix


def test_version_names_the_package_torch_and_python(capsys):
    import platform

    import torch

    import hstorch

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert hstorch.__version__ != "unknown" and f"hst (hstorch) {hstorch.__version__}" in out
    assert f"torch {torch.__version__}" in out and platform.python_version() in out


def test_models_lists_the_registry_and_every_shipped_model(capsys):
    from hstorch.models.hst.pretrained import list_pretrained, pretrained_info

    assert main(["models"]) == 0
    out = capsys.readouterr().out
    assert "constant-velocity, constant-velocity-sampled, hst" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith(("  eth_ucy-", "  crowd-"))}
    assert sorted(rows) == list_pretrained()
    for name, row in rows.items():
        info = pretrained_info(name)
        want = ([info["dataset"], info["scene"], "0.4", "8->12", "20"] if info["dataset"] == "eth_ucy" else
                [info["dataset"], "-", "0.333", "7->12", "6"])  # the synthetic crowd: no held-out scene
        assert row[1:6] == want
        cal = info["calibration"]  # the shipped weights on the whole validation split
        assert row[8] == f"{cal['min_ade']['chosen']:.3f}/{cal['min_fde']['chosen']:.3f}"


def test_a_model_of_another_step_is_refused_on_a_benchmark(eth_ucy_root, tmp_path):
    """A 1/3 s model on ETH/UCY's 0.4 s windows would be scored on other seconds than it learnt."""
    import torch

    from hstorch.models.hst import PRESETS, HumanSceneTransformer
    from hstorch.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    model = HumanSceneTransformer(PRESETS["eth_ucy"].replace(hidden=16, ff=16, num_modes=2))
    save_checkpoint(tmp_path / "third", model, {"dt": 1 / 3})
    save_checkpoint(tmp_path / "fourth", model, {"dt": 0.4})
    root = ["--data-root", str(eth_ucy_root), "--scene", "zara1"]
    for cmd in (["eval", "--checkpoint"], ["calibrate", "--checkpoint"]):
        with pytest.raises(SystemExit, match=r"predicts steps of 0.333333 s, and eth_ucy/zara1/\w+ has steps of 0.4 s"):
            main([*cmd, str(tmp_path / "third"), *root])
    with pytest.raises(SystemExit, match="a predicts steps of 0.333333 s"):
        main(["study", "history", "--dataset", "eth_ucy", *root, "--model", f"a={tmp_path / 'third'}",
              "--out", str(tmp_path / "s")])
    assert main(["eval", "--checkpoint", str(tmp_path / "fourth"), *root, "--k", "2"]) == 0  # its own step


def test_convert_split_jumps_cuts_a_track_at_an_id_switch(tmp_path, capsys, caplog):
    t = np.arange(12) * 0.4
    pd.DataFrame({"timestamp": np.r_[t, t], "agent_id": np.r_[[3] * 12, [4] * 12],
                  "x": np.r_[np.where(t > 2.0, t + 25.0, t), -t], "y": 0.0}).sort_values(
        "timestamp", kind="stable").to_csv(tmp_path / "log.csv", index=False)
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        assert main(["data", "convert", str(tmp_path / "log.csv"), "--out", str(tmp_path / "a.parquet")]) == 0
    assert "1 jump(s) faster than anyone walks" in caplog.text
    assert Recording.from_parquet(tmp_path / "a.parquet").tracks["agent_id"].nunique() == 2
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        assert main(["data", "convert", str(tmp_path / "log.csv"), "--out", str(tmp_path / "b.parquet"),
                     "--split-jumps"]) == 0
    assert "faster than anyone walks" not in caplog.text  # cut, and said so below
    assert "cut 1 jump (a track's rows from its k-th jump on: id <id>~k)" in capsys.readouterr().out
    b = Recording.from_parquet(tmp_path / "b.parquet").tracks
    assert sorted(b["agent_id"].unique()) == ["3", "3~1", "4"]
    assert (b.loc[b.agent_id == "3~1", "timestamp"] > 2.0).all()
    assert (b.loc[b.agent_id == "3", "timestamp"] <= 2.0).all()


def test_split_jumps_on_the_commands_that_read_tables(tmp_path, capsys, caplog):
    """hst eval / train --split-jumps cut an id switch as hst data convert --split-jumps does: the jump is no
    longer scored as a walk at 60 m/s, and a resumed run keeps the flag."""
    t = np.arange(40) * 0.4
    pd.DataFrame({"timestamp": np.r_[t, t], "agent_id": np.r_[[3] * 40, [4] * 40],
                  "x": np.r_[np.where(t > 8.0, t + 25.0, t), -t], "y": 0.0}).sort_values(
        "timestamp", kind="stable").to_csv(tmp_path / "log.csv", index=False)
    base = ["eval", "--model", "constant-velocity", "--files", str(tmp_path / "log.csv")]
    assert main([*base, "--output-json", str(tmp_path / "raw.json")]) == 0
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        assert main([*base, "--split-jumps", "--output-json", str(tmp_path / "cut.json")]) == 0
    assert "log.csv: cut 1 jump(s)" in caplog.text and "faster than anyone walks" not in caplog.text
    raw, cut = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("raw", "cut"))
    assert raw["min_ade"] > 1.0 and cut["min_ade"] < 0.1  # straight walks once cut (a new track starts unknown)
    run = tmp_path / "run"
    assert main(["train", "--config", "eth_ucy", "--train-files", str(tmp_path / "log.csv"), "--split-jumps",
                 "--out", str(run), "--max-steps", "1", "--val-every", "1", "--set", "hidden=16", "--set", "ff=16",
                 "--set", "num_modes=2"]) == 0
    assert json.loads((run / "run.json").read_text())["data"]["split_jumps"] is True


def test_eval_on_a_log_whose_own_step_looks_under_two_seconds_ahead_says_so(tmp_path, capsys):
    """A baseline on a 0.1 s table is scored on 0.1 s steps (1.2 s ahead): a note names --resample 0.4;
    with it, 4.8 s ahead and no note."""
    from hstorch.data.resample import to_grid

    to_grid(recording(1, agents=3, frames=30), 0.1).to_parquet(tmp_path / "fast.parquet")
    for extra, noted in (([], True), (["--resample", "0.4"], False)):
        capsys.readouterr()
        assert main(["eval", "--model", "constant-velocity", "--files", str(tmp_path / "fast.parquet"), *extra]) == 0
        out = capsys.readouterr()
        assert ("12 future steps of 0.1 s look 1.2 s ahead; --resample 0.4 looks 4.8 s ahead" in out.err) == noted
        assert ("dt=0.1 s" if noted else "dt=0.4 s") in out.out


def test_eval_per_agent_rows_add_up_to_the_table_and_pair_up_between_models(tmp_path):
    """--per-agent: a row per scored agent and window whose means are the JSON's figures (the FDEs over the
    agents seen at the end, the NLL weighted by known steps), keyed by scene, recording, timestamp and
    agent id; two models' rows pair up one to one; CSV or Parquet by the name."""
    import numpy as np
    import pandas as pd

    files = []
    for seed in (1, 2):
        rec = recording(seed=seed, agents=4, frames=40)
        t = rec.tracks
        rec.tracks = t[~((t.agent_id == 0) & (t.frame > 30))].reset_index(drop=True)  # one track ends early
        files.append(tmp_path / f"log{seed}.parquet")
        rec.to_parquet(files[-1])
    tables = {}
    for name, model, out in (("cv", "constant-velocity", "cv.csv"), ("cvs", "constant-velocity-sampled", "s.parquet")):
        assert main(["eval", "--model", model, "--files", *map(str, files), "--per-agent", str(tmp_path / out),
                     "--output-json", str(tmp_path / f"{name}.json")]) == 0
        got = json.loads((tmp_path / f"{name}.json").read_text())
        rows = pd.read_csv(tmp_path / out) if out.endswith(".csv") else pd.read_parquet(tmp_path / out)
        assert list(rows.columns[:4]) == ["scene", "recording", "timestamp", "agent_id"]
        assert len(rows) == got["num_agents_scored"] and set(rows["recording"]) == {"log1", "log2"}
        assert not rows.duplicated(["scene", "recording", "timestamp", "agent_id"]).any()
        for key in ("min_ade", "ml_ade", "joint_min_ade", "min_fde", "ml_fde"):
            assert rows[key].mean() == pytest.approx(got[key], rel=1e-6), key  # NaN FDEs left out, as there
        assert rows["min_fde"].notna().sum() == got["num_agents_final"] < len(rows)
        assert np.average(rows["nll"], weights=rows["future_steps"]) == pytest.approx(got["nll"], rel=1e-5)
        for f, stem in zip(files, ("log1", "log2"), strict=True):  # each row's agent is in its file
            ids = set(pd.read_parquet(f)["agent_id"])
            assert set(rows.loc[rows["recording"] == stem, "agent_id"]) <= ids
        assert rows["observed"].between(1, 8).all() and rows["future_steps"].between(1, 12).all()
        tables[name] = rows
    keys = ["scene", "recording", "timestamp", "agent_id"]
    paired = tables["cv"].merge(tables["cvs"], on=keys, suffixes=("_cv", "_cvs"), validate="one_to_one")
    assert len(paired) == len(tables["cv"])
    assert (paired["min_ade_cvs"] <= paired["ml_ade_cvs"] + 1e-6).all()  # the best of 20 beats its likeliest


def test_eval_per_agent_on_the_benchmark_has_each_scenes_agents(eth_ucy_root, tmp_path):
    import pandas as pd

    out = tmp_path / "rows.parquet"
    assert main(["eval", "--model", "constant-velocity", "--scene", "all", "--split", "test", "--data-root",
                 str(eth_ucy_root), "--per-agent", str(out), "--output-json", str(tmp_path / "cv.json")]) == 0
    got = json.loads((tmp_path / "cv.json").read_text())["scenes"]
    counts = pd.read_parquet(out)["scene"].value_counts().to_dict()
    assert counts == {s: got[s]["num_agents_scored"] for s in got}
    assert counts == {"eth": 364, "hotel": 1197, "univ": 24334, "zara1": 2356, "zara2": 5910}  # the protocol's


def test_per_agent_rows_name_the_agents_a_transform_left_in_their_order():
    """The rows come with the items the loader made: a transform that drops and reorders agents (as the
    JRDB protocol's 7 m rule drops them) leaves its agents' ids on their rows."""
    import numpy as np
    import pandas as pd

    from hstorch import create_model
    from hstorch.data.dataset import WindowDataset
    from hstorch.data.synthetic import make_demo_recording
    from hstorch.data.windows import WindowSpec
    from hstorch.eval.runner import evaluate

    rec = make_demo_recording(num_agents=6, num_steps=40, seed=3)
    ds = WindowDataset([rec], WindowSpec(8, 12, stride=3, score="future"),
                       transform=lambda s, rng: s.take(np.arange(s.num_agents)[::-1][:-1]))  # reversed, one gone
    rows = []
    res = evaluate(create_model("constant-velocity"), ds, progress=False, per_agent=rows)
    table = pd.concat(rows)
    got = {(r.recording, r.timestamp, r.agent_id): r.min_ade for r in table.itertuples()}
    speed = {(r.recording, r.timestamp, r.agent_id): r.speed for r in table.itertuples()}
    want, want_speed = {}, {}
    for i in range(len(ds)):
        s = ds[i]
        for a in np.flatnonzero(s.score_mask):
            p = s.positions[a]
            seen = np.flatnonzero(np.isfinite(p[:8]).all(-1))
            key = (s.recording, round(s.timestamp, 6), s.agent_ids[a])
            i0, i1 = (seen[-2], seen[-1]) if len(seen) > 1 else (seen[-1], seen[-1])
            pred = p[i1] + (p[i1] - p[i0]) / max(i1 - i0, 1) * (np.arange(8, 20) - i1)[:, None]  # constant velocity
            want[key] = np.nanmean(np.linalg.norm(pred - p[8:], axis=-1))
            want_speed[key] = np.linalg.norm(p[i1] - p[i0]) / ((i1 - i0) * s.dt) if len(seen) > 1 else np.nan
    assert len(got) == res["num_agents_scored"] and got.keys() == want.keys()
    assert [got[k] for k in want] == pytest.approx(list(want.values()), rel=1e-5)
    assert [speed[k] for k in want] == pytest.approx(list(want_speed.values()), rel=1e-5, nan_ok=True)
    assert table["speed"].notna().all()
    from hstorch.data.transforms import ObservedSteps

    once = []  # each agent seen at its current step alone: no speed
    evaluate(create_model("constant-velocity"), WindowDataset([rec], ds.spec, transform=ObservedSteps(1)),
             progress=False, per_agent=once)
    assert pd.concat(once)["speed"].isna().all() and (pd.concat(once)["observed"] == 1).all()


def test_convert_gives_every_recording_the_scene_points_of_a_map(tmp_path, capsys):
    """--scene-points: a robot's map (map_saver's YAML and image) or a table becomes each converted
    recording's static scene (meta scene_points, what a scene model's windows read); points nowhere near
    the tracks are warned about, a bad file stops the command before anything is written."""
    from PIL import Image

    from hstorch.data.maps import read_map_yaml

    img = np.full((40, 80), 254, np.uint8)
    img[0, :] = 0  # a wall along the top: y 1.95 to 2 m
    Image.fromarray(img, mode="L").save(tmp_path / "map.pgm")
    (tmp_path / "map.yaml").write_text("image: map.pgm\nresolution: 0.05\norigin: [-1.0, 0.0, 0.0]\n")
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("a", "b"):
        pd.DataFrame({"timestamp": np.arange(10) * 0.4, "agent_id": 1, "x": np.linspace(0, 2, 10),
                      "y": 1.0}).to_csv(logs / f"{name}.csv", index=False)
    assert main(["data", "convert", str(logs), "--out", str(tmp_path / "o"), "--scene-points",
                 str(tmp_path / "map.yaml")]) == 0
    out = capsys.readouterr()
    assert out.out.count("16 scene points from") == 2 and "warning" not in out.err
    want = read_map_yaml(tmp_path / "map.yaml")
    for name in ("a", "b"):
        rec = Recording.from_parquet(tmp_path / "o" / f"{name}.parquet")
        np.testing.assert_allclose(rec.scene_points(), want, atol=1e-6)
    # a table of points a kilometre off: written, with a warning that they lie in another frame
    pd.DataFrame({"x": [1000.0, 1001.0], "y": [0.0, 0.0]}).to_csv(tmp_path / "far.csv", index=False)
    assert main(["data", "convert", str(logs / "a.csv"), "--out", str(tmp_path / "far.parquet"), "--scene-points",
                 str(tmp_path / "far.csv")]) == 0
    out = capsys.readouterr()
    assert "2 scene points from" in out.out and "no scene point of" in out.err and "another frame" in out.err
    # converting the converted recording again: its points are replaced, and said so
    assert main(["data", "convert", str(tmp_path / "far.parquet"), "--out", str(tmp_path / "again.parquet"),
                 "--scene-points", str(tmp_path / "map.yaml")]) == 0
    again = capsys.readouterr().out
    assert "16 scene points from" in again and "(in place of its own 2)" in again
    np.testing.assert_allclose(Recording.from_parquet(tmp_path / "again.parquet").scene_points(), want, atol=1e-6)
    # a bad file: nothing written
    (tmp_path / "bad.yaml").write_text("image: map.pgm\norigin: [0, 0, 0]\n")
    with pytest.raises(SystemExit, match="--scene-points .*bad.yaml: field 'resolution' is missing"):
        main(["data", "convert", str(logs), "--out", str(tmp_path / "none"), "--scene-points",
              str(tmp_path / "bad.yaml")])
    with pytest.raises(SystemExit, match="--scene-points .*nowhere.csv: no such file"):
        main(["data", "convert", str(logs), "--out", str(tmp_path / "none"), "--scene-points",
              str(tmp_path / "nowhere.csv")])
    assert not (tmp_path / "none").exists()
    with pytest.raises(SystemExit, match="--scene-points is for your own logs.*--pointclouds"):
        main(["data", "convert", "--format", "jrdb", "--root", str(tmp_path), "--out", str(tmp_path / "none"),
              "--scene-points", str(tmp_path / "map.yaml")])


def test_a_collision_map_is_fitted_on_recordings_and_scored_on_others(tmp_path, capsys):
    """hst calibrate --collision-map fits the strangers' map (with its held-out check by recording halves);
    hst eval --collision-map scores the mapped chances, refusing a radius the map was not fitted for."""
    files = []
    for i in range(5):
        files.append(str(tmp_path / f"r{i}.parquet"))
        recording(10 + i, agents=10, frames=50).to_parquet(files[-1])
    out = tmp_path / "maps" / "map.json"
    with pytest.raises(SystemExit, match="--collision-pairs and --collision-plot are --collision-map FILE.s"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--files", *files, "--collision-radii", "1"])
    with pytest.raises(SystemExit, match="drop --write"):
        main(["calibrate", "--pretrained", "eth_ucy-zara1", "--files", *files, "--collision-map", str(out),
              "--write", str(tmp_path / "m.safetensors")])
    capsys.readouterr()
    plot = tmp_path / "map.png"
    assert main(["calibrate", "--pretrained", "eth_ucy-zara1", "--files", *files[:4], "--collision-map", str(out),
                 "--collision-radii", "1.5", "1", "--collision-plot", str(plot)]) == 0
    said = capsys.readouterr().out
    assert "held out: each half's map scored on the other half" in said and f"wrote {out}" in said
    assert f"wrote {plot}" in said and plot.stat().st_size > 10_000
    from hstorch.deploy import CollisionMap

    cmap = CollisionMap.load(out)
    assert cmap.radii == (1.0, 1.5) and cmap.fitted_on == "eth_ucy-zara1 on 4 recording(s)"
    assert all(n > 1000 for n in cmap.pair_steps) and all(0 < h < 0.05 for h in cmap.happened)
    base = ["eval", "--pretrained", "eth_ucy-zara1", "--files", files[4]]
    with pytest.raises(SystemExit, match="pass that too"):
        main([*base, "--collision-map", str(out)])
    with pytest.raises(SystemExit, match="fitted at 1, 1.5 m, not at 1.2 m"):
        main([*base, "--collision-radius", "1.2", "--collision-map", str(out)])
    raw, mapped = tmp_path / "raw.json", tmp_path / "mapped.json"
    assert main([*base, "--collision-radius", "1.5", "--output-json", str(raw)]) == 0
    assert main([*base, "--collision-radius", "1.5", "--collision-map", str(out), "--output-json", str(mapped)]) == 0
    assert "mapped through" in capsys.readouterr().out
    r, m = json.loads(raw.read_text()), json.loads(mapped.read_text())
    assert m["collision_map"] == str(out) and "collision_map" not in r
    assert m["collision_observed"] == r["collision_observed"] and m["min_ade"] == r["min_ade"]
    assert m["collision_predicted"] != pytest.approx(r["collision_predicted"], rel=1e-3)  # the map moved them
