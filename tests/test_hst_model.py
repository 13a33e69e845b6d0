import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.dataset import SceneBatch
from hstorch.models.hst import ABLATIONS, PRESETS, HSTConfig, HumanSceneTransformer, load_config
from hstorch.models.hst.config import from_dict, to_dict
from hstorch.models.hst.loss import component_nll, hst_loss
from hstorch.prediction import Prediction

TINY = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0)
TINY_KP = TINY.replace(features=["position", "keypoints", "head_yaw"])
TINY_VEL = TINY.replace(features=["position", "velocity"])
DERIVED = ["position", "velocity", "acceleration", "track", "track_velocity"]  # all computed from the positions
TINY_DERIVED = TINY.replace(features=DERIVED)
ANCHORED = {"anchor": "velocity", "head_frame": "heading", "mode_anchors": True}  # each mode its own trajectory
PRIOR = {"anchor": "velocity", "head_frame": "heading", "motion_prior": True, "prior_width": 32,
         "prior_neighbours": 3}  # each agent's own fan, from its history and its three nearest neighbours


def make_batch(B=2, A=5, H=8, F=12, seed=0, keypoints=False, padding=True) -> SceneBatch:
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(B, A, H + F, 2, generator=g).cumsum(2) * 0.3 + 3
    if padding:
        pos[0, -1] = math.nan  # a padding agent
        pos[1, 1, :3] = math.nan  # a short history
    kp = yaw = None
    if keypoints:
        kp = torch.randn(B, A, H + F, 33, 3, generator=g) * 0.2
        kp[:, :, ::2] = math.nan  # keypoints at about half of the steps
        yaw = torch.rand(B, A, H + F, 1, generator=g) * 6 - 3
    score = torch.isfinite(pos).all(-1).any(-1)
    return SceneBatch(pos, score, num_hist=H, dt=0.4, keypoints=kp, head_yaw=yaw)


def model(cfg=TINY, seed=0) -> HumanSceneTransformer:
    torch.manual_seed(seed)
    m = HumanSceneTransformer(cfg).eval()
    if m.head.mode_anchors is not None:  # as if fitted: a trajectory per mode
        m.head.mode_anchors.normal_()
    if m.distance_bias is not None:  # as if trained: the bias acts (it starts at zero)
        torch.nn.init.normal_(m.distance_bias.mix.weight)
    if m.prior is not None:  # as if trained: the head's means act too (they start at zero)
        torch.nn.init.normal_(m.head.proj.weight, std=0.1)
    return m


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_shapes(name):
    cfg = PRESETS[name]
    b = make_batch(keypoints=True)
    if cfg.scene_encoder == "points":
        b.scene_points = torch.randn(2, 30, 2) * 5
        b.scene_points[0, 20:] = math.nan
    m = HumanSceneTransformer(cfg).eval()
    with torch.no_grad():
        p = m(b)
    M, F = cfg.num_modes, cfg.num_future
    assert p.means.shape == (2, 5, F, M, 2) and p.scale_tril.shape == (2, 5, F, M, 2, 2)
    assert p.logits.shape == (2, M)
    assert torch.isfinite(p.means).all() and torch.isfinite(p.scale_tril).all()
    assert (p.scale_tril[..., 0, 1] == 0).all() and (p.scale_tril.diagonal(dim1=-2, dim2=-1) > 0).all()


def test_parameter_counts_near_the_authors():
    # the authors' JRDB model has about 1.15 M parameters
    assert 1.10e6 < HumanSceneTransformer(PRESETS["jrdb"]).num_parameters() < 1.20e6


def test_grid_scene_encoder():
    cfg = TINY.replace(scene_encoder="grid", layers=["fsa", "scene", "mi", "fsa", "mode"])
    b = make_batch()
    b.grid = (torch.rand(2, 1, 32, 32) > 0.8).float()
    b.grid_origin = torch.zeros(2, 2)
    p = model(cfg)(b)
    assert torch.isfinite(p.means).all()
    with pytest.raises(ValueError, match="grid"):
        model(cfg)(make_batch())


def assert_same(p: Prediction, q: Prediction, agents=slice(None)):
    torch.testing.assert_close(p.means[:, agents], q.means[:, agents], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(p.scale_tril[:, agents], q.scale_tril[:, agents], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(p.logits, q.logits, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("cfg", [TINY_KP, TINY_KP.replace(attention="factorized"),
                                 TINY_KP.replace(interaction=False), TINY_KP.replace(future_only_modes=True),
                                 TINY_KP.replace(features=[*DERIVED, "keypoints", "head_yaw"], feature_id_dim=9),
                                 TINY_KP.replace(**ANCHORED), TINY_KP.replace(norm_first=True),
                                 TINY_KP.replace(distance_bias=True), TINY_KP.replace(**PRIOR),
                                 TINY_KP.replace(**ANCHORED, heading_fallback="pose")],
                         ids=["full", "factorized", "alone", "future-only-modes", "derived", "mode-anchors",
                              "pre-ln", "distance-bias", "motion-prior", "heading-from-pose"])
def test_hidden_and_missing_values_do_not_matter(cfg):
    m = model(cfg)
    b = make_batch(keypoints=True)
    with torch.no_grad():
        ref = m(b)
        c = make_batch(keypoints=True)
        c.positions[:, :, 8:] = torch.randn_like(c.positions[:, :, 8:]) * 100  # the hidden future
        c.keypoints[:, :, 8:] = 7.0
        c.head_yaw[:, :, 8:] = -1.0
        # a keypoint set with one missing value counts as missing: its other values must not matter
        c.keypoints[:, :, 0] = 5.0
        c.keypoints[:, :, 0, 0, 0] = math.nan
        b.keypoints[:, :, 0] = math.nan
        assert_same(ref, m(b))  # sanity: b changed only at already-missing steps
        assert_same(m(b), m(c))


def test_velocity_feature_is_each_observed_steps_displacement():
    """features 'velocity': the step from the step before, in the encoded frame, present only where both
    steps are observed (never at the first step, next to a gap or in the hidden future), and it does
    change the prediction."""
    m = model(TINY_VEL)
    b = make_batch(A=3, padding=False)
    b.positions[0, 1, 4] = math.nan  # a gap in the history
    inputs, present = m.prepare(b)[:2]
    pos, vel, ok = b.positions[:, :, :8], inputs["velocity"], present["velocity"]  # [B, A, T, 2], [B, A, T]
    expect = torch.isfinite(pos).all(-1)
    expect = torch.cat([torch.zeros_like(expect[:, :, :1]), expect[:, :, 1:] & expect[:, :, :-1]], 2)
    assert torch.equal(ok[:, :, :8], expect) and not ok[:, :, 8:].any()
    assert not ok[0, 1, 4] and not ok[0, 1, 5] and ok[0, 1, 6]
    diff = pos[:, :, 1:] - pos[:, :, :-1]
    torch.testing.assert_close(vel[:, :, 1:8][expect[:, :, 1:]], diff[expect[:, :, 1:]])
    assert (vel[~ok] == 0).all()  # zero-filled where absent
    # the same positions with the velocity token's weights changed: another prediction
    other = model(TINY_VEL)
    other.load_state_dict(m.state_dict())
    with torch.no_grad():
        other.encoder.features["velocity"].proj.weight.mul_(3)
        assert not torch.allclose(m(b).means, other(b).means, atol=1e-4)


def test_acceleration_feature_is_each_steps_change_from_the_step_before():
    """features 'acceleration': the second backward difference of the positions, in the encoded frame,
    present only where three steps in a row are observed (never at the first two steps, next to a gap
    or in the hidden future), the same for a scene moved as a whole, and it changes the prediction."""
    m = model(TINY_DERIVED)
    b = make_batch(A=3, padding=False)
    b.positions[0, 1, 4] = math.nan  # a gap in the history
    inputs, present = m.prepare(b)[:2]
    pos, acc, ok = b.positions[:, :, :8], inputs["acceleration"], present["acceleration"]
    seen = torch.isfinite(pos).all(-1)  # [B, A, 8]
    three = seen[:, :, 2:] & seen[:, :, 1:-1] & seen[:, :, :-2]
    assert torch.equal(ok[:, :, :8], torch.cat([torch.zeros_like(seen[:, :, :2]), three], 2))
    assert not ok[:, :, 8:].any() and not ok[0, 1, 4:7].any() and ok[0, 1, 7]
    expect = pos[:, :, 2:] - 2 * pos[:, :, 1:-1] + pos[:, :, :-2]
    torch.testing.assert_close(acc[:, :, 2:8][three], expect[three])
    assert (acc[~ok] == 0).all()
    c = make_batch(A=3, padding=False)
    c.positions[0, 1, 4] = math.nan
    c.positions += torch.tensor([7.0, -4.0])  # the whole scene moved: the same changes
    torch.testing.assert_close(m.prepare(c)[0]["acceleration"], acc, atol=1e-4, rtol=1e-4)
    other = model(TINY_DERIVED)
    other.load_state_dict(m.state_dict())
    with torch.no_grad():
        other.encoder.features["acceleration"].proj.weight.mul_(3)
        assert not torch.allclose(m(b).means, other(b).means, atol=1e-4)


def test_track_features_are_each_agents_own_path_in_its_heading_frame():
    """features 'track' / 'track_velocity': each observed position minus the agent's last observed one,
    and each step, turned into the agent's heading frame (x along its last observed step); present only
    where observed (the step also needs the step before); the same for an agent moved and turned alone."""
    m = model(TINY_DERIVED)
    b = make_batch(A=3, padding=False)
    b.positions[0, 1, 4] = math.nan  # a gap in the history
    inputs, present = m.prepare(b)[:2]
    pos = b.positions[:, :, :8]  # [B, A, 8, 2]
    last, step = pos[:, :, -1], pos[:, :, -1] - pos[:, :, -2]
    ux = step / step.norm(dim=-1, keepdim=True)  # heading [B, A, 2]
    uy = torch.stack([-ux[..., 1], ux[..., 0]], -1)
    rel = pos - last[:, :, None]
    expect = torch.stack([(rel * ux[:, :, None]).sum(-1), (rel * uy[:, :, None]).sum(-1)], -1)
    seen = torch.isfinite(pos).all(-1)
    assert torch.equal(present["track"][:, :, :8], seen) and not present["track"][:, :, 8:].any()
    torch.testing.assert_close(inputs["track"][:, :, :8][seen], expect[seen])
    torch.testing.assert_close(inputs["track"][:, :, 7], torch.zeros(2, 3, 2))  # the last position itself
    both = torch.cat([torch.zeros_like(seen[:, :, :1]), seen[:, :, 1:] & seen[:, :, :-1]], 2)
    assert torch.equal(present["track_velocity"][:, :, :8], both) and not present["track_velocity"][:, :, 8:].any()
    d = expect[:, :, 1:] - expect[:, :, :-1]
    torch.testing.assert_close(inputs["track_velocity"][:, :, 1:8][both[:, :, 1:]], d[both[:, :, 1:]])
    # the last step points along x: (speed, 0)
    torch.testing.assert_close(inputs["track_velocity"][:, :, 7], torch.stack([step.norm(dim=-1),
                                                                               torch.zeros(2, 3)], -1))
    # agent 0 of scene 1 moved and turned alone: its own tokens stay, the scene-frame ones do not
    c = make_batch(A=3, padding=False)
    c.positions[0, 1, 4] = math.nan
    R = _rotation(torch.tensor(1.1))
    c.positions[1, 0] = c.positions[1, 0] @ R.T + torch.tensor([4.0, -2.0])
    moved = m.prepare(c)[0]
    for name in ("track", "track_velocity"):
        torch.testing.assert_close(moved[name], inputs[name], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(moved["velocity"][1, 0], inputs["velocity"][1, 0], atol=1e-3)
    # and the tokens change the prediction
    other = model(TINY_DERIVED)
    other.load_state_dict(m.state_dict())
    with torch.no_grad():
        other.encoder.features["track"].proj.weight.mul_(3)
        assert not torch.allclose(m(b).means, other(b).means, atol=1e-4)


def test_padding_agents_do_not_change_real_agents():
    m = model()
    b = make_batch(A=4)
    bigger = SceneBatch(torch.cat([b.positions, torch.full((2, 3, 20, 2), math.nan)], 1),
                        torch.cat([b.score_mask, torch.zeros(2, 3, dtype=torch.bool)], 1), 8, 0.4)
    with torch.no_grad():
        assert_same(m(b), m(bigger), agents=slice(0, 4))


@pytest.mark.parametrize("cfg", [TINY_KP, TINY_KP.replace(attention="factorized", self_alignment=False),
                                 TINY_KP.replace(future_only_modes=True),
                                 TINY_KP.replace(features=[*DERIVED, "keypoints"]), TINY_KP.replace(**ANCHORED),
                                 TINY_KP.replace(norm_first=True), TINY_KP.replace(distance_bias=True),
                                 TINY_KP.replace(**PRIOR)],
                         ids=["hst", "scene_transformer", "future-only-modes", "derived", "mode-anchors", "pre-ln",
                              "distance-bias", "motion-prior"])
def test_agent_permutation_equivariance(cfg):
    m = model(cfg)
    b = make_batch(A=6, keypoints=True)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    pb = SceneBatch(b.positions[:, perm], b.score_mask[:, perm], 8, 0.4, keypoints=b.keypoints[:, perm],
                    head_yaw=b.head_yaw[:, perm])
    with torch.no_grad():
        p, q = m(b), m(pb)
    torch.testing.assert_close(p.means[:, perm], q.means, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(p.scale_tril[:, perm], q.scale_tril, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(p.logits, q.logits, atol=1e-4, rtol=1e-4)


def test_agents_interact_unless_ablated():
    b = make_batch(A=3)
    moved = make_batch(A=3)
    moved.positions[:, 2, :8] += 1.5  # move another agent's history
    for cfg, changes in [(TINY, True), (TINY.replace(interaction=False), False)]:
        m = model(cfg)
        with torch.no_grad():
            d = (m(b).means[1, 0] - m(moved).means[1, 0]).abs().max()
        assert (d > 1e-4) == changes, cfg.interaction


@pytest.mark.parametrize("A", [1, 60])
def test_any_agent_count(A):
    m = model()
    b = make_batch(B=1, A=A, padding=False)
    with torch.no_grad():
        p = m(b)
    assert p.means.shape[1] == A and torch.isfinite(p.means).all()


@pytest.mark.parametrize("cfg", [TINY, TINY.replace(**PRIOR)], ids=["plain", "motion prior"])
def test_any_history_length_and_history_only_batches(cfg):
    m = model(cfg)
    b = make_batch()
    short = SceneBatch(b.positions[:, :, 5:], b.score_mask, num_hist=3, dt=0.4)
    assert m.forecast(short).means.shape == (2, 5, 12, 3, 2)
    hist_only = SceneBatch(b.positions[:, :, :8], b.score_mask, num_hist=8, dt=0.4)
    assert m.forecast(hist_only).means.shape[2] == 12
    # a shorter history is the same as the full one with the early steps missing
    masked = SceneBatch(torch.cat([torch.full_like(b.positions[:, :, :5], math.nan), b.positions[:, :, 5:]], 2),
                        b.score_mask, 8, 0.4)
    assert_same(m.forecast(short), m.forecast(masked))


def test_forecast_is_eval_mode_and_keeps_the_models_mode():
    m = model(TINY.replace(dropout=0.5))
    b = make_batch()
    m.train()
    got = m.forecast(b)  # dropout off inside, training mode back afterwards
    assert m.training and all(x.training for x in m.modules())
    m.eval()
    with torch.no_grad():
        ref = m(b)
    assert_same(got, m.forecast(b))
    torch.testing.assert_close(got.means[:, :, :12], ref.means[:, :, :12])
    assert not any(x.training for x in m.modules())
    m.train()
    m.head.eval()  # a mixed state: eval inside, and each block's own mode back afterwards
    modes = [x.training for x in m.modules()]
    assert_same(got, m.forecast(b))
    assert [x.training for x in m.modules()] == modes and not m.head.training


def test_forecast_in_caller_frame_follows_translation():
    m = model()
    b = make_batch()
    shifted = SceneBatch(b.positions + torch.tensor([50.0, -20.0]), b.score_mask, 8, 0.4)
    torch.testing.assert_close(m.forecast(shifted).means, m.forecast(b).means + torch.tensor([50.0, -20.0]),
                               atol=1e-3, rtol=1e-4)


def test_model_log_prob_matches_hand_written_bivariate_normal():
    m = model()
    p = m.forecast(make_batch())
    x = torch.tensor([3.0, 2.5])
    mu, L, w = p.means[0, 0, 4], p.scale_tril[0, 0, 4], p.probs[0]  # [M, 2], [M, 2, 2], [M]
    dens = 0.0
    for k in range(len(w)):
        cov = L[k] @ L[k].T
        d = x - mu[k]
        q = d @ torch.linalg.inv(cov) @ d
        dens += w[k] * torch.exp(-0.5 * q) / (2 * math.pi * torch.sqrt(torch.linalg.det(cov)))
    lp = p.distribution().log_prob(x.expand(2, 5, 12, 2))[0, 0, 4]
    assert lp.item() == pytest.approx(math.log(dens.item()), rel=1e-4)


def test_loss_hand_case_agent_vs_scene():
    # 1 scene, 2 agents, 1 step, 2 modes, unit covariances
    gt = torch.zeros(1, 2, 1, 2)
    means = torch.tensor([[[[[0.0, 0.0], [2.0, 0.0]]], [[[3.0, 0.0], [0.0, 0.0]]]]])  # [1, 2, 1, 2, 2]
    pred = Prediction(means, torch.eye(2).expand(1, 2, 1, 2, 2, 2), torch.zeros(1, 2))
    mask = torch.ones(1, 2, 1, dtype=torch.bool)
    c = math.log(2 * math.pi)
    per_agent = hst_loss(pred, gt, mask, "agent")
    assert per_agent.modes.tolist() == [[0, 1]]
    assert per_agent.position.item() == pytest.approx(c)  # both agents exact
    assert per_agent.ce.item() == pytest.approx(math.log(2))
    joint = hst_loss(pred, gt, mask, "scene")
    assert joint.modes.tolist() == [1]  # 0.5 * (4 + 0) < 0.5 * (0 + 9)
    assert joint.position.item() == pytest.approx(c + 0.5 * 4 / 2)
    assert joint.total.item() == pytest.approx(joint.position.item() + math.log(2))
    with pytest.raises(ValueError):
        hst_loss(pred, gt, mask, "both")


def two_agent_case(requires_grad: bool = False) -> tuple[Prediction, torch.Tensor, torch.Tensor, torch.Tensor]:
    """1 scene, 2 agents, 2 steps, 2 modes, ground truth at 0; agent 0: mode 0 is close (1 m) and tight, mode
    1 farther (2 m) but wide; agent 1: mode 1 is exact at its one valid step. Returns pred, gt, mask, means."""
    gt = torch.zeros(1, 2, 2, 2)
    means = torch.zeros(1, 2, 2, 2, 2)
    means[0, 0, :, 0] = torch.tensor([1.0, 0.0])
    means[0, 0, :, 1] = torch.tensor([2.0, 0.0])
    means[0, 1, :, 0] = torch.tensor([0.0, 5.0])
    means.requires_grad_(requires_grad)
    tril = torch.eye(2).repeat(1, 2, 2, 2, 1, 1)
    tril[0, 0, :, 0] *= 0.1
    tril[0, 0, :, 1] *= 10.0
    mask = torch.ones(1, 2, 2, dtype=torch.bool)
    mask[0, 1, 1] = False
    gt[0, 1, 1] = float("nan")  # hidden ground truth never counts
    return Prediction(means, tril, torch.zeros(1, 2)), gt, mask, means


def test_loss_agent_ade_picks_the_closest_mean_not_the_widest_mode():
    pred, gt, mask, _ = two_agent_case()
    assert hst_loss(pred, gt, mask, "agent").modes.tolist() == [[1, 1]]  # NLL: the wide mode
    ade = hst_loss(pred, gt, mask, "agent_ade")
    assert ade.modes.tolist() == [[0, 1]]  # distance: the close one
    nll = component_nll(pred, gt, mask)
    assert ade.position.item() == pytest.approx((nll[0, 0, :, 0].sum() + nll[0, 1, 0, 1]).item() / 3)
    assert torch.isfinite(ade.total)


def test_loss_ce_nearest_share_mixes_the_two_targets():
    # agent 0: smallest NLL is mode 1, closest mean mode 0; agent 1: mode 1 both ways
    pred, gt, mask, _ = two_agent_case()
    pred = Prediction(pred.means, pred.scale_tril, torch.tensor([[1.0, -1.0]]))
    ce0, ce1 = math.log(1 + math.exp(-2)), math.log(1 + math.exp(2))  # CE of target 0 / 1 at logits [1, -1]
    plain = hst_loss(pred, gt, mask, "agent")
    assert plain.ce.item() == pytest.approx(ce1, abs=1e-5)
    for s in (0.25, 1.0):
        mixed = hst_loss(pred, gt, mask, "agent", ce_nearest_share=s)
        want = ((1 - s) * ce1 + s * ce0 + ce1) / 2  # agent 0 mixed, agent 1 the same target either way
        assert mixed.ce.item() == pytest.approx(want, abs=1e-5)
        assert mixed.modes.tolist() == plain.modes.tolist()  # the position term keeps the NLL's mode
        assert mixed.position.item() == pytest.approx(plain.position.item())
    with pytest.raises(ValueError, match="ce_nearest_share"):
        hst_loss(pred, gt, mask, "agent_ade", ce_nearest_share=0.5)
    with pytest.raises(ValueError, match="ce_nearest_share"):
        hst_loss(pred, gt, mask, "agent", ce_nearest_share=1.5)


def test_loss_displacement_term_is_the_chosen_means_distance():
    # the case above: agent 0 chooses mode 0 (distance 1 at both steps) by distance, mode 1 (distance 2)
    # by NLL; agent 1 chooses the exact mode 1 at its one valid step (distance 0)
    pred, gt, mask, means = two_agent_case(requires_grad=True)
    by_ade = hst_loss(pred, gt, mask, "agent_ade", ade_weight=0.5)
    assert by_ade.displacement.item() == pytest.approx((1 + 1 + 0) / 3, abs=1e-5)
    plain = hst_loss(pred, gt, mask, "agent_ade")
    assert by_ade.total.item() == pytest.approx(plain.total.item() + 0.5 * by_ade.displacement.item(), abs=1e-5)
    by_nll = hst_loss(pred, gt, mask, "agent")  # weight 0: reported, not trained
    assert by_nll.displacement.item() == pytest.approx((2 + 2 + 0) / 3, abs=1e-5)
    assert not by_nll.displacement.requires_grad and by_ade.displacement.requires_grad
    scene = hst_loss(pred, gt, mask, "scene", ade_weight=1.0)  # one mode for both agents
    d = {0: (1 + 1 + 5) / 3, 1: (2 + 2 + 0) / 3}[int(scene.modes)]
    assert scene.displacement.item() == pytest.approx(d, abs=1e-5)
    # the gradient reaches the chosen means only, and stays finite at the exact (zero-distance) step
    (g,) = torch.autograd.grad(by_ade.displacement, means)
    assert torch.isfinite(g).all()
    assert g[0, 0, :, 0].abs().sum() > 0 and g[0, 0, :, 1].abs().sum() == 0 and g[0, 1, 1].abs().sum() == 0
    assert g[0, 1, 0, 1].abs().sum() == 0  # exact: no pull


def test_loss_is_finite_for_far_ground_truth_and_masked_nan():
    m = HumanSceneTransformer(TINY).train()
    b = make_batch()
    gt = b.positions[:, :, 8:].clone()
    gt[0, 0] = 1e4  # 10 km away
    mask = torch.isfinite(gt).all(-1) & b.score_mask[..., None]
    for sel in ("agent", "scene", "agent_ade"):
        out = hst_loss(m(b), gt, mask, sel)
        out.total.backward()
        assert torch.isfinite(out.total)
        assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
        m.zero_grad()


def test_overfits_a_tiny_batch():
    torch.manual_seed(0)
    cfg = TINY.replace(num_modes=2, hidden=64, ff=64, anchor="last")
    m = HumanSceneTransformer(cfg).train()
    t = torch.arange(20.0)
    pos = torch.stack([torch.stack([0.3 * t, 0.1 * t], -1), torch.stack([5 - 0.2 * t, 1 + 0.25 * t], -1)])[None]
    b = SceneBatch(pos, torch.ones(1, 2, dtype=torch.bool), 8, 0.4)
    steps = 400
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * s / steps)))
    mask = b.future_mask()
    for _ in range(steps):
        loss = hst_loss(m(b), b.future(), mask).total
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
        opt.step()
        sched.step()
    ade = (m.forecast(b).means - b.future()[:, :, :, None]).norm(dim=-1).mean(2).amin(-1)  # [1, 2]
    assert ade.max() < 0.05, ade


def test_config_validation_and_roundtrip(tmp_path):
    with pytest.raises(ValueError, match="divisible by heads"):
        HSTConfig(hidden=30, heads=4)
    with pytest.raises(ValueError, match="unknown keys"):
        from_dict({"hidden": 64, "hiden": 3})
    with pytest.raises(ValueError, match="exactly one 'mi'"):
        HSTConfig(layers=("fsa", "fsa"))
    with pytest.raises(ValueError, match="'scene' layer"):
        HSTConfig(scene_encoder="points")
    with pytest.raises(ValueError, match="features"):
        HSTConfig(features=("keypoints",))
    with pytest.raises(ValueError, match="head_frame must be 'scene' or 'heading', got 'agent'"):
        HSTConfig(head_frame="agent")
    with pytest.raises(ValueError, match="input_frame must be 'scene' or 'canonical'"):
        HSTConfig(input_frame="agent")
    with pytest.raises(ValueError, match="turns positions only"):
        HSTConfig(input_frame="canonical")  # the JRDB default features include keypoints
    with pytest.raises(ValueError, match="mode_spread must be a positive number, got 0"):
        HSTConfig(anchor="velocity", mode_spread=0)
    with pytest.raises(ValueError, match="needs anchor='last' or 'velocity'"):
        HSTConfig(mode_spread=0.8)  # the authors' anchor: positions in the scene frame, nothing to scale about
    for bad in (0, -1.0, float("nan"), float("inf"), "1", True, (1.0,) * 11, (1.0,) * 11 + (0.0,), (1.0,) * 13):
        with pytest.raises(ValueError, match="cov_scale must be a positive number"):
            HSTConfig(cov_scale=bad)  # the JRDB preset: 12 future steps
    steps = HSTConfig(cov_scale=[0.5] * 6 + [1.5] * 6)  # a list, as JSON gives it, becomes a tuple
    assert steps.cov_scale == (0.5,) * 6 + (1.5,) * 6 and from_dict(to_dict(steps)) == steps
    assert json.loads(json.dumps(to_dict(steps)))["cov_scale"] == [0.5] * 6 + [1.5] * 6
    cfg = PRESETS["jrdb_challenge"]
    assert from_dict(to_dict(cfg)) == cfg
    f = tmp_path / "c.json"
    f.write_text('{"preset": "eth_ucy", "num_modes": 5}')
    assert load_config(f).num_modes == 5 and load_config(f).hidden == 64
    for name in ABLATIONS:
        assert isinstance(load_config("eth_ucy", ablation=name), HSTConfig)
    with pytest.raises(ValueError, match="unknown config"):
        load_config("nope")


SCENE_LAYERS = ("fsa", "scene", "mi", "fsa", "mode")


@pytest.mark.parametrize(("fields", "message"), [
    ({"hidden": 0}, "hidden must be a positive integer, got 0"),
    ({"num_modes": 2.5}, "num_modes must be a positive integer, got 2.5"),
    ({"hidden": 16, "feature_id_dim": 16}, r"hidden \(16\) must exceed feature_id_dim \(16\)"),
    ({"hidden": 66, "head_dim": 16, "scene_encoder": "points", "layers": SCENE_LAYERS}, "divisible by 4"),
    ({"dropout": 1.0}, r"dropout and attention_dropout must be in \[0, 1\), got 1.0"),
    ({"attention_dropout": -0.1}, "dropout and attention_dropout must be in"),
    ({"layers": ("fsa", "mi", "cross")}, "unknown layer kinds \\['cross'\\]"),
    ({"layers": ("mode", "mi", "fsa")}, "'mode' layers must come after 'mi'"),
    ({"scene_encoder": "points", "layers": SCENE_LAYERS, "interaction": False}, "no-interaction ablation"),
    ({"scene_encoder": "voxels", "layers": SCENE_LAYERS}, "scene_encoder must be None, 'points' or 'grid'"),
    ({"anchor": "first"}, "anchor must be 'origin', 'last' or 'velocity', got 'first'"),
    ({"scene_memory": 2}, "scene_memory gives the model scene points"),
    ({"scene_memory": -1}, "scene_memory must be >= 0"),
    ({"attention": "sparse"}, "attention must be 'full' or 'factorized'"),
    ({"distance_bias": True, "attention": "factorized"}, "distance_bias biases the full self-attention"),
    ({"features": ("position",), "feature_id_dim": 2}, r"feature_id_dim \(2\) is too small"),
    ({"min_std": 0.0}, "need 0 < min_std < max_std"),
    ({"heading_fallback": "gaze", "head_frame": "heading", "anchor": "velocity"}, "heading_fallback must be one of"),
    ({"heading_fallback": "body"}, "heading_fallback sets the heading frame .* needs head_frame='heading'"),
    ({"heading_fallback": "pose", "head_frame": "heading", "anchor": "velocity"},
     "heading_fallback='pose' reads the head_yaw of the history: add 'head_yaw' to features"),
])
def test_config_refuses_what_it_cannot_build(fields, message):
    """Every check of a config names the field and what it got (the JRDB preset's other fields)."""
    with pytest.raises(ValueError, match=f"invalid HST config: .*{message}"):
        HSTConfig(**fields)


def test_config_files_with_errors_name_the_file(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text('{"hidden": 64,')
    with pytest.raises(ValueError, match="broken.json: not valid JSON"):
        load_config(bad)
    bad.write_text('{"preset": "eth_ucyy"}')
    with pytest.raises(ValueError, match="broken.json: unknown preset 'eth_ucyy'"):
        load_config(bad)
    run = tmp_path / "config.json"  # a checkpoint's: the model under "model", the trainer's settings beside it
    run.write_text('{"model": {"preset": "eth_ucy", "num_modes": 6}, "train": {"lr": 0.001}}')
    assert load_config(run).num_modes == 6
    with pytest.raises(ValueError, match="unknown ablation 'no_pose'; choose from"):
        load_config("eth_ucy", ablation="no_pose")


def test_bf16_autocast_forward_and_backward():
    m = HumanSceneTransformer(TINY).train()
    b = make_batch()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pred = m(b)
    assert pred.means.dtype == torch.float32  # the distribution is always float32
    out = hst_loss(pred, b.future(), b.future_mask())
    out.total.backward()
    assert torch.isfinite(out.total)



@pytest.mark.parametrize("cfg", [TINY_KP, PRESETS["jrdb_challenge"].replace(hidden=32, ff=32, num_modes=2)],
                         ids=["keypoints", "points"])
def test_bf16_weights_for_inference(cfg):
    """``to_bfloat16``: bf16 weights, a float32 head and float32 sinusoid frequencies; the means stay within
    a few centimetres of the float32 ones, also a kilometre from the origin."""
    m32, m16 = model(cfg), model(cfg).to_bfloat16()
    assert m16.dtype == torch.bfloat16 and m16.head.proj.weight.dtype == torch.float32
    for (name, a), (_, b) in zip(m32.named_buffers(), m16.named_buffers(), strict=True):
        if name.endswith("freqs"):
            assert b.dtype == torch.float32 and torch.equal(a, b)
    b = make_batch(keypoints=True)
    if cfg.scene_encoder:
        b.scene_points = torch.randn(2, 40, 2) * 3 + 3
    far = SceneBatch(b.positions + 1000.0, b.score_mask, num_hist=b.num_hist, dt=b.dt, keypoints=b.keypoints,
                     head_yaw=b.head_yaw,
                     scene_points=None if b.scene_points is None else b.scene_points + 1000.0)
    ref, got, got_far = m32.forecast(b), m16.forecast(b), m16.forecast(far)
    ok = torch.isfinite(ref.means)
    assert got.means.dtype == torch.float32 and got.logits.dtype == torch.float32
    assert (got.means - ref.means)[ok].abs().max() < 0.05
    assert (got_far.means - 1000.0 - ref.means)[ok].abs().max() < 0.05

@pytest.mark.parametrize("cfg", [TINY, TINY.replace(attention="factorized"), TINY.replace(interaction=False),
                                 TINY.replace(layers=["fsa", "fsa", "mi", "mode"])],
                         ids=["full", "factorized", "alone", "mi-last"])
def test_future_only_tail_is_exact(cfg):
    """Carrying only the future tokens after the last global layer changes nothing."""
    m = model(cfg)
    b = make_batch()
    with torch.no_grad():
        fast = m(b)
        m.last_global = len(m.kinds)  # never cut: every layer on every token
        slow = m(b)
    assert_same(fast, slow)


@pytest.mark.parametrize("layers", [None, ["fsa", "fsa", "scene", "mi", "fsa", "scene", "mode", "fsa", "mode"]])
def test_future_only_modes_run_the_layers_after_mi_on_the_future_steps(layers):
    """``future_only_modes``: every block after multimodality induction sees F steps, none H + F; the
    history steps reach it only through the layers before (moving another agent's history still changes
    an agent's prediction); the default model's blocks after MI see H + F steps where they need them."""
    base = TINY if layers is None else PRESETS["jrdb_challenge"].replace(hidden=32, ff=32, num_modes=2,
                                                                           features=["position"], layers=layers)
    seen: dict[bool, list[int]] = {}
    for flag in (False, True):
        m = model(base.replace(future_only_modes=flag))
        after = m.stack[m.kinds.index("mi") + 1:]
        steps: list[int] = []
        hooks = [blk.register_forward_pre_hook(lambda _mod, args, out=steps: out.append(args[0].shape[2]))
                 for blk in after]
        b, moved = make_batch(A=3), make_batch(A=3)
        moved.positions[:, 2, :8] += 1.5
        if base.scene_encoder:
            b.scene_points = moved.scene_points = torch.randn(2, 30, 2) * 3
        with torch.no_grad():
            p, q = m(b), m(moved)
        for h in hooks:
            h.remove()
        assert p.means.shape == (2, 3, 12, base.num_modes, 2) and torch.isfinite(p.means[:, :2]).all()
        assert (p.means[1, 0] - q.means[1, 0]).abs().max() > 1e-4
        seen[flag] = steps[:len(after)]
    assert set(seen[True]) == {base.num_future}
    assert seen[False][0] == base.num_steps


@pytest.mark.parametrize("anchor", ["origin", "last", "velocity"])
def test_anchor_with_a_silent_head(anchor):
    """With a zero head the means are exactly the anchor: the origin, the last position, or constant velocity."""
    from hstorch.models.baselines import constant_velocity, last_two_observed

    m = model(TINY.replace(anchor=anchor))
    torch.nn.init.zeros_(m.head.proj.weight)
    torch.nn.init.zeros_(m.head.proj.bias)
    b = make_batch()
    means = m.forecast(b).means  # [B, A, F, M, 2]
    real = b.agent_mask
    hist = b.history()
    if anchor == "velocity":
        want = constant_velocity(hist, 12)
    elif anchor == "last":
        want = last_two_observed(hist)[0][:, :, None].expand(-1, -1, 12, -1)
    else:
        last = last_two_observed(hist)[0]
        centre = torch.stack([last[i][real[i]].mean(0) for i in range(2)])  # [B, 2]
        want = centre[:, None, None].expand(-1, 5, 12, -1)
    torch.testing.assert_close(means[real], want[real][:, :, None].expand(-1, -1, 3, -1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(m.anchor(b)[real], want[real], atol=1e-5, rtol=1e-5)  # computes what it needs


def _rotation(theta: torch.Tensor) -> torch.Tensor:
    """[..., 2, 2] rotations by theta."""
    c, s = theta.cos(), theta.sin()
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def test_heading_frame_rotates_the_head_output_by_each_agents_direction():
    """Same weights, head_frame 'heading' vs 'scene': the deviation from the anchor and the covariance are
    those of the scene-frame model turned by each agent's last observed direction of travel."""
    b = make_batch()
    b.positions[0, 2, 5:8] = b.positions[0, 2, 4]  # an agent standing still: no direction, no turn
    cfg = TINY.replace(anchor="velocity")
    scene, heading = model(cfg), model(cfg.replace(head_frame="heading"))
    ps, ph = scene.forecast(b), heading.forecast(b)
    anchor = scene.anchor(b, scene.prepare(b)[4])[:, :, :, None]  # [B, A, F, 1, 2]
    hist = b.history()
    step = hist[:, :, -1] - hist[:, :, -2]  # every real agent is seen at the last two steps
    R = _rotation(torch.atan2(step[..., 1], step[..., 0]))[:, :, None, None]  # [B, A, 1, 1, 2, 2]
    real = b.agent_mask
    want = (R @ (ps.means - anchor)[..., None])[..., 0] + anchor
    torch.testing.assert_close(ph.means[real], want[real], atol=1e-5, rtol=1e-5)
    cov = lambda L: L @ L.transpose(-1, -2)  # noqa: E731
    torch.testing.assert_close(cov(ph.scale_tril)[real], (R @ cov(ps.scale_tril) @ R.transpose(-1, -2))[real],
                               atol=1e-5, rtol=1e-5)
    assert torch.equal(ph.scale_tril[..., 0, 1], torch.zeros_like(ph.scale_tril[..., 0, 1]))  # still lower-triangular
    torch.testing.assert_close(ph.means[0, 2], ps.means[0, 2])  # the standing agent keeps the scene frame
    torch.testing.assert_close(ph.logits, ps.logits)
    assert not torch.allclose(ph.means[real], ps.means[real], atol=1e-3)  # the others did turn


@pytest.mark.parametrize("cue", ["body", "head_yaw", "pose"])
def test_heading_fallback_turns_agents_without_a_velocity_by_their_last_seen_pose(cue):
    """Same weights, heading_fallback ``cue`` vs 'none': an agent seen at one step, or standing still, is
    turned by the facing of its last keypoint set in the history ('body'), its last head yaw ('head_yaw'),
    or the body where seen and the head else ('pose'); a moving agent keeps its velocity's heading, an agent
    without the cue the scene frame; the future's pose changes nothing."""
    from hstorch.pose.skeleton import walking_skeleton

    H = TINY.num_hist
    b = make_batch(A=6, keypoints=True, padding=False)
    b.keypoints[:] = math.nan
    b.head_yaw[:] = math.nan

    def skeleton(yaw: float) -> torch.Tensor:
        one = np.array([yaw])
        return torch.tensor(walking_skeleton(one, one + 0.5, one * 0, one * 0 + 1.2, one * 0 + 1.75)[0],
                            dtype=torch.float32)

    body, head = {0: 2.0, 2: -2.5, 3: 1.0}, {0: 0.3, 2: 1.5, 4: -1.0}  # agent -> yaw of its last seen cue
    b.positions[:, 0, :H - 1] = math.nan  # agent 0: one observed position, body and head seen there
    b.keypoints[:, 0, H - 1], b.head_yaw[:, 0, H - 1] = skeleton(body[0]), head[0]
    b.keypoints[:, 1, H - 1], b.head_yaw[:, 1, H - 1] = skeleton(-1.0), -1.0  # agent 1 moves: its velocity
    b.positions[:, 2, 4:H] = b.positions[:, 2, 3:4]  # agent 2 stands still; seen earlier, then a later future
    b.keypoints[:, 2, 2], b.head_yaw[:, 2, 3] = skeleton(0.0), 0.0
    b.keypoints[:, 2, 5], b.head_yaw[:, 2, 6] = skeleton(body[2]), head[2]
    b.keypoints[:, 2, H:], b.head_yaw[:, 2, H:] = skeleton(0.7), 0.7
    b.positions[:, 3, :H - 1] = math.nan  # agent 3: its body only; agent 4: its head only
    b.keypoints[:, 3, H - 1] = skeleton(body[3])
    b.positions[:, 4, :H - 1] = math.nan
    b.head_yaw[:, 4, H - 1] = head[4]
    b.positions[:, 5, :H - 1] = math.nan  # agent 5: one observed position and no cue
    cfg = TINY_KP.replace(anchor="velocity", head_frame="heading")
    plain, turned = model(cfg), model(cfg.replace(heading_fallback=cue))
    want = {"body": body, "head_yaw": head, "pose": {**head, **body}}[cue]
    step = b.history()[:, 1, -1] - b.history()[:, 1, -2]
    direction = turned.heading(b)  # [B, A, 2]
    torch.testing.assert_close(direction[:, 1], step / step.norm(dim=-1, keepdim=True))
    for a in (0, 2, 3, 4, 5):
        yaw = torch.tensor(want.get(a, 0.0))
        expect = torch.stack([yaw.cos(), yaw.sin()]).expand(2, 2)
        torch.testing.assert_close(direction[:, a], expect, atol=2e-3, rtol=0)  # the skeleton's arms swing
    torch.testing.assert_close(plain.heading(b)[:, [0, 2, 3, 4, 5]], torch.tensor([1.0, 0.0]).expand(2, 5, 2))
    pp, pt = plain.forecast(b), turned.forecast(b)
    anchor = plain.anchor(b)[:, :, :, None]  # [B, A, F, 1, 2]
    d0 = plain.heading(b)
    turn = torch.atan2(direction[..., 1], direction[..., 0]) - torch.atan2(d0[..., 1], d0[..., 0])  # [B, A]
    R = _rotation(turn)[:, :, None, None]  # [B, A, 1, 1, 2, 2]
    torch.testing.assert_close(pt.means, (R @ (pp.means - anchor)[..., None])[..., 0] + anchor, atol=1e-5, rtol=0)
    assert not torch.allclose(pt.means[:, 0], pp.means[:, 0], atol=1e-3)  # the agent that came into view turned
    torch.testing.assert_close(pt.logits, pp.logits)


@pytest.mark.parametrize("head_frame", ["scene", "heading"])
@pytest.mark.parametrize(("interaction", "features"), [(True, ["position"]), (False, ["position"]),
                                                       (True, DERIVED), (False, DERIVED)])
def test_canonical_input_frame_makes_predictions_turn_with_the_scene(head_frame, interaction, features):
    """input_frame='canonical': a scene turned by any angle (and moved) gets the same mixture, turned."""
    cfg = TINY.replace(anchor="velocity", input_frame="canonical", head_frame=head_frame, interaction=interaction,
                       features=features)
    m = model(cfg)
    b = make_batch()
    p = m.forecast(b)
    real, shift = b.agent_mask, torch.tensor([5.0, -3.0])
    cov = lambda L: L @ L.mT  # noqa: E731
    for phi in (0.7, -2.4, math.pi):
        R = _rotation(torch.tensor(phi))
        q = m.forecast(SceneBatch(b.positions @ R.T + shift, b.score_mask, num_hist=b.num_hist, dt=b.dt))
        torch.testing.assert_close(q.means[real], (p.means @ R.T + shift)[real], atol=2e-4, rtol=1e-4)
        torch.testing.assert_close(cov(q.scale_tril)[real], (R @ cov(p.scale_tril) @ R.T)[real], atol=2e-4, rtol=1e-4)
        torch.testing.assert_close(q.logits, p.logits, atol=1e-4, rtol=1e-4)
    # the scene frame's model is not rotation-equivariant: the test above can tell
    plain = model(cfg.replace(input_frame="scene"))
    R = _rotation(torch.tensor(0.7))
    q = plain.forecast(SceneBatch(b.positions @ R.T, b.score_mask, num_hist=b.num_hist, dt=b.dt))
    assert not torch.allclose(q.means[real], (plain.forecast(b).means @ R.T)[real], atol=1e-2)


@settings(max_examples=60, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), d1=st.floats(1e-2, 1e2), d2=st.floats(1e-2, 1e2),
       off=st.floats(-1e2, 1e2), mx=st.floats(-50, 50), my=st.floats(-50, 50))
def test_rotated_gaussians_are_the_cholesky_of_the_rotated_covariance(theta, d1, d2, off, mx, my):
    from hstorch.models.hst.head import rotate_gaussians

    L = torch.tensor([[d1, 0.0], [off, d2]], dtype=torch.float64).view(1, 1, 1, 1, 2, 2)
    mean = torch.tensor([mx, my], dtype=torch.float64).view(1, 1, 1, 1, 2)
    t = torch.tensor(theta, dtype=torch.float64)
    m2, L2 = rotate_gaussians(mean, L, torch.stack([t.cos(), t.sin()]).view(1, 1, 2))
    R = _rotation(t)
    torch.testing.assert_close(m2[0, 0, 0, 0], R @ mean[0, 0, 0, 0])
    # a Cholesky factor is the unique lower-triangular root with a positive diagonal. It is checked as
    # such, not against torch.linalg.cholesky of the rotated covariance: for a nearly singular one
    # (d1, d2 ~ 1e-2, off ~ 1e2) that loses l22 to cancellation, which the closed form does not
    got = L2[0, 0, 0, 0]
    cov = R @ L[0, 0, 0, 0] @ L[0, 0, 0, 0].T @ R.T
    scale = (d1 + d2 + abs(off)) ** 2
    torch.testing.assert_close(got @ got.T, cov, rtol=1e-9, atol=1e-12 * scale)
    assert got[0, 1] == 0 and got[0, 0] > 0 and got[1, 1] > 0
    torch.testing.assert_close(got[0, 0] * got[1, 1], torch.tensor(d1 * d2, dtype=torch.float64), rtol=1e-12, atol=0)


def test_byte_dropout_rate_scale_and_seeding():
    from hstorch.models.hst.layers import Dropout

    drop = Dropout(0.2).train()
    assert drop.p == 51 / 256  # rounded to a multiple of 1/256
    x = torch.ones(200_000)
    torch.manual_seed(3)
    y = drop(x)
    dropped = (y == 0).float().mean().item()
    assert abs(dropped - drop.p) < 0.005
    assert torch.allclose(y[y != 0], torch.full_like(y[y != 0], 1 / (1 - drop.p)))
    assert abs(y.mean().item() - 1.0) < 0.01  # unbiased
    torch.manual_seed(3)
    assert torch.equal(drop(x), y)  # torch's generator drives it
    assert not torch.equal(drop(x), y)
    x = torch.randn(7, 5, requires_grad=True)  # odd sizes, gradient through the kept elements only
    out = drop(x)
    out.sum().backward()
    assert torch.equal(x.grad == 0, out.detach() == 0)
    drop.eval()
    assert drop(x) is x
    assert Dropout(0.0).train()(x) is x
    with pytest.raises(ValueError, match="dropout probability"):
        Dropout(1.0)


@pytest.mark.parametrize("cfg", [TINY, TINY_KP, PRESETS["jrdb_challenge"].replace(hidden=32, ff=32)])
def test_inference_fused_projections_match_the_training_path(cfg):
    """Without autograd, q, k, v run as one stacked matmul; the result is the same, and a changed weight
    is picked up (the stacked copy is rebuilt)."""
    m = model(cfg)
    b = make_batch(keypoints=True)
    if cfg.scene_encoder:
        b.scene_points = torch.randn(2, 40, 2) * 3
    with torch.enable_grad():
        slow = m(b)
    with torch.no_grad():
        fast = m(b)
    assert_same(slow, fast)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(1.1)
        fast = m(b)
    with torch.enable_grad():
        slow = m(b)
    assert_same(slow, fast)


def test_dynamic_int8_model_runs_the_unstacked_path():
    from torch.ao.quantization import quantize_dynamic

    m = model(TINY_KP)
    q = quantize_dynamic(model(TINY_KP), {torch.nn.Linear}, dtype=torch.qint8)
    b = make_batch(keypoints=True)
    with torch.no_grad():
        ref, got = m(b), q(b)
    assert torch.isfinite(got.means).all() and (got.means - ref.means).abs().max() < 0.5


@pytest.mark.parametrize(("heads", "head_dim", "L", "S"), [(4, 32, 1, 4), (4, 8, 3, 5), (2, 16, 6, 1)])
def test_learned_query_attention_equals_plain_attention(heads, head_dim, L, S):
    """The folded form of a learned query's attention (no key or value projection of the keys) gives the
    plain attention's output and gradients, masked keys and a query with no valid key included."""
    from hstorch.models.hst.layers import MultiHeadAttention

    torch.manual_seed(0)
    att = MultiHeadAttention(32, heads, head_dim, dropout=0.0)
    query = torch.randn(L, 32, requires_grad=True)
    kv = torch.randn(7, S, 32)
    mask = torch.rand(7, 1, S) > 0.4
    mask[0] = False  # a padding row: attends to every key, stays finite
    params = [query, *att.parameters()]
    plain = att(query.expand(7, L, 32), kv, mask)
    folded = att.learned_query(query, kv, mask)
    torch.testing.assert_close(folded, plain, atol=1e-5, rtol=1e-5)
    for a, b in zip(torch.autograd.grad(plain.sum(), params), torch.autograd.grad(folded.sum(), params),
                    strict=True):
        torch.testing.assert_close(b, a, atol=1e-4, rtol=1e-4)
    att.eval()
    with torch.no_grad():  # the cached folded weights, then rebuilt after a weight change
        torch.testing.assert_close(att.learned_query(query, kv, mask), att(query.expand(7, L, 32), kv, mask),
                                   atol=1e-5, rtol=1e-5)
        att.v.weight.mul_(2)
        torch.testing.assert_close(att.learned_query(query, kv, mask), att(query.expand(7, L, 32), kv, mask),
                                   atol=1e-5, rtol=1e-5)


def test_model_is_the_same_with_learned_queries_unfolded():
    """The benchmarks' switch back to the full projections changes the work, not the prediction."""
    from hstorch.models.hst.layers import MultiHeadAttention

    m, b = model(TINY.replace(num_modes=2)), make_batch()
    folded = m(b)
    MultiHeadAttention.fold_learned_queries = False
    try:
        plain = m(b)
    finally:
        MultiHeadAttention.fold_learned_queries = True
    for x, y in ((folded.means, plain.means), (folded.scale_tril, plain.scale_tril), (folded.logits, plain.logits)):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("L", "S", "d"), [(6, 6, 32), (20, 20, 16), (3, 5, 8)])
def test_few_key_attention_forms_equal_the_flash_kernel(L, S, d):
    """The forms of the mode attention under torch.export (a broadcast multiply-and-sum for up to 8 keys,
    batched matmuls for more) give the flash kernel's output, and so does the eager form (batched matmuls,
    gradients included); with dropout on the weights it is the flash kernel."""
    from unittest import mock

    import torch.nn.functional as F

    from hstorch.models.hst.layers import few_key_attention

    torch.manual_seed(0)
    q, k, v = (torch.randn(7, 4, n, d, requires_grad=True) for n in (L, S, S))
    ref = F.scaled_dot_product_attention(q, k, v)
    with mock.patch("torch.nn.functional.scaled_dot_product_attention", side_effect=AssertionError("flash")):
        got = few_key_attention(q, k, v)
    with mock.patch("torch.nn.functional.scaled_dot_product_attention", return_value=ref) as flash:
        few_key_attention(q, k, v, dropout_p=0.1)
    assert flash.call_count == 1
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad(ref, (q, k, v), g), torch.autograd.grad(got, (q, k, v), g), strict=True):
        torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(few_key_attention(q, k, v), ref, atol=1e-5, rtol=1e-5)

    class Attend(torch.nn.Module):
        def forward(self, q, k, v):  # noqa: ANN001, ANN202
            return few_key_attention(q, k, v)

    with torch.no_grad():
        exported = torch.export.export(Attend(), (q.detach(), k.detach(), v.detach())).module()
        torch.testing.assert_close(exported(q, k, v), ref, atol=1e-5, rtol=1e-5)
        ops = {str(n.target) for n in exported.graph.nodes if n.op == "call_function"}
    flash = any("scaled_dot_product" in o for o in ops)
    assert not flash and (S <= 8) == ("aten.sum.dim_IntList" in ops), ops


def test_mode_attention_uses_the_few_key_form():
    """Only the layers across modes (a few keys, no mask) leave the flash kernel."""
    from hstorch.models.hst.layers import MultiHeadAttention

    m = model(TINY)
    few = {name for name, mod in m.named_modules() if isinstance(mod, MultiHeadAttention) and mod.few_keys}
    modes = {f"stack.{i}.layer.attn" for i, kind in enumerate(m.kinds) if kind == "mode"}
    assert few == modes and modes


def test_one_key_attention_shortcut_equals_the_softmax():
    """With one key (the mode attention of a 1-mode model) inference skips q, k and the softmax."""
    from hstorch.models.hst.layers import MultiHeadAttention

    torch.manual_seed(0)
    att = MultiHeadAttention(32, 4, 8, dropout=0.0).eval()
    x = torch.randn(9, 1, 32)
    with torch.no_grad():
        short = att(x, x)
    att.train()  # the full path (training never takes the shortcut)
    full = att(x, x)
    torch.testing.assert_close(short, full, atol=1e-6, rtol=1e-6)
    m1 = model(TINY.replace(num_modes=1))
    b = make_batch()
    with torch.no_grad():
        fast = m1(b)
    m1.stack.apply(lambda mod: mod.train() if isinstance(mod, MultiHeadAttention) else None)
    with torch.no_grad():
        slow = m1(b)  # dropout 0: train mode differs only by the shortcut
    assert_same(slow, fast)


@pytest.mark.parametrize("cfg", [TINY, TINY_KP, TINY.replace(num_modes=1),
                                 PRESETS["jrdb_challenge"].replace(hidden=32, ff=32, num_modes=2),
                                 TINY.replace(future_only_modes=True), TINY_DERIVED, TINY.replace(**ANCHORED),
                                 TINY.replace(norm_first=True), TINY.replace(**PRIOR)],
                         ids=["positions", "keypoints", "one-mode", "points", "future-only-modes", "derived",
                              "mode-anchors", "pre-ln", "motion-prior"])
@pytest.mark.parametrize("A", [1, 5])
def test_baked_copy_predicts_the_same(cfg, A):
    """``baked()``: linear layers stored transposed, attention projections stacked and folded once; the
    prediction equals the model's, for one agent or several with gaps and padding, and the model itself
    is left as it was (trainable)."""
    from hstorch.models.hst.layers import BakedLinear

    m = model(cfg)
    n_params = sum(p.numel() for p in m.parameters())
    baked = m.baked()
    assert not list(baked.parameters()) and not any(type(x) is torch.nn.Linear for x in baked.modules())
    assert any(isinstance(x, BakedLinear) for x in baked.modules())
    assert sum(p.numel() for p in m.parameters()) == n_params and not any(
        isinstance(x, BakedLinear) for x in m.modules())
    b = make_batch(A=A, keypoints=True, padding=A > 1)
    if cfg.scene_encoder:
        b.scene_points = torch.randn(2, 40, 2) * 3 + 3
    ref, got = m.forecast(b), baked.forecast(b)
    for x, y in ((ref.means, got.means), (ref.scale_tril, got.scale_tril), (ref.logits, got.logits)):
        assert torch.isfinite(y).all()
        torch.testing.assert_close(y, x, atol=1e-5, rtol=1e-5)
    # the baked copy is fixed: a change to the model afterwards is not in it
    with torch.no_grad():
        m.head.proj.weight.mul_(2)
    assert not torch.allclose(m.forecast(b).means, baked.forecast(b).means)


def test_baked_bf16_copy_keeps_the_float32_head():
    """Baked after ``to_bfloat16``: bf16 layers, the float32 head, and means as close to float32's as the
    unbaked bf16 model's (a few centimetres)."""
    m32 = model(TINY_KP)
    m16 = model(TINY_KP).to_bfloat16()
    baked = m16.baked()
    assert baked.dtype == torch.bfloat16 and baked.head.proj.weight.dtype == torch.float32
    assert baked.head.proj.weight_t.dtype == torch.float32
    b = make_batch(keypoints=True)
    ref = m32.forecast(b).means
    ok = torch.isfinite(ref)
    got = baked.forecast(b).means
    assert got.dtype == torch.float32
    assert (got - ref)[ok].abs().max() < 0.05


def test_scene_memory_config_and_the_windows_it_asks_for():
    """scene_memory needs a points encoder; model_spec cuts the windows with the model's memory (and leaves
    the spec alone for a model without one, or a baseline without a config)."""
    from hstorch.data import eth_ucy
    from hstorch.eval.runner import model_spec

    with pytest.raises(ValueError, match="scene_memory gives the model scene points"):
        TINY.replace(scene_memory=0.5)
    with pytest.raises(ValueError, match="scene_memory must be >= 0"):
        TINY.replace(scene_memory=-0.5)
    cfg = TINY.replace(scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"), scene_memory=0.5,
                       scene_memory_points=32)
    spec = model_spec(model(cfg), eth_ucy.PROTOCOL)
    assert (spec.memory_cell, spec.memory_points) == (0.5, 32)
    assert (spec.num_hist, spec.num_future, spec.score) == (8, 12, "full")
    assert model_spec(cfg, eth_ucy.PROTOCOL) == spec  # a config does as well as its model
    assert model_spec(model(TINY), eth_ucy.PROTOCOL) == eth_ucy.PROTOCOL
    assert model_spec(object(), eth_ucy.PROTOCOL) == eth_ucy.PROTOCOL


def test_distance_bias_starts_as_the_model_without_it_and_then_acts():
    """distance_bias: zero weights give exactly the model without it (same other weights); learned weights
    change the prediction, and each head's bias is its mix of exp(-d / s) over the agents' distances; it
    needs the full self-attention."""
    with pytest.raises(ValueError, match="distance_bias biases the full self-attention"):
        TINY.replace(distance_bias=True, attention="factorized")
    plain = model(TINY)
    biased = HumanSceneTransformer(TINY.replace(distance_bias=True)).eval()
    missing = biased.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing == ["distance_bias.mix.weight"] and not biased.distance_bias.mix.weight.any()
    b = make_batch()
    with torch.no_grad():
        assert_same(plain(b), biased(b))
        biased.distance_bias.mix.weight.normal_()
        assert (biased(b).means - plain(b).means).nan_to_num().abs().max() > 1e-3
        last = torch.tensor([[[0.0, 0.0], [3.0, 4.0]]])
        got = biased.distance_bias(last)  # [1, heads, 2, 2]
        w = biased.distance_bias.mix.weight  # [heads, scales]
        scales = torch.tensor(biased.distance_bias.SCALES)
        torch.testing.assert_close(got[0, :, 0, 1], w @ torch.exp(-5.0 / scales))
        torch.testing.assert_close(got[0, :, 1, 1], w.sum(1))


FLOW = TINY.replace(scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"), scene_memory=0.5,
                    scene_memory_points=8, scene_memory_flow=1.5)


def flow_batch(P: int = 8) -> SceneBatch:
    """make_batch() with a flow-field memory of P arrows per scene (the second scene's last three padding)."""
    b = make_batch()
    g = torch.Generator().manual_seed(3)
    tails = torch.randn(2, P, 2, generator=g) * 3
    heads = tails + torch.randn(2, P, 2, generator=g) * 1.5
    tails[1, -3:] = heads[1, -3:] = math.nan
    b.scene_points = torch.cat([tails, heads], 1)  # [B, 2P, 2]
    return b


def test_flow_memory_config_encoder_and_invariances():
    """scene_memory_flow needs a memory and reaches the windows; the encoder's tokens are the tails'
    sinusoids plus a learned embedding of each arrow's velocity; the arrows' heads change the prediction,
    padded arrows and the order of the arrows do not."""
    from hstorch.data import eth_ucy
    from hstorch.eval.runner import model_spec
    from hstorch.models.hst.features import sinusoidal

    with pytest.raises(ValueError, match="scene_memory_flow must be >= 0"):
        TINY.replace(scene_memory_flow=1.0)
    assert model_spec(FLOW, eth_ucy.PROTOCOL).memory_flow == 1.5
    m = model(FLOW)
    b = flow_batch()
    origin = torch.randn(2, 2)
    enc = m.scene_encoder
    tokens, mask = enc(b.scene_points, origin)  # [B, P, h], [B, P]
    tails, heads = b.scene_points.chunk(2, 1)
    assert tokens.shape == (2, 8, 32) and mask.sum() == 13 and not mask[1, -3:].any()
    with torch.no_grad():
        expect = sinusoidal(tails - origin[:, None], enc.freqs).flatten(-2) + enc.flow((heads - tails) / 1.5)
    torch.testing.assert_close(tokens[mask], expect[mask])
    with pytest.raises(ValueError, match="2P, 2"):
        enc(b.scene_points[:, :-1], origin)
    with torch.no_grad():
        ref = m(b)
        c = flow_batch()
        c.scene_points[1, 8 + 5:] = torch.tensor([2.0, -1.0])  # values at the padded arrows' heads
        assert_same(ref, m(c))
        perm = torch.tensor([4, 0, 7, 1, 6, 2, 5, 3])
        d = flow_batch()
        d.scene_points = torch.cat([d.scene_points[:, perm], d.scene_points[:, 8 + perm]], 1)
        assert_same(ref, m(d))
        e = flow_batch()
        e.scene_points[:, 8:] += 0.7  # longer arrows: another prediction
        assert (m(e).means - ref.means)[torch.isfinite(ref.means)].abs().max() > 1e-4


@pytest.mark.parametrize("head_frame", ["scene", "heading"])
def test_mode_spread_scales_the_deviations_from_the_anchor(head_frame):
    """Same weights, mode_spread 0.7 vs 1: means = anchor + 0.7 (means_1 - anchor); covariances, weights and
    the padding agent unchanged."""
    b = make_batch()
    cfg = TINY.replace(anchor="velocity", head_frame=head_frame)
    plain, narrow = model(cfg), model(cfg.replace(mode_spread=0.7))
    p1, p2 = plain.forecast(b), narrow.forecast(b)
    anchor = plain.anchor(b)[:, :, :, None]  # [B, A, F, 1, 2]
    torch.testing.assert_close(p2.means, anchor + 0.7 * (p1.means - anchor), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(p2.means, p1.means, atol=1e-3)
    torch.testing.assert_close(p2.scale_tril, p1.scale_tril)
    torch.testing.assert_close(p2.logits, p1.logits)


@pytest.mark.parametrize("head_frame", ["scene", "heading"])
def test_cov_scale_scales_every_modes_cholesky_factor(head_frame):
    """Same weights, cov_scale 0.8 vs 1: every Cholesky factor times 0.8 (covariances times 0.64); means,
    weights and the padding agent unchanged; the NLL of the truth moves."""
    from hstorch.eval.metrics import gmm_nll

    b = make_batch()
    cfg = TINY.replace(anchor="velocity", head_frame=head_frame)
    plain, tight = model(cfg), model(cfg.replace(cov_scale=0.8))
    p1, p2 = plain.forecast(b), tight.forecast(b)
    torch.testing.assert_close(p2.scale_tril, 0.8 * p1.scale_tril)
    torch.testing.assert_close(p2.covariance, 0.64 * p1.covariance)
    torch.testing.assert_close(p2.means, p1.means, equal_nan=True)
    torch.testing.assert_close(p2.logits, p1.logits)
    mask = b.future_mask()
    assert mask.any()
    assert not torch.allclose(gmm_nll(p2, b.future(), mask)[mask], gmm_nll(p1, b.future(), mask)[mask])


def test_cov_scale_per_step_scales_each_steps_cholesky_factors():
    """A cov_scale per future step: each step's Cholesky factors times its own number, the means and weights
    as with one number; the level and the per-step numbers of either form."""
    from hstorch.models.hst.config import cov_level, cov_scales

    b = make_batch()
    cfg = TINY.replace(anchor="velocity", head_frame="heading")
    per_step = tuple(0.5 + 0.1 * f for f in range(cfg.num_future))
    plain, stepped = model(cfg), model(cfg.replace(cov_scale=per_step))
    p1, p2 = plain.forecast(b), stepped.forecast(b)
    factor = torch.tensor(per_step).view(1, 1, -1, 1, 1, 1)
    torch.testing.assert_close(p2.scale_tril, factor * p1.scale_tril)
    torch.testing.assert_close(p2.means, p1.means, equal_nan=True)
    torch.testing.assert_close(p2.logits, p1.logits)
    assert cov_scales(stepped.cfg) == per_step and cov_scales(cfg.replace(cov_scale=0.8)) == (0.8,) * cfg.num_future
    assert cov_level(stepped.cfg) == pytest.approx(math.exp(np.mean(np.log(per_step))))
    assert cov_level(cfg.replace(cov_scale=0.8)) == pytest.approx(0.8)


@pytest.mark.parametrize("kv_is_q", [True, False])
def test_pre_ln_layer_keeps_the_residual_path_unnormalised(kv_is_q):
    """``norm_first``: with its attention and feed-forward outputs zeroed a pre-LN layer is the identity
    (the residual path has no LayerNorm), a post-LN one normalises."""
    from hstorch.models.hst.layers import TransformerLayer

    torch.manual_seed(0)
    q = torch.randn(3, 5, 16) * 4 + 2
    kv = q if kv_is_q else torch.randn(3, 7, 16) * 3
    pre, post = (TransformerLayer(16, 32, 2, 8, 0.0, norm_first=f).eval() for f in (True, False))
    for layer in (pre, post):
        for lin in (layer.attn.out, layer.ff[2]):
            torch.nn.init.zeros_(lin.weight)
            torch.nn.init.zeros_(lin.bias)
    with torch.no_grad():
        torch.testing.assert_close(pre(q, kv), q)
        torch.testing.assert_close(post(q, kv), torch.nn.functional.layer_norm(q, (16,)), atol=1e-5, rtol=1e-5)


def test_pre_ln_model_has_a_final_norm_and_predicts():
    m = model(TINY.replace(norm_first=True))
    assert m.final_norm is not None and model(TINY).final_norm is None
    assert all(layer.norm_first for layer in m.modules() if type(layer).__name__ == "TransformerLayer")
    with torch.no_grad():
        p = m(make_batch())
    assert torch.isfinite(p.means).all()
