"""The AOTInductor package (``hst export --format aoti``): one build of a tiny model, checked against eager."""

import io
import math
import subprocess

import numpy as np
import pytest
import torch
from test_export import STEP_SCALES, TINY_KP, inputs, reference, tiny

from hstorch.deploy import TensorForecaster


@pytest.fixture(scope="module")
def aoti_package(tmp_path_factory):
    """One AOTInductor build of a tiny model with keypoints, head yaw and a covariance scale per future step
    (about a minute on 2 cores)."""
    from hstorch.deploy import export_aoti

    model = tiny(TINY_KP.replace(cov_scale=STEP_SCALES))
    return model, export_aoti(model, tmp_path_factory.mktemp("aoti") / "hst.pt2", dt=0.4)


def test_aoti_package_matches_eager_at_any_agent_count(aoti_package):
    from hstorch.deploy import AOTIForecaster

    model, path = aoti_package
    compiled = AOTIForecaster(path)
    assert compiled.cfg == model.cfg and compiled.dt == 0.4 and compiled.num_modes == 3
    assert compiled.input_names == ["history", "keypoints", "head_yaw"]
    assert compiled.max_agents == 1024
    too_many = [torch.zeros(1, 1025, 8, *tail) for tail in ((2,), (33, 3), (1,))]
    with pytest.raises(ValueError, match="at most 1024 agents"):
        compiled(*too_many)
    wrapper = TensorForecaster(model)
    for B, A in [(1, 1), (1, 4), (2, 9), (1, 33)]:
        x = inputs(wrapper, B, A, seed=A)
        got = [t.numpy() for t in compiled(*x)]
        for g, r in zip(got, reference(wrapper, x), strict=True):
            assert g.shape == r.shape
            np.testing.assert_allclose(g, r, atol=1e-4)


def test_aoti_forecaster_and_predictor_equal_the_model(aoti_package):
    from hstorch.data.dataset import SceneBatch
    from hstorch.deploy import AOTIForecaster, Predictor

    model, path = aoti_package
    compiled = AOTIForecaster(path)
    g = torch.Generator().manual_seed(3)
    H = 5  # shorter than the model's 8 steps: padded as missing, like the model does
    pos = torch.randn(1, 4, H + 12, 2, generator=g).cumsum(2) * 0.4
    kp = torch.randn(1, 4, H + 12, 33, 3, generator=g) * 0.2
    batch = SceneBatch(pos, torch.ones(1, 4, dtype=torch.bool), num_hist=H, dt=0.4, keypoints=kp)
    a, b = model.forecast(batch), compiled.forecast(batch)
    for x, y in ((a.means, b.means), (a.scale_tril, b.scale_tril), (a.logits, b.logits)):
        torch.testing.assert_close(y, x, atol=1e-4, rtol=1e-4)

    eager, fast = Predictor(model, dt=0.4), Predictor(path)  # the constructor takes a .pt2 path as from_aoti
    assert isinstance(fast.model, AOTIForecaster)
    for k in range(6):
        dets = {i: {"position": (0.3 * k + i, 0.1 * k * i)} for i in range(3 if k < 4 else 2)}
        eager.update(0.4 * k, dets)
        fast.update(0.4 * k, dets)
    fe, ff = eager.predict(), fast.predict()
    assert fe.track_ids == ff.track_ids
    np.testing.assert_allclose(ff.means, fe.means, atol=1e-4)
    np.testing.assert_allclose(ff.weights, fe.weights, atol=1e-5)
    # a second package for crowds (here the same one): the predictor switches by the scene's size
    both = Predictor.from_aoti(path, crowd_path=path, crowd_from=3)
    assert both.dt == 0.4 and both.model.crowd_from == 3
    for k in range(6):
        both.update(0.4 * k, {i: {"position": (0.3 * k + i, 0.1 * k * i)} for i in range(3 if k < 4 else 2)})
    np.testing.assert_allclose(both.predict().means, fe.means, atol=1e-4)


def test_replay_runs_the_compiled_package(aoti_package, tmp_path, capsys):
    """`hst replay --aoti PKG` replays what the robot runs: the same predictions as the eager model."""
    import pandas as pd

    from hstorch.cli import main
    from hstorch.data.synthetic import make_demo_recording
    from hstorch.deploy import Predictor
    from hstorch.deploy.replay import replay

    model, path = aoti_package
    rec = make_demo_recording(num_agents=3, num_steps=12, seed=4)
    rec.to_parquet(tmp_path / "rec.parquet")
    assert main(["replay", "--recording", str(tmp_path / "rec.parquet"), "--aoti", str(path), "--out",
                 str(tmp_path / "fast"), "--gif-frames", "0"]) == 0
    assert "model dt 0.4 s" in capsys.readouterr().out
    eager = replay(rec, Predictor(model, dt=0.4), tmp_path / "eager", gif_frames=0, progress=False)
    a, b = pd.read_parquet(eager.predictions), pd.read_parquet(tmp_path / "fast" / "predictions.parquet")
    pd.testing.assert_frame_equal(a.drop(columns=["mean_x", "mean_y", "cov_xx", "cov_xy", "cov_yy", "weight"]),
                                  b.drop(columns=["mean_x", "mean_y", "cov_xx", "cov_xy", "cov_yy", "weight"]))
    np.testing.assert_allclose(b[["mean_x", "mean_y"]].to_numpy(), a[["mean_x", "mean_y"]].to_numpy(), atol=1e-4)
    np.testing.assert_allclose(b["weight"].to_numpy(), a["weight"].to_numpy(), atol=1e-5)
    with pytest.raises(SystemExit, match="exactly one of"):
        main(["replay", "--recording", str(tmp_path / "rec.parquet"), "--aoti", str(path), "--pretrained",
              "eth_ucy-zara1", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="hst replay --aoti: .*none.pt2"):
        main(["replay", "--recording", str(tmp_path / "rec.parquet"), "--aoti", str(tmp_path / "none.pt2"),
              "--out", str(tmp_path / "y")])


def test_aoti_bad_files_fail_clearly(tmp_path):
    from hstorch.deploy import AOTIForecaster

    with pytest.raises(FileNotFoundError, match="hst export --format aoti"):
        AOTIForecaster(tmp_path / "none.pt2")
    junk = tmp_path / "junk.pt2"
    junk.write_bytes(b"not a package")
    with pytest.raises(ValueError, match="junk.pt2: not a loadable AOTInductor package"):
        AOTIForecaster(junk)


def test_aoti_export_refuses_an_example_count_it_cannot_trace(tmp_path):
    from hstorch.deploy import export_aoti

    for n, limit in [(1, 1024), (9, 8)]:  # a size-1 axis would be fixed; more than the package accepts
        with pytest.raises(ValueError, match="example_agents"):
            export_aoti(tiny(TINY_KP), tmp_path / "x.pt2", max_agents=limit, example_agents=n)
    assert not (tmp_path / "x.pt2").exists()


@pytest.fixture(scope="module")
def cpp_forecast(tmp_path_factory):
    """examples/cpp built with its CMakeLists against this environment's libtorch (about 15 s)."""
    import shutil
    from pathlib import Path

    if shutil.which("cmake") is None:
        pytest.skip("no cmake on this machine: the C++ example is not built")
    source = Path(__file__).parents[1] / "examples" / "cpp"
    build = tmp_path_factory.mktemp("cpp")
    prefix = f"-DCMAKE_PREFIX_PATH={torch.utils.cmake_prefix_path}"
    subprocess.run(["cmake", "-S", str(source), "-B", str(build), prefix], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(build)], check=True, capture_output=True)
    return build / "forecast"


def _history_csv(path, history, keypoints, head_yaw, names, older_row=True):
    """The example's input: a row per agent and step (0 = now), empty where a position is missing."""
    H = history.shape[2]
    header = ["agent", "step", "x", "y", "head_yaw", *[f"k{k}" for k in range(99)]]
    lines = [",".join(header)]
    for a, name in enumerate(names):
        for s in range(H):
            if a == 1 and s == 2:
                continue  # a step without a row: missing too
            x, y = history[0, a, s].tolist()
            kp = keypoints[0, a, s].reshape(-1).tolist()
            fields = ["" if math.isnan(x) else repr(x), "" if math.isnan(y) else repr(y),
                      repr(head_yaw[0, a, s, 0].item()), *["nan" if math.isnan(v) else repr(v) for v in kp]]
            lines.append(",".join([name, str(s - H + 1), *fields]))
    if older_row:
        lines.append(",".join([names[0], str(-H), "9.0", "9.0", "0.0", *["0.0"] * 99]))  # before the history
    path.write_text("\n".join(lines) + "\n")


def test_cpp_example_forecasts_as_pytorch(aoti_package, cpp_forecast, tmp_path):
    """examples/cpp/forecast (hst_forecaster.hpp) on the package: the same means, covariances and mode
    weights as the model in PyTorch (1e-4), keypoints and head yaw passed in their places."""
    import pandas as pd

    model, path = aoti_package
    wrapper = TensorForecaster(model)
    history, keypoints, head_yaw = inputs(wrapper, 1, 4, seed=5)
    history[0, 1, 2] = keypoints[0, 1, 2] = head_yaw[0, 1, 2] = math.nan  # the step the file has no row for
    names = ["ann", "bob", "7", "cy"]
    _history_csv(tmp_path / "h.csv", history, keypoints, head_yaw, names)
    run = subprocess.run([str(cpp_forecast), str(path), str(tmp_path / "h.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "left out 1 rows older than step -7" in run.stderr
    got = pd.read_csv(io.StringIO(run.stdout), dtype={"agent": str})
    means, tril, logits = reference(wrapper, (history, keypoints, head_yaw))
    A, F, M = 4, model.cfg.num_future, model.cfg.num_modes
    assert len(got) == A * M * F and list(got["agent"].unique()) == names
    got = got.sort_values(["agent", "mode", "step"], key=lambda c: c.map(names.index) if c.name == "agent" else c)
    cpp_means = got[["x", "y"]].to_numpy().reshape(A, M, F, 2).transpose(0, 2, 1, 3)
    np.testing.assert_allclose(cpp_means, means[0], atol=1e-4)
    cov = tril[0] @ np.swapaxes(tril[0], -1, -2)  # [A, F, M, 2, 2]
    cpp_cov = got[["sxx", "sxy", "syy"]].to_numpy().reshape(A, M, F, 3).transpose(0, 2, 1, 3)
    want = np.stack([cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]], -1)
    assert np.abs(want[..., 1]).min() > 1e-4  # the covariances' sizes: a swapped term shows
    np.testing.assert_allclose(cpp_cov, want, atol=1e-6, rtol=1e-3)
    weights = np.exp(logits[0] - logits[0].max())
    np.testing.assert_allclose(got.groupby("mode")["weight"].first().to_numpy(), weights / weights.sum(), atol=1e-6)

    # without the keypoint and head-yaw columns: both unseen, as NaN in PyTorch
    _history_csv(tmp_path / "p.csv", history, keypoints, head_yaw, names, older_row=False)
    table = pd.read_csv(tmp_path / "p.csv", dtype={"agent": str})[["agent", "step", "x", "y"]]
    table.to_csv(tmp_path / "p.csv", index=False)
    run = subprocess.run([str(cpp_forecast), str(path), str(tmp_path / "p.csv")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    got = pd.read_csv(io.StringIO(run.stdout), dtype={"agent": str})
    unseen = reference(wrapper, (history, torch.full_like(keypoints, math.nan), torch.full_like(head_yaw, math.nan)))
    first = got[(got["agent"] == "ann") & (got["mode"] == 0)][["x", "y"]].to_numpy()
    np.testing.assert_allclose(first, unseen[0][0, 0, :, 0], atol=1e-4)

    # the same file as a spreadsheet on Windows may save it: a byte order mark, \r\n, spaces after commas
    text = (tmp_path / "p.csv").read_text().replace(",", ", ").replace("\n", "\r\n")
    (tmp_path / "w.csv").write_bytes(b"\xef\xbb\xbf" + text.encode())
    again = subprocess.run([str(cpp_forecast), str(path), str(tmp_path / "w.csv")], capture_output=True, text=True)
    assert again.returncode == 0 and again.stdout == run.stdout, again.stderr


@pytest.mark.parametrize("text, message", [
    ("agent,step,x\na,0,1\n", "h.csv:1: no column 'y' in the header"),
    ("agent,step,x,y\na,0,1,2\na,-1,1,zz\n", "h.csv:3: y: 'zz' is not a number"),
    ("agent,step,x,y\na,0,1,2\na,0,1,2\n", "h.csv:3: a second row for agent a at step 0"),
    ("agent,step,x,y\na,1,1,2\n", "h.csv:2: step: '1' is not a whole number <= 0"),
    ("agent,step,x,y\na,0,1\n", "h.csv:2: 3 fields, the header has 4"),
    ("agent,step,x,y\na,0,1,\n", "h.csv:2: x and y must both be given or both missing"),
    ("agent,step,x,y\na,-30,1,2\n", "no rows within the model's 8 history steps"),
])
def test_cpp_example_names_the_line_and_column_of_bad_input(aoti_package, cpp_forecast, tmp_path, text, message):
    (tmp_path / "h.csv").write_text(text)
    run = subprocess.run([str(cpp_forecast), str(aoti_package[1]), str(tmp_path / "h.csv")], capture_output=True,
                         text=True)
    assert run.returncode == 2 and message in run.stderr and not run.stdout


def test_cpp_example_refuses_a_file_that_is_no_package(cpp_forecast, tmp_path):
    (tmp_path / "junk.pt2").write_bytes(b"not a package")
    (tmp_path / "h.csv").write_text("agent,step,x,y\na,0,1,2\n")
    run = subprocess.run([str(cpp_forecast), str(tmp_path / "junk.pt2"), str(tmp_path / "h.csv")],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "junk.pt2: not a loadable hstorch AOTInductor package" in run.stderr
