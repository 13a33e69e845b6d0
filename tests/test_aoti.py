"""The AOTInductor package (``hst export --format aoti``): one build of a tiny model, checked against eager."""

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

    eager, fast = Predictor(model, dt=0.4), Predictor.from_aoti(path)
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
