import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from safetensors.torch import load_file

from hstorch.cli import main
from hstorch.data.synthetic import make_demo_recording
from hstorch.models.hst import HumanSceneTransformer
from hstorch.train.checkpoint import load_model, read_model_config, resolve_checkpoint
from hstorch.train.trainer import EpochBatchSampler, TrainConfig, _warn_if_budget_cuts_schedule, ema_model, lr_at

TINY = {"preset": "eth_ucy", "hidden": 16, "ff": 16, "num_modes": 2, "attention_dropout": 0.0, "dropout": 0.1,
        "train": {"batch_size": 4, "warmup_steps": 2, "val_every": 4, "checkpoint_minutes": 0, "log_every": 1,
                  "max_agents": 6}}


@pytest.fixture()
def files(tmp_path):
    paths = []
    for seed in range(3):
        p = tmp_path / f"rec{seed}.parquet"
        make_demo_recording(num_agents=8, num_steps=40, seed=seed).to_parquet(p)
        paths.append(str(p))
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    return {"train": paths[:2], "val": paths[2:], "config": str(cfg)}


def train_args(files, out, steps):
    return ["train", "--config", files["config"], "--dataset", "table", "--train-files", *files["train"],
            "--val-files", *files["val"], "--out", str(out), "--max-steps", str(steps)]


def cli(args, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "hstorch.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


def finished(proc, timeout=600):
    """A ``cli`` process run to its end: its exit code and what it printed (read as it goes, so that a full
    pipe cannot stall it; the pipe closed)."""
    said = proc.communicate(timeout=timeout)[0]
    return proc.returncode, said


def test_lr_schedule():
    cfg = TrainConfig(lr=1.0, warmup_steps=10, max_steps=110)
    assert lr_at(0, cfg) == pytest.approx(0.1) and lr_at(9, cfg) == pytest.approx(1.0)
    assert lr_at(60, cfg) == pytest.approx(0.5) and lr_at(110, cfg) == pytest.approx(0.0, abs=1e-12)
    assert lr_at(10, cfg) == pytest.approx(1.0)


@pytest.mark.parametrize("steps", [1, 7, 60, 500, 9_999, 100_000])
def test_default_warmup_fits_the_run(steps):
    """A short run (a fine-tune of a few hundred steps) still reaches its peak learning rate and decays."""
    cfg = TrainConfig(lr=1.0, max_steps=steps)
    assert 1 <= cfg.warmup_steps <= min(1000, max(1, steps // 10))
    peak = max(lr_at(s, cfg) for s in range(steps))
    assert peak == pytest.approx(1.0)
    if steps >= 10:
        assert lr_at(steps - 1, cfg) < 0.01
    assert TrainConfig(max_steps=steps, warmup_steps=3).warmup_steps == 3  # an explicit one is kept


def test_a_warmup_as_long_as_the_run_warns(files, tmp_path, caplog):
    args = train_args(files, tmp_path / "run", 3) + ["--set", "warmup_steps=50"]
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        assert main(args) == 0
    assert "warmup_steps 50 is not shorter than the run's 3 steps" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        assert main(train_args(files, tmp_path / "run2", 3)) == 0
    assert "warmup_steps" not in caplog.text
    with pytest.raises(ValueError, match="warmup_steps must be >= 0"):
        TrainConfig(warmup_steps=-1)


def test_a_budget_that_cuts_the_schedule_short_warns(caplog):
    cfg = TrainConfig(max_steps=20_000, max_minutes=60)
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        _warn_if_budget_cuts_schedule(cfg, 50, 1.2, 3540.0)  # 1.2 s per step: about 3000 steps in the hour
    assert "ends near step 3000 of 20000" in caplog.text and "--max-steps 3000" in caplog.text
    assert "(not decayed)" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        _warn_if_budget_cuts_schedule(cfg, 50, 1.2, 60.0)  # a minute: step 100, inside the 1000 warm-up steps
    assert "near step 100 of 20000" in caplog.text and "0.1 of its peak (still warming up)" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        _warn_if_budget_cuts_schedule(cfg, 50, 0.15, 3540.0)  # 23,600 steps fit: the whole schedule runs
    assert caplog.text == ""


def test_a_long_run_without_a_budget_warns(caplog):
    from hstorch.train.trainer import _warn_if_schedule_is_long

    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        _warn_if_schedule_is_long(TrainConfig(), 50, 1.3)  # the default 100,000 steps at 1.3 s
    assert "the 99950 steps left take about 36 hours" in caplog.text and "--max-minutes" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        _warn_if_schedule_is_long(TrainConfig(max_steps=1000), 50, 1.3)  # 21 minutes: nothing to say
    assert caplog.text == ""


def test_a_run_without_a_budget_is_judged_after_its_probe(files, tmp_path, caplog, monkeypatch):
    monkeypatch.setattr("hstorch.train.trainer.BUDGET_PROBE_STEPS", 2)
    monkeypatch.setattr("hstorch.train.trainer.LONG_RUN_HOURS", 0.0)  # any run is "long"
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        assert main(train_args(files, tmp_path / "run", 4)) == 0
    assert "the 2 steps left take about" in caplog.text and "no time budget" in caplog.text


def test_a_run_stopped_by_its_budget_says_so(files, tmp_path, capsys, caplog, monkeypatch):
    monkeypatch.setattr("hstorch.train.trainer.BUDGET_PROBE_STEPS", 2)  # judged early, however slow the host
    args = train_args(files, tmp_path / "run", 100_000) + ["--max-minutes", "0.2", "--set", "val_every=0"]
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        assert main(args) == 0
    assert "of 100000 (the --max-minutes budget)" in capsys.readouterr().out
    assert "minute budget ends near step" in caplog.text


def test_attention_dropout_is_noted_for_its_cost(files, tmp_path, capsys):
    assert main(train_args(files, tmp_path / "a", 1)) == 0  # TINY: attention_dropout 0
    assert "note: attention-weight dropout" not in capsys.readouterr().out
    assert main(train_args(files, tmp_path / "b", 1) + ["--set", "attention_dropout=0.1"]) == 0
    said = capsys.readouterr().out
    assert "note: attention-weight dropout (0.1) keeps attention off PyTorch's fused kernels" in said
    assert "--recipe eth_ucy-zara1 trains your recordings the way they were trained" in said  # table data


def test_pose_the_model_does_not_read_is_noted(files, tmp_path, capsys):
    from hstorch.data.schema import Recording

    rec = Recording.from_parquet(files["train"][0])
    rec.tracks["head_yaw"] = 0.25
    with_yaw = tmp_path / "yaw.parquet"
    rec.to_parquet(with_yaw)
    assert main(["train", "--config", files["config"], "--train-files", str(with_yaw), "--out", str(tmp_path / "a"),
                 "--max-steps", "1"]) == 0
    assert "note: your recordings carry head_yaw, which this model does not read" in capsys.readouterr().out
    assert main(train_args(files, tmp_path / "b", 1)) == 0  # positions only: nothing to say
    assert "which this model does not read" not in capsys.readouterr().out


def test_data_loader_workers_leave_the_weights_as_they_are(files, tmp_path):
    """--num-workers may change on --resume: each window's augmentation depends on (seed, epoch, window)
    only, so the weights are the same bit for bit with or without worker processes."""
    for n in (0, 2):
        assert main([*train_args(files, tmp_path / f"w{n}", 4), "--num-workers", str(n)]) == 0
    a, b = (load_file(str(tmp_path / f"w{n}" / "checkpoints" / "latest" / "model.safetensors")) for n in (0, 2))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_validating_on_training_recordings_warns(files, tmp_path, caplog):
    args = ["train", "--config", files["config"], "--dataset", "table", "--train-files", *files["train"],
            "--max-steps", "1"]
    with caplog.at_level("WARNING"):
        assert main([*args, "--val-files", files["train"][1], "--out", str(tmp_path / "a")]) == 0
    assert f"{Path(files['train'][1]).resolve()}: among both the training and the validation" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert main([*args, "--val-files", *files["val"], "--out", str(tmp_path / "b")]) == 0
    assert "among both" not in caplog.text


def test_table_run_counts_the_recordings_in_folders(files, tmp_path, capsys):
    folder = tmp_path / "logs"
    folder.mkdir()
    for p in files["train"]:
        Path(p).rename(folder / Path(p).name)
    args = ["train", "--config", files["config"], "--dataset", "table", "--train-files", str(folder),
            "--val-files", *files["val"], "--out", str(tmp_path / "run"), "--max-steps", "1"]
    assert main(args) == 0
    assert "training HST on 2 recording(s) (1 to validate on)" in capsys.readouterr().out


def test_sampler_is_seeded_sharded_and_buckets():
    import numpy as np

    sizes = np.arange(100) % 7
    a = EpochBatchSampler(100, 8, seed=1, epoch=0, sizes=sizes).batches
    assert a == EpochBatchSampler(100, 8, seed=1, epoch=0, sizes=sizes).batches
    assert a != EpochBatchSampler(100, 8, seed=1, epoch=1, sizes=sizes).batches
    assert len(a) == 12 and len({i for b in a for i in b}) == 96
    spread = np.mean([np.ptp(sizes[b]) for b in a])
    assert spread < np.mean([np.ptp(sizes[b]) for b in EpochBatchSampler(100, 8, 1, 0).batches])
    r0, r1 = (EpochBatchSampler(100, 8, 1, 0, rank=r, world=2, sizes=sizes).batches for r in (0, 1))
    assert r0 == a[0::2] and r1 == a[1::2]
    assert EpochBatchSampler(100, 8, 1, 0, start=5, sizes=sizes).batches == a[5:]


def test_train_writes_checkpoints_logs_and_evaluates(files, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train_args(files, out, 6)) == 0
    ckpt = out / "checkpoints"
    assert {p.name for p in (ckpt / "latest").iterdir()} == {"model.safetensors", "optimizer.safetensors",
                                                             "config.json", "state.json"}
    assert (ckpt / "best" / "model.safetensors").is_file()
    info = json.loads((ckpt / "latest" / "config.json").read_text())
    assert info["step"] == 6 and info["model"]["hidden"] == 16 and info["train"]["batch_size"] == 4
    assert read_model_config(ckpt / "latest" / "model.safetensors").num_modes == 2  # config inside the weights
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0] == "step,name,value" and any(",val/min_ade," in r for r in rows)
    norms = [float(r.split(",")[2]) for r in rows if ",train/grad_norm," in r]  # before clipping
    assert norms and all(math.isfinite(n) and n > 0 for n in norms)
    assert list((out / "tensorboard").iterdir())
    assert resolve_checkpoint(out) == ckpt / "best" / "model.safetensors"
    assert load_model(out).cfg.hidden == 16
    from hstorch import Predictor

    assert info["dt"] == pytest.approx(Predictor.from_checkpoint(out).dt)  # the run records its dt
    assert load_model(out).dt == pytest.approx(info["dt"])  # and the model loaded from it knows it
    capsys.readouterr()
    res = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(out), "--dataset", "table", "--files", *files["val"],
                 "--output-json", str(res)]) == 0
    r = json.loads(res.read_text())
    assert r["k"] == 2 and r["num_agents_scored"] > 0 and math.isfinite(r["nll"]) and "ml_ade" in r
    assert "min_ade@4.8s" in r


@pytest.mark.parametrize("extra", [[], ["--set", "ema_decay=0.9", "--set", "anchor=velocity", "--set",
                                        "head_frame=heading", "--set", "motion_prior=true", "--set",
                                        "prior_width=16", "--set", "prior_steps=30"]],
                         ids=["plain", "ema and motion prior"])  # each case: three runs of about 30 s
def test_kill_and_resume_matches_an_uninterrupted_run(files, tmp_path, extra):
    steps = 20
    full = cli(train_args(files, tmp_path / "a", steps) + extra)
    code, said = finished(full)
    assert code == 0, said
    killed = cli(train_args(files, tmp_path / "b", steps) + extra)
    state = tmp_path / "b" / "checkpoints" / "latest" / "state.json"
    deadline = time.time() + 300
    while time.time() < deadline:
        if state.is_file():
            try:
                if json.loads(state.read_text())["step"] >= 3:
                    break
            except (json.JSONDecodeError, FileNotFoundError):
                pass
        time.sleep(0.005)
    killed.kill()
    finished(killed)
    stopped_at = json.loads(state.read_text())["step"]
    assert stopped_at < steps, "the run finished before it could be killed"
    resumed = cli(["train", "--resume", "--out", str(tmp_path / "b")])  # the data flags: the run's own
    code, said = finished(resumed)
    assert code == 0, said
    names = ["model.safetensors", "ema.safetensors"] if "ema_decay=0.9" in extra else ["model.safetensors"]
    for name in names:
        a = load_file(str(tmp_path / "a" / "checkpoints" / "latest" / name))
        b = load_file(str(tmp_path / "b" / "checkpoints" / "latest" / name))
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a), f"{name} differs after a resume from step {stopped_at}"


def test_ctrl_c_stops_after_the_step_with_a_checkpoint_that_resumes_exactly(files, tmp_path):
    """SIGINT (or a scheduler's SIGTERM) stops a run after the step it is in, checkpointed, with the shell's
    code for it; --resume then ends with the weights of an uninterrupted run, bit for bit."""
    steps, hour = 16, ["--checkpoint-minutes", "60"]  # no checkpoint but the one the signal asks for
    full = cli(train_args(files, tmp_path / "a", steps) + hour)
    code, said = finished(full)
    assert code == 0, said
    run = cli(train_args(files, tmp_path / "b", steps) + hour)
    metrics, deadline = tmp_path / "b" / "metrics.csv", time.time() + 300
    while time.time() < deadline and not (metrics.is_file() and metrics.read_text().count("train/loss") >= 3):
        time.sleep(0.005)
    run.send_signal(signal.SIGINT)
    said = run.communicate(timeout=600)[0]
    assert run.returncode == 128 + signal.SIGINT, said
    stopped = json.loads((tmp_path / "b" / "checkpoints" / "latest" / "state.json").read_text())["step"]
    assert 3 <= stopped < steps and f"stopped: step {stopped} of {steps} (SIGINT;" in said
    resumed = cli(["train", "--resume", "--out", str(tmp_path / "b")])
    code, said = finished(resumed)
    assert code == 0, said
    a, b = (load_file(str(tmp_path / r / "checkpoints" / "latest" / "model.safetensors")) for r in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a), f"the weights differ after a resume from step {stopped}"


def test_a_second_run_on_the_same_folder_is_refused_while_the_first_goes(files, tmp_path, capsys):
    from hstorch.train.trainer import LOCK_FILE

    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK_FILE).write_text(f"{os.getpid()}\n")  # this test's own process: a run that is going
    assert main(train_args(files, out, 1)) == 2
    assert f"another hst train (process {os.getpid()}) is writing this run" in capsys.readouterr().err
    assert not (out / "checkpoints").exists()
    gone = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    (out / LOCK_FILE).write_text(f"{gone}\n")  # left by a run that was killed: taken over
    assert main(train_args(files, out, 1)) == 0
    assert (out / "checkpoints" / "latest").is_dir() and not (out / LOCK_FILE).exists()
    # --overwrite deletes nothing under a run that is going
    (out / LOCK_FILE).write_text(f"{os.getpid()}\n")
    with pytest.raises(SystemExit, match=f"another hst train \\(process {os.getpid()}\\).*--overwrite would delete"):
        main([*train_args(files, out, 1), "--overwrite"])
    assert (out / "checkpoints" / "latest").is_dir() and (out / "run.json").is_file()


def test_resume_refuses_changes_it_would_ignore(files, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train_args(files, out, 2)) == 0
    again = train_args(files, out, 2) + ["--resume"]  # the same command line again, resumed: accepted
    assert main(again + ["--max-minutes", "5", "--checkpoint-minutes", "1"]) == 0
    for change, said in ((["--max-steps", "9"], "max_steps=9 (the run's: 2)"),
                         (["--set", "dropout=0.3"], "dropout=0.3 (the run's: 0.1)"),
                         (["--lr", "0.1"], "lr=0.1")):
        with pytest.raises(SystemExit, match="cannot change") as e:
            main(["train", "--resume", "--dataset", "table", "--train-files", *files["train"], "--out", str(out),
                  *change])
        assert said in str(e.value) and "--init-from" in str(e.value)
    # the run's data, unless told otherwise; another dataset, scene or step is refused, not trained on
    for change, said in ((["--dataset", "eth_ucy", "--scene", "eth"], "--dataset eth_ucy (the run's: table)"),
                         (["--resample", "0.2"], "--resample 0.2 (the run's: 0.4)")):
        with pytest.raises(SystemExit, match="on the data it started on") as e:
            main(["train", "--resume", "--out", str(out), *change])
        assert said in str(e.value)
    run = json.loads((out / "run.json").read_text())
    assert run["dataset"] == "table" and run["data"]["train_files"] == [str(Path(f).resolve()) for f in files["train"]]
    capsys.readouterr()


def test_ema_average_follows_its_formula():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    ema = ema_model(model, decay=0.9)
    expected = model.weight.detach().clone()
    for n in range(30):
        with torch.no_grad():
            model.weight.add_(torch.randn_like(model.weight))
        ema.update_parameters(model)
        d = 0.0 if n == 0 else min(0.9, (1 + n) / (10 + n))  # the first update copies
        expected = d * expected + (1 - d) * model.weight.detach()
        assert torch.allclose(ema.module.weight, expected, atol=1e-6), n
    assert not torch.allclose(ema.module.weight, model.weight)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_ema_run_validates_and_keeps_the_averaged_weights(files, tmp_path):
    out = tmp_path / "run"
    assert main([*train_args(files, out, 4), "--set", "ema_decay=0.5"]) == 0  # one validation, at step 4
    ckpt = out / "checkpoints"
    best, ema = (load_file(str(p)) for p in (ckpt / "best" / "model.safetensors", ckpt / "latest" / "ema.safetensors"))
    raw = load_file(str(ckpt / "latest" / "model.safetensors"))
    assert all(torch.equal(best[k], ema[k]) for k in best)  # the best checkpoint holds the average
    assert any(not torch.equal(raw[k], ema[k]) for k in raw)  # ... which is not the raw weights


def test_init_from_starts_a_new_schedule_on_given_weights(files, tmp_path, capsys):
    src = tmp_path / "src"
    assert main(train_args(files, src, 3)) == 0
    start = load_file(str(resolve_checkpoint(src)))
    out = tmp_path / "finetune"
    base = ["train", "--dataset", "table", "--train-files", *files["train"], "--val-files", *files["val"]]
    # no --config: the weights' own architecture (hidden 16), with a --set model override on top
    assert main([*base, "--init-from", str(src), "--out", str(out), "--max-steps", "1", "--lr", "1e-12",
                 "--set", "dropout=0.0", "--set", "warmup_steps=1", "--set", "batch_size=4"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["model"]["hidden"] == 16 and run["model"]["dropout"] == 0.0
    assert run["train"]["init_from"] == str(src)
    after = load_file(str(out / "checkpoints" / "latest" / "model.safetensors"))
    assert all(torch.allclose(after[k], start[k], atol=1e-6) for k in start)  # lr ~ 0: the source weights
    fresh = HumanSceneTransformer(read_model_config(resolve_checkpoint(src))).state_dict()
    assert not all(torch.allclose(fresh[k], start[k]) for k in start)  # ...which are not a fresh init
    assert "fine-tuning" not in capsys.readouterr().out  # (the command named its schedule)
    # a schedule not named: the short one, not the authors' 100,000 steps (a day on a CPU)
    for extra, steps, lr, said in (([], 400, 2e-4, "400 steps at a peak learning rate of 0.0002"),
                                   (["--lr", "1e-3"], 400, 1e-3, "400 steps (the short schedule")):
        short = tmp_path / f"short{len(extra)}"
        assert main([*base, "--init-from", str(src), "--out", str(short), "--max-minutes", "0.001", *extra]) == 0
        assert f"fine-tuning {src}: {said}" in capsys.readouterr().out
        run = json.loads((short / "run.json").read_text())
        assert (run["train"]["max_steps"], run["train"]["lr"]) == (steps, lr)
    assert main([*base, "--init-from", str(src), "--config", "eth_ucy", "--out", str(tmp_path / "m")]) == 2
    assert "do not fit this model config" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="pretrained name"):
        main([*base, "--init-from", str(tmp_path / "nowhere"), "--out", str(tmp_path / "n")])
    with pytest.raises(SystemExit, match="--resume"):
        main([*base, "--init-from", str(src), "--resume", "--out", str(out)])
    # weights that have seen a scene's recordings do not start a model for that scene held out (checked
    # before any data is read); fine-tuning for their own scene, or on tables, is fine
    with pytest.raises(SystemExit, match="trained with zara1 held out, so its weights have seen the recordings of "
                                         "eth"):
        main(["train", "--init-from", "eth_ucy-zara1", "--scene", "eth", "--data-root", str(tmp_path),
              "--out", str(tmp_path / "leak")])


def test_a_new_run_in_a_folder_that_holds_one_is_refused_unless_overwrite(files, tmp_path, capsys):
    """The same command twice: refused (the first run's best checkpoint would have stayed beside the
    second's, or been lost); --overwrite deletes the old run first, so a new run without validation leaves
    no best checkpoint of the old one behind; --init-from weights inside the folder are refused with it."""
    out = tmp_path / "run"
    assert main(train_args(files, out, 2)) == 0
    assert (out / "checkpoints" / "best").is_dir()
    before = (out / "run.json").read_text()
    with pytest.raises(SystemExit, match=r"holds a run already \(run.json, checkpoints, metrics.csv"):
        main(train_args(files, out, 2))
    assert (out / "run.json").read_text() == before
    with pytest.raises(SystemExit, match="lies in .*which --overwrite would delete"):
        main([*train_args(files, out, 2), "--overwrite", "--init-from", str(out)])
    with pytest.raises(SystemExit, match="pass one of them"):
        main(["train", "--resume", "--overwrite", "--out", str(out)])
    with pytest.raises(SystemExit, match="is a file; name the run's folder"):
        main(train_args(files, out / "run.json", 2))
    with pytest.raises(SystemExit, match="--set hiden"):  # a mistake refused before anything is deleted
        main([*train_args(files, out, 2), "--overwrite", "--set", "hiden=8"])
    assert (out / "run.json").read_text() == before and (out / "checkpoints" / "best").is_dir()
    no_val = [a for a in train_args(files, out, 1) if a not in ("--val-files", *files["val"])]
    assert main([*no_val, "--overwrite"]) == 0
    assert not (out / "checkpoints" / "best").exists() and json.loads((out / "run.json").read_text())["train"][
        "max_steps"] == 1
    assert pd.read_csv(out / "metrics.csv").step.max() <= 1


def test_resuming_a_finished_run_says_so_and_how_to_go_on(files, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train_args(files, out, 2)) == 0
    before = load_file(str(out / "checkpoints" / "latest" / "model.safetensors"))
    capsys.readouterr()
    assert main(["train", "--resume", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"{out} had finished already (2 steps)" in said and f"--init-from {out} --out NEW_RUN" in said
    after = load_file(str(out / "checkpoints" / "latest" / "model.safetensors"))
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_fine_tuning_validates_the_starting_weights_and_keeps_them_if_nothing_beats_them(files, tmp_path, capsys):
    """--init-from: the starting weights are scored at step 0 (logged), so the best checkpoint is never
    worse than them; a run that only makes them worse (lr 10) keeps them, and says so."""
    src = tmp_path / "src"
    assert main(train_args(files, src, 3)) == 0
    start = load_file(str(resolve_checkpoint(src)))
    out = tmp_path / "ruined"
    capsys.readouterr()
    assert main(["train", "--dataset", "table", "--train-files", *files["train"], "--val-files", *files["val"],
                 "--init-from", str(src), "--out", str(out), "--max-steps", "2", "--lr", "10",
                 "--set", "warmup_steps=0", "--set", "batch_size=4"]) == 0
    assert "no step beat the starting weights" in capsys.readouterr().out
    log = pd.read_csv(out / "metrics.csv")
    val = log[log.name == "val/min_ade"].set_index("step").value
    assert list(val.index) == [0, 2] and val[2] > val[0]
    assert main(["eval", "--checkpoint", str(src), "--files", *files["val"], "--output-json",
                 str(tmp_path / "src.json")]) == 0
    assert val[0] == pytest.approx(json.loads((tmp_path / "src.json").read_text())["min_ade"], rel=1e-4)
    best = load_file(str(out / "checkpoints" / "best" / "model.safetensors"))
    assert all(torch.equal(best[k], start[k]) for k in start)


def test_fine_tuning_on_a_table_at_another_rate_trains_on_the_weights_own_grid(files, tmp_path, capsys):
    """--init-from weights trained on 0.4 s steps, a log at 0.2 s: the run resamples it to 0.4 s (as many
    windows as the 0.4 s original gives) and records 0.4; --resample 0.2 trains on 0.2 s steps instead."""
    from hstorch.data.resample import to_grid
    from hstorch.data.schema import Recording
    from hstorch.train.checkpoint import recorded_dt

    src = tmp_path / "src"
    assert main(train_args(files, src, 1)) == 0
    fine = tmp_path / "fine.parquet"
    to_grid(Recording.from_parquet(files["train"][0]), 0.2).to_parquet(fine)
    windows = {}
    for name, train_files, extra in (("orig", files["train"][:1], []), ("fine", [str(fine)], []),
                                     ("own", [str(fine)], ["--resample", "0.2"])):
        capsys.readouterr()
        assert main(["train", "--dataset", "table", "--train-files", *train_files, "--init-from", str(src),
                     "--out", str(tmp_path / name), "--max-steps", "1", *extra]) == 0
        windows[name] = int(capsys.readouterr().out.split(" train windows")[0].rsplit(" ", 1)[1])
        windows[name + "_dt"] = recorded_dt(resolve_checkpoint(tmp_path / name))
    assert windows["fine"] == windows["orig"] and windows["fine_dt"] == windows["orig_dt"] == 0.4
    assert windows["own_dt"] == 0.2 and windows["own"] > windows["orig"]
    capsys.readouterr()  # a resumed run keeps its grid
    assert main(["train", "--resume", "--dataset", "table", "--train-files", str(fine), "--out",
                 str(tmp_path / "fine")]) == 0
    assert f"{windows['fine']} train windows" in capsys.readouterr().out


def test_a_log_whose_own_step_looks_under_two_seconds_ahead_gets_a_note(files, tmp_path, capsys):
    """A fresh run on a 10 Hz table trains on its 0.1 s steps (12 of them: 1.2 s ahead) and says how to look
    4.8 s ahead; with --resample 0.4 it does, and says nothing."""
    from hstorch.data.resample import to_grid
    from hstorch.data.schema import Recording

    fast = tmp_path / "fast.parquet"
    to_grid(Recording.from_parquet(files["train"][0]), 0.1).to_parquet(fast)
    for extra, noted in (([], True), (["--resample", "0.4"], False)):
        capsys.readouterr()
        assert main(["train", "--config", "eth_ucy", "--train-files", str(fast), "--out", str(tmp_path / str(noted)),
                     "--max-steps", "1", "--set", "hidden=16", "--set", "ff=16", *extra]) == 0
        out = capsys.readouterr().out
        assert ("12 future steps of 0.1 s look 1.2 s ahead; --resample 0.4 looks 4.8 s ahead" in out) == noted


def test_mode_anchors_are_fitted_on_the_training_set_before_the_first_step(files, tmp_path):
    """A run with ``mode_anchors`` fits them from its own (augmented) training windows before training,
    keeps them fixed, and its checkpoints carry them: the same fit from the same data gives them back."""
    from hstorch.train.anchors import fit_mode_anchors
    from hstorch.train.data import table_datasets

    out = tmp_path / "anchored"
    assert main([*train_args(files, out, 3), "--set", "anchor=velocity", "--set", "head_frame=heading",
                 "--set", "mode_anchors=true"]) == 0
    saved = load_file(str(out / "checkpoints" / "latest" / "model.safetensors"))["head.mode_anchors"]
    assert saved.shape == (12, 2, 2) and saved.abs().sum() > 0
    m = load_model(out)
    torch.testing.assert_close(m.head.mode_anchors, saved, atol=0, rtol=0)  # best (step 3 of 3) = latest
    train_set, _ = table_datasets(files["train"], files["val"], m.cfg, TrainConfig(max_agents=6))
    fresh = HumanSceneTransformer(m.cfg)
    torch.testing.assert_close(fit_mode_anchors(fresh, train_set, progress=False), saved, atol=0, rtol=0)


def test_the_motion_prior_is_fitted_before_the_first_step_and_kept_on_resume(files, tmp_path):
    """A run with ``motion_prior`` fits it on its own training windows before training: its checkpoints
    carry the fitted prior, and the same fit from the same data gives the same weights (a resumed run
    keeps them: test_kill_and_resume_matches_an_uninterrupted_run)."""
    from hstorch.train.data import table_datasets
    from hstorch.train.prior import fit_motion_prior

    out = tmp_path / "prior"
    args = [*train_args(files, out, 2), "--set", "anchor=velocity", "--set", "head_frame=heading",
            "--set", "motion_prior=true", "--set", "prior_width=16", "--set", "prior_steps=30",
            "--set", "prior_windows=0", "--set", "prior_passes=2"]
    assert main(args) == 0
    saved = load_file(str(out / "checkpoints" / "latest" / "model.safetensors"))
    prior = {k: v for k, v in saved.items() if k.startswith("prior.")}
    assert prior and all(torch.isfinite(v).all() for v in prior.values())
    m = load_model(out)
    train_set, _ = table_datasets(files["train"], files["val"], m.cfg, TrainConfig(max_agents=6))
    fresh = HumanSceneTransformer(m.cfg)
    untrained = {k: v.clone() for k, v in fresh.prior.state_dict().items()}
    fit_motion_prior(fresh, train_set, windows=None, steps=30, passes=2, progress=False)
    for k, v in fresh.prior.state_dict().items():
        torch.testing.assert_close(v, prior["prior." + k], atol=0, rtol=0)
        assert not torch.equal(v, untrained[k])


def test_prior_means_only_trains_the_weights_and_covariances_and_leaves_the_means_to_the_prior(files, tmp_path):
    out = tmp_path / "means"
    prior = ["--set", "anchor=velocity", "--set", "head_frame=heading", "--set", "motion_prior=true",
             "--set", "prior_width=16", "--set", "prior_steps=30"]
    assert main([*train_args(files, out, 3), *prior, "--set", "prior_means_only=true"]) == 0
    saved = load_file(str(out / "checkpoints" / "latest" / "model.safetensors"))
    torch.manual_seed(0)  # the run's seed: its weights before the first step
    fresh = HumanSceneTransformer(load_model(out).cfg)
    w, b = saved["head.proj.weight"], saved["head.proj.bias"]
    assert w[:2].abs().sum() == 0 and b[:2].abs().sum() == 0  # the means: the anchor plus the prior
    assert not torch.equal(w[2:], fresh.head.proj.weight[2:])  # the covariances were trained
    assert main([*train_args(files, tmp_path / "both", 3), *prior]) == 0  # without: the means are corrected
    assert load_file(str(tmp_path / "both" / "checkpoints" / "latest" / "model.safetensors"))[
        "head.proj.weight"][:2].abs().sum() > 0
    # the closest mean as the cross-entropy's target: the same run trains other mode weights
    near = tmp_path / "near"
    assert main([*train_args(files, near, 3), *prior, "--set", "prior_means_only=true",
                 "--set", "ce_nearest_share=1.0"]) == 0
    near_sd = load_file(str(near / "checkpoints" / "latest" / "model.safetensors"))
    assert near_sd["head.proj.weight"][:2].abs().sum() == 0  # the means still held
    assert any(not torch.equal(near_sd[k], saved[k]) for k in saved)
    assert main([*train_args(files, tmp_path / "no", 1), "--set", "prior_means_only=true"]) == 2
    # the best checkpoint is chosen by a metric the held means do not fix: NLL unless told otherwise
    assert json.loads((out / "run.json").read_text())["train"]["val_metric"] == "nll"


def test_two_process_ddp(files, tmp_path):
    out = tmp_path / "ddp"

    def torchrun(*args: str) -> subprocess.CompletedProcess:
        p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                            "-m", "hstorch.cli", *args], capture_output=True, text=True,
                           timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert p.returncode == 0, p.stdout + p.stderr
        return p

    p = torchrun(*train_args(files, out, 3), "--max-minutes", "0.0001")  # out of time after its first step
    assert p.stdout.count("training HST on") == 1  # one process speaks for both
    assert "3 steps of batch 4 on each of 2 processes (8 a step)" in p.stdout
    assert "done: step 1 of 3 (the --max-minutes budget)" in p.stdout
    p = torchrun("train", "--resume", "--out", str(out), "--max-minutes", "10")  # both processes resume
    assert json.loads((out / "checkpoints" / "latest" / "state.json").read_text())["step"] == 3
    assert p.stdout.count("done: step 3,") == 1
    assert p.stdout.count(f"next: hst calibrate --checkpoint {out} --cov-per-step") == 1  # once, as done


def test_a_scene_points_model_on_recordings_without_them_is_refused_before_the_run_starts(files, tmp_path, capsys):
    """A model that reads static scene points, on tables that hold none: hst train says which recordings and
    how to give them their points, before the run's folder is made."""
    out = tmp_path / "walls"
    args = ["train", "--dataset", "table", "--train-files", *files["train"], "--val-files", *files["val"],
            "--out", str(out), "--max-steps", "1", "--set", "scene_encoder=points",
            "--set", 'layers=["fsa","scene","mi","fsa","mode"]']
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "reads static scene points" in err and "--scene-points FILE" in err
    assert all(Path(f).stem in err for f in (*files["train"], *files["val"])) and not out.exists()
    # scoring such a model on them: hst eval (with the online scales too) and hst calibrate say the same
    from hstorch.models.hst import PRESETS, HumanSceneTransformer
    from hstorch.train.checkpoint import save_checkpoint

    cfg = PRESETS["eth_ucy"].replace(hidden=16, ff=16, num_modes=2, anchor="velocity", scene_encoder="points",
                                     layers=("fsa", "scene", "mi", "fsa", "mode"))
    save_checkpoint(tmp_path / "ck", HumanSceneTransformer(cfg).eval(), {"dt": 0.4})
    for command in (["eval"], ["eval", "--online-cov-scale"], ["calibrate"]):
        assert main([*command, "--checkpoint", str(tmp_path / "ck"), "--dataset", "table", "--files",
                     *files["val"]]) == 2, command
        assert "reads static scene points" in capsys.readouterr().err, command


def test_bad_configs_are_refused(files, tmp_path, capsys):
    bad = Path(tmp_path / "bad.json")
    bad.write_text(json.dumps({"preset": "eth_ucy", "hidden_size": 64}))
    args = ["train", "--dataset", "table", "--train-files", *files["train"], "--out", str(tmp_path / "x")]
    assert main([*args, "--config", str(bad)]) == 2
    assert "unknown keys ['hidden_size']; did you mean 'hidden'?" in capsys.readouterr().err
    assert main([*args, "--config", "eth_ucy", "--set", "hidden=30"]) == 2
    assert "divisible by heads" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--set batch_sz: no model or training field of that name; did you mean "
                                         "'batch_size'"):
        main([*args, "--config", "eth_ucy", "--set", "batch_sz=3"])
    with pytest.raises(SystemExit, match="--set colour: no model or training field of that name \\(the fields"):
        main([*args, "--config", "eth_ucy", "--set", "colour=3"])
    assert main([*args, "--config", "eth_ucy", "--set", "prior_passes=0"]) == 2
    assert "prior_passes must be >= 1" in capsys.readouterr().err
    assert main([*args, "--config", "eth_ucy", "--set", "val_metric=min_ad"]) == 2
    assert "val_metric must be one of" in capsys.readouterr().err
    assert main([*args, "--config", "eth_ucy", "--set", "prior_means_only=true", "--set", "val_metric=min_fde"]) == 2
    assert "depends on the means alone" in capsys.readouterr().err
    assert main([*args, "--config", "eth_ucy", "--mode-selection", "agent_ade", "--set", "ce_nearest_share=0.5"]) == 2
    assert "needs mode_selection 'agent'" in capsys.readouterr().err
    assert main([*args, "--config", "eth_ucy", "--set", "ce_nearest_share=2"]) == 2
    assert "ce_nearest_share must be in [0, 1]" in capsys.readouterr().err
    # refused before the data are read, not at the first step (or, for a budget, taken as spent)
    for flag, said in ((["--num-workers", "-1"], "num_workers must be a number >= 0"),
                       (["--seed", "-3"], "seed must be a number >= 0"),
                       (["--max-minutes", "-1"], "max_minutes must be > 0"),
                       (["--val-every", "-1"], "val_every must be a number >= 0"),
                       (["--checkpoint-minutes", "-1"], "checkpoint_minutes must be a number >= 0"),
                       (["--set", "one_step_share=1.5"], "shares in [0, 1]")):
        assert main([*args, "--config", "eth_ucy", *flag]) == 2
        assert said in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit, match="data-root"):
        main(["train", "--scene", "eth", "--out", str(tmp_path / "y")])
    assert main(["train", "--scene", "eth", "--data-root", str(tmp_path / "none"), "--out", str(tmp_path / "y")]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_time_scales_add_stretched_copies_and_val_is_stretched(eth_ucy_root):
    from hstorch.models.hst import PRESETS
    from hstorch.train.data import eth_ucy_datasets

    model_cfg = PRESETS["eth_ucy"]
    base_train, base_val = eth_ucy_datasets(eth_ucy_root, "eth", model_cfg, TrainConfig())
    train, val = eth_ucy_datasets(eth_ucy_root, "eth", model_cfg,
                                  TrainConfig(time_scales=(1.0, 5 / 3), val_time_scale=5 / 3))
    # the originals plus copies with 60% as many steps (so fewer, but still many, windows)
    assert len(base_train) + 0.4 * len(base_train) < len(train) < 2 * len(base_train)
    assert 0.3 * len(base_val) < len(val) < 0.7 * len(base_val)
    assert {ix.rec.meta.get("time_stretch") for ix in val.indices} == {5 / 3}
    with pytest.raises(ValueError, match="time_scales"):
        TrainConfig(time_scales=(1.0, -1.0))


def test_eth_ucy_datasets_carry_the_models_scene_memory(eth_ucy_root):
    """A model with a scene memory trains and validates on windows that carry it (train windows through the
    augmentation); a model without one gets none."""
    from hstorch.models.hst import PRESETS
    from hstorch.train.data import eth_ucy_datasets

    base = PRESETS["eth_ucy"].replace(anchor="velocity")
    cfg = base.replace(scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"), scene_memory=0.5,
                       scene_memory_points=64)
    train_set, val_set = eth_ucy_datasets(eth_ucy_root, "hotel", cfg, TrainConfig())
    for ds in (train_set, val_set):
        assert ds.spec.memory_cell == 0.5 and ds.spec.memory_points == 64
        pts = [ds[i].scene_points for i in range(len(ds) - 5, len(ds))]  # late windows: a past to remember
        assert all(p is not None and p.shape[1] == 2 for p in pts) and max(len(p) for p in pts) == 64
    plain, _ = eth_ucy_datasets(eth_ucy_root, "hotel", base, TrainConfig())
    assert plain.spec.memory_cell == 0 and plain[len(plain) - 1].scene_points is None


def test_a_file_that_is_not_safetensors_is_named(tmp_path):
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"not a model" * 8)
    with pytest.raises(ValueError, match=r"model.safetensors: not a safetensors model file"):
        load_model(bad)
    with pytest.raises(ValueError, match="not a safetensors model file"):
        load_model(tmp_path)  # the folder holding it


def test_validation_files_of_another_rate_are_cut_on_the_training_step(files, tmp_path):
    """Train on 0.4 s files, validate on a 0.2 s one: the validation windows are 0.4 s windows of it (it
    was chosen on 0.2 s windows, whose 20 steps span half the time)."""
    from hstorch.data.readers import read_recording
    from hstorch.data.resample import to_grid
    from hstorch.models.hst.config import PRESETS
    from hstorch.train.data import table_datasets

    fine = tmp_path / "val_02.parquet"
    to_grid(read_recording(files["val"][0]), 0.2).to_parquet(fine)
    m = HumanSceneTransformer(PRESETS["eth_ucy"].replace(hidden=16, ff=16, num_modes=2))
    train_set, val_set = table_datasets(files["train"], [str(fine)], m.cfg, TrainConfig(max_agents=6))
    assert train_set.dt == pytest.approx(0.4) and val_set.dt == pytest.approx(0.4)
    _, same = table_datasets(files["train"], files["val"], m.cfg, TrainConfig(max_agents=6))
    assert len(val_set) == len(same)


def with_keypoints(src: str, dest: Path, every: int = 3) -> str:
    """The log ``src`` with keypoints (each of them 0.1 m off the origin) at every ``every``-th row."""
    import numpy as np

    from hstorch.data.schema import KEYPOINT_COLUMNS, Recording

    rec = Recording.from_parquet(src)
    kp = np.where(np.arange(len(rec.tracks)) % every == 0, 0.1, np.nan).astype(np.float32)
    tracks = pd.concat([rec.tracks.drop(columns=[c for c in KEYPOINT_COLUMNS if c in rec.tracks]),
                        pd.DataFrame({c: kp for c in KEYPOINT_COLUMNS}, index=rec.tracks.index)], axis=1)
    Recording(tracks, dt=rec.dt).to_parquet(dest)
    return str(dest)


def test_a_model_that_reads_keypoints_warns_when_the_training_data_hold_none(files, tmp_path, caplog):
    """Its keypoint layers stay as initialised; keypoints given to it later (a robot's hst pose) fed it noise."""
    kp_args = ["--set", 'features=["position","keypoints"]']
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        assert main(train_args(files, tmp_path / "run", 1) + kp_args) == 0
    assert "reads keypoints (features ['position', 'keypoints']) but the training recordings hold none" in caplog.text
    assert """--set 'features=["position"]'""" in caplog.text
    caplog.clear()
    with_kp = with_keypoints(files["train"][0], tmp_path / "kp.parquet")
    args = train_args({**files, "train": [with_kp, files["train"][1]]}, tmp_path / "run2", 1) + kp_args
    with caplog.at_level("WARNING", logger="hstorch.train.trainer"):
        assert main(args) == 0
        assert main(train_args(files, tmp_path / "run3", 1)) == 0  # positions only: nothing to say
    assert "training recordings hold none" not in caplog.text


def test_pose_after_steps_trains_on_positions_alone_first(files, tmp_path):
    """Before step K the keypoints never reach the loss: the keypoint layers stay as initialised while the
    rest learns; from step K on they learn too. Bad values are refused, naming the field."""
    with_kp = with_keypoints(files["train"][0], tmp_path / "kp.parquet", every=1)

    def trained(after: int) -> tuple[dict, dict]:
        run = tmp_path / f"after{after}"
        assert main(train_args({**files, "train": [with_kp]}, run, 2) + [
            "--set", 'features=["position","keypoints"]', "--set", f"pose_after_steps={after}"]) == 0
        f = resolve_checkpoint(run / "checkpoints" / "latest")
        torch.manual_seed(TrainConfig().seed)  # the trainer's initialisation
        start = HumanSceneTransformer(read_model_config(f)).state_dict()
        return load_file(str(f)), start

    def changed(now: dict, start: dict, part: str) -> bool:
        keys = [k for k in now if part in k]
        assert keys, part
        return any(not torch.equal(now[k], start[k]) for k in keys)

    now, start = trained(2)
    assert not changed(now, start, "features.keypoints.") and changed(now, start, "features.position.")
    now, start = trained(1)  # the second step reads the keypoints
    assert changed(now, start, "features.keypoints.")
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="pose_after_steps"):
            TrainConfig(pose_after_steps=bad)
