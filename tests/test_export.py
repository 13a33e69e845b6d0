import json
import math
import warnings

import numpy as np
import pytest
import torch

from hstorch.deploy import TensorForecaster, export_onnx, export_torchscript
from hstorch.models.hst import PRESETS, HumanSceneTransformer
from hstorch.models.hst.config import from_dict

TINY = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0)
TINY_KP = TINY.replace(features=["position", "keypoints", "head_yaw"])
TINY_HEADING = TINY.replace(anchor="velocity", head_frame="heading", mode_spread=0.8,
                            cov_scale=0.9)  # the shipped head, calibrated
STEP_SCALES = tuple(0.4 + 0.07 * f for f in range(12))  # a covariance scale per future step (hst calibrate)
DERIVED = ["position", "velocity", "acceleration", "track", "track_velocity"]  # all computed from the positions


def tiny(cfg) -> HumanSceneTransformer:
    torch.manual_seed(0)
    m = HumanSceneTransformer(cfg).eval()
    if m.head.mode_anchors is not None:  # as if fitted: a trajectory per mode
        m.head.mode_anchors.normal_()
    if m.distance_bias is not None:  # as if trained: the bias acts (it starts at zero)
        torch.nn.init.normal_(m.distance_bias.mix.weight)
    if m.prior is not None:  # as if trained: the head's means act too (they start at zero)
        torch.nn.init.normal_(m.head.proj.weight, std=0.1)
    return m


def inputs(wrapper: TensorForecaster, B: int, A: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Walks with missing steps, a late-appearing agent, and a padding agent when A > 2."""
    g = torch.Generator().manual_seed(seed)
    H = wrapper.model.cfg.num_hist
    history = torch.randn(B, A, H, 2, generator=g).cumsum(2) * 0.4 + 3
    history[:, 0, :4] = math.nan
    if A > 2:
        history[:, -1] = math.nan
    if A > 3:
        history[:, 2, :-1] = math.nan  # just come into view: one observed position, keypoints at it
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


@pytest.mark.parametrize("cfg", [TINY, TINY_KP, TINY.replace(features=["position", "keypoints"]), TINY_HEADING,
                                 TINY.replace(future_only_modes=True), TINY_HEADING.replace(features=DERIVED),
                                 TINY_HEADING.replace(mode_anchors=True),
                                 TINY_HEADING.replace(features=TINY_KP.features, heading_fallback="pose"),
                                 TINY.replace(norm_first=True),
                                 TINY.replace(distance_bias=True),
                                 TINY_HEADING.replace(motion_prior=True, prior_width=32),
                                 TINY_HEADING.replace(motion_prior=True, prior_width=32, prior_neighbours=4),
                                 TINY_HEADING.replace(motion_prior=True, prior_width=32, prior_neighbours=4,
                                                      prior_neighbours_max_seen=4, cov_scale=STEP_SCALES)],
                         ids=["positions", "keypoints+yaw", "keypoints (the JRDB preset's features)", "heading frame",
                              "future-only modes", "derived", "mode anchors", "heading from the pose", "pre-ln",
                              "distance bias",
                              "motion prior", "motion prior with neighbours",
                              "motion prior with neighbours for short histories, a covariance scale per step"])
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


# Each ONNX export takes about a minute on a CI core, so the options are grouped into three models (each
# option on its own is checked against eager by the TorchScript test above, which is quick).
ONNX_CASES = {
    "heading frame (from the pose where unknown), derived features, keypoints+yaw, pre-ln, distance bias, "
    "motion prior with neighbours for short histories, a covariance scale per step":
        TINY_HEADING.replace(features=[*DERIVED, "keypoints", "head_yaw"], feature_id_dim=10, norm_first=True,
                             heading_fallback="pose",
                             distance_bias=True, motion_prior=True, prior_width=32, prior_neighbours=4,
                             prior_neighbours_max_seen=4, cov_scale=STEP_SCALES),
    "the JRDB preset's features, mode anchors": TINY_HEADING.replace(features=["position", "keypoints"],
                                                                     mode_anchors=True),
    "keypoints+yaw in the scene frame, future-only modes": TINY_KP.replace(future_only_modes=True),
}


@pytest.mark.parametrize("cfg", list(ONNX_CASES.values()), ids=list(ONNX_CASES))
def test_onnx_runtime_matches_pytorch_within_1e4(cfg, tmp_path):
    ort = pytest.importorskip("onnxruntime", reason="the export extra is not installed")
    from unittest import mock

    from hstorch.models.hst.layers import MultiHeadAttention

    model = tiny(cfg)
    wrapper = TensorForecaster(model)
    # the mode attention stays one attention op in ONNX (ONNX Runtime runs the compiler forms slower)
    with mock.patch("hstorch.models.hst.layers.few_key_attention", side_effect=AssertionError("not for ONNX")), \
            warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        path = export_onnx(model, tmp_path / "build" / "hst.onnx")
    assert not [w for w in said if "axis name" in str(w.message)]  # the shared axes of several inputs are meant
    assert MultiHeadAttention.few_key_forms  # switched back on for the other exports
    assert [f.name for f in path.parent.iterdir()] == ["hst.onnx"]  # one file, the weights inside
    (tmp_path / "robot").mkdir()
    path = path.rename(tmp_path / "robot" / "hst.onnx")  # copied alone to where it runs
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map  # the model config and inputs travel in the file
    assert from_dict(json.loads(meta["hstorch_config"])) == cfg and meta["hstorch_max_agents"] == "1024"
    assert meta["hstorch_inputs"] == ",".join(wrapper.input_names) and "hstorch_dt" not in meta  # no dt given
    sizes = [meta[f"hstorch_num_{k}"] for k in ("hist", "future", "modes")]  # for callers without a JSON parser
    assert sizes == [str(cfg.num_hist), str(cfg.num_future), str(cfg.num_modes)]
    extra = [f for f in cfg.features if f in ("keypoints", "head_yaw")]  # velocity and track come from the history
    assert [i.name for i in session.get_inputs()] == ["history", *extra]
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



def test_size_switch_picks_the_build_by_agent_count():
    import copy

    from hstorch.data.dataset import SceneBatch
    from hstorch.deploy import Predictor, SizeSwitch

    few = tiny(TINY)
    crowd = copy.deepcopy(few).to_bfloat16()
    switch = SizeSwitch(few, crowd, crowd_from=10)
    assert switch.cfg == few.cfg and switch.num_modes == 3
    g = torch.Generator().manual_seed(0)
    for A, expected in ((3, few), (9, few), (10, crowd), (12, crowd)):
        pos = torch.randn(1, A, 20, 2, generator=g).cumsum(2) * 0.3
        batch = SceneBatch(pos, torch.ones(1, A, dtype=torch.bool), num_hist=8, dt=0.4)
        torch.testing.assert_close(switch.forecast(batch).means, expected.forecast(batch).means, atol=0, rtol=0)
    p = Predictor(switch, dt=0.4)
    for k in range(4):
        p.update(0.4 * k, {i: (0.3 * k + i, 0.0) for i in range(11)})
    assert np.isfinite(p.predict().means).all()
    with pytest.raises(ValueError, match="same model"):
        SizeSwitch(few, tiny(TINY.replace(num_modes=2)))
    with pytest.raises(ValueError, match="at least 2"):
        SizeSwitch(few, crowd, crowd_from=1)


def test_models_with_a_scene_encoder_are_refused_with_the_reason(tmp_path):
    cfg = PRESETS["eth_ucy"].replace(hidden=16, ff=16, num_modes=2, anchor="velocity", scene_encoder="points",
                                     layers=("fsa", "scene", "mi", "fsa", "mode"), scene_memory=0.5)
    with pytest.raises(ValueError, match="scene encoder \\('points', a scene memory\\).*Predictor.from_checkpoint"):
        export_torchscript(HumanSceneTransformer(cfg), tmp_path / "m.pt")
