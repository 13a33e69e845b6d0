import math

import numpy as np
import pytest
import torch

from hstorch.deploy import TensorForecaster, export_onnx, export_torchscript
from hstorch.models.hst import PRESETS, HumanSceneTransformer

TINY = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0)
TINY_KP = TINY.replace(features=["position", "keypoints", "head_yaw"])


def tiny(cfg) -> HumanSceneTransformer:
    torch.manual_seed(0)
    return HumanSceneTransformer(cfg).eval()


def inputs(wrapper: TensorForecaster, B: int, A: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Walks with missing steps, a late-appearing agent, and a padding agent when A > 2."""
    g = torch.Generator().manual_seed(seed)
    H = wrapper.model.cfg.num_hist
    history = torch.randn(B, A, H, 2, generator=g).cumsum(2) * 0.4 + 3
    history[:, 0, :4] = math.nan
    if A > 2:
        history[:, -1] = math.nan
    out = [history]
    if "keypoints" in wrapper.input_names:
        kp = torch.randn(B, A, H, 33, 3, generator=g) * 0.2
        kp[:, :, ::2] = math.nan
        out.append(kp)
    if "head_yaw" in wrapper.input_names:
        out.append(torch.rand(B, A, H, 1, generator=g) * 6 - 3)
    return tuple(out)


def reference(wrapper: TensorForecaster, x: tuple[torch.Tensor, ...]) -> list[np.ndarray]:
    with torch.no_grad():
        return [t.numpy() for t in wrapper(*x)]


@pytest.mark.parametrize("cfg", [TINY, TINY_KP], ids=["positions", "keypoints+yaw"])
def test_torchscript_matches_eager_at_any_agent_count(cfg, tmp_path):
    model = tiny(cfg)
    wrapper = TensorForecaster(model)
    path = export_torchscript(model, tmp_path / "hst.pt")
    loaded = torch.jit.load(str(path))
    for B, A in [(1, 1), (1, 3), (2, 11), (1, 40)]:
        x = inputs(wrapper, B, A, seed=A)
        with torch.no_grad():
            got = [t.numpy() for t in loaded(*x)]
        for g, r in zip(got, reference(wrapper, x), strict=True):
            assert g.shape == r.shape
            np.testing.assert_allclose(g, r, atol=1e-5)


@pytest.mark.parametrize("cfg", [TINY_KP, TINY.replace(features=["position", "keypoints"])],
                         ids=["keypoints+yaw", "keypoints (the JRDB preset's features)"])
def test_onnx_runtime_matches_pytorch_within_1e4(cfg, tmp_path):
    ort = pytest.importorskip("onnxruntime", reason="the export extra is not installed")
    model = tiny(cfg)
    wrapper = TensorForecaster(model)
    path = export_onnx(model, tmp_path / "hst.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["history", *cfg.features[1:]]
    assert [o.name for o in session.get_outputs()] == ["means", "scale_tril", "logits"]
    for B, A in [(1, 1), (1, 4), (3, 9), (1, 33)]:
        x = inputs(wrapper, B, A, seed=A)
        got = session.run(None, {n: t.numpy() for n, t in zip(wrapper.input_names, x, strict=True)})
        for g, r in zip(got, reference(wrapper, x), strict=True):
            assert g.shape == r.shape
            assert np.isfinite(g).all()
            np.testing.assert_allclose(g, r, atol=1e-4)


def test_exported_padding_agents_change_nothing(tmp_path):
    """Dropping the padding agent (all NaN) from the input leaves the real agents' outputs as they were."""
    model = tiny(TINY)
    loaded = torch.jit.load(str(export_torchscript(model, tmp_path / "hst.pt")))
    x = inputs(TensorForecaster(model), 1, 5, seed=0)[0]
    assert torch.isnan(x[:, -1]).all()
    with torch.no_grad():
        full, cut = loaded(x), loaded(x[:, :-1])
    torch.testing.assert_close(full[0][:, :-1], cut[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(full[2], cut[2], atol=1e-5, rtol=0)
    moved = x.clone()
    moved[:, 1, 5] += 1.0  # an observed value does matter
    with torch.no_grad():
        assert not torch.allclose(loaded(moved)[0][:, 1], full[0][:, 1])


@pytest.fixture(scope="module")
def aoti_package(tmp_path_factory):
    """One AOTInductor build of a tiny model with keypoints and head yaw (about a minute on 2 cores)."""
    from hstorch.deploy import export_aoti

    model = tiny(TINY_KP)
    return model, export_aoti(model, tmp_path_factory.mktemp("aoti") / "hst.pt2", dt=0.4)


def test_aoti_package_matches_eager_at_any_agent_count(aoti_package):
    from hstorch.deploy import AOTIForecaster

    model, path = aoti_package
    compiled = AOTIForecaster(path)
    assert compiled.cfg == model.cfg and compiled.dt == 0.4 and compiled.num_modes == 3
    assert compiled.input_names == ["history", "keypoints", "head_yaw"]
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


def test_aoti_bad_files_fail_clearly(tmp_path):
    from hstorch.deploy import AOTIForecaster

    with pytest.raises(FileNotFoundError, match="hst export --format aoti"):
        AOTIForecaster(tmp_path / "none.pt2")
    junk = tmp_path / "junk.pt2"
    junk.write_bytes(b"not a package")
    with pytest.raises(ValueError, match="junk.pt2: not a loadable AOTInductor package"):
        AOTIForecaster(junk)
