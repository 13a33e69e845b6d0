"""Motion prior (``HSTConfig.motion_prior``): the config rules, its place in the model, its fit, training."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.dataset import SceneBatch
from hstorch.data.transforms import RandomHistoryTruncation
from hstorch.data.windows import Scene
from hstorch.models.hst import PRESETS, HumanSceneTransformer
from hstorch.models.hst.head import rotate_gaussians
from hstorch.models.hst.loss import hst_loss
from hstorch.train.prior import fit_motion_prior, prior_examples

PRIOR = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity",
                                   head_frame="heading", motion_prior=True, prior_width=64)
H, F = 8, 12


def walks(B: int, A: int, seed: int) -> SceneBatch:
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(B, A, H + F, 2, generator=g).cumsum(2) * 0.3 + 2
    pos[0, -1] = math.nan  # a padding agent
    pos[-1, 0, :3] = math.nan  # a short history
    return SceneBatch(pos, torch.isfinite(pos).all(-1).any(-1), H, 0.4)


def test_config_needs_the_heading_frame_an_anchor_and_no_mode_anchors():
    for bad in ({"head_frame": "scene"}, {"anchor": "origin"}, {"mode_anchors": True}, {"prior_width": 0},
                {"prior_neighbours": -1}, {"prior_neighbours_max_seen": 7},
                {"prior_neighbours": 2, "prior_neighbours_max_seen": 0},
                {"prior_neighbours": 2, "prior_neighbours_max_seen": 9}):
        with pytest.raises(ValueError, match="prior"):
            PRIOR.replace(**bad)
    assert PRIOR.replace(anchor="last").motion_prior
    assert HumanSceneTransformer(PRIOR.replace(motion_prior=False)).prior is None


@pytest.mark.parametrize("neighbours", [0, 2], ids=["own history", "two neighbours"])
def test_a_fresh_model_predicts_the_anchor_plus_the_prior_and_training_leaves_the_prior_alone(neighbours):
    """The head's means start at zero, so a fresh model's means are the anchor plus each mode's prior
    trajectory turned out of the heading frame; a training step changes the head, never the prior."""
    torch.manual_seed(0)
    m = HumanSceneTransformer(PRIOR.replace(prior_neighbours=neighbours))
    assert not any(p.requires_grad for p in m.prior.parameters())
    b = walks(2, 4, seed=1)
    m.eval()
    with torch.no_grad():
        pred = m(b)
        motion = m.motion(b)
        direction = m.heading(b, motion=motion)
        own = m.prior(b.history(), motion[0], direction, motion[1])  # [B, A, F, M, 2]
        turned, _ = rotate_gaussians(own, torch.eye(2).expand(*own.shape[:-1], 2, 2), direction)
        want = m.anchor(b, motion=motion)[:, :, :, None] + turned
    torch.testing.assert_close(pred.means, want, atol=1e-5, rtol=1e-5)
    before = {k: v.clone() for k, v in m.prior.state_dict().items()}
    m.train()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    head_before = m.head.proj.weight.detach().clone()
    for _ in range(2):
        out = m(b)
        loss = hst_loss(out, torch.nan_to_num(b.future()), b.future_mask()).total
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert not torch.equal(m.head.proj.weight, head_before)
    for k, v in m.prior.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)


@settings(max_examples=10, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), dx=st.floats(-50, 50), dy=st.floats(-50, 50), seed=st.integers(0, 999),
       neighbours=st.sampled_from([0, 1, 4]))
def test_the_prior_turns_and_moves_with_the_scene(theta, dx, dy, seed, neighbours):
    """The prior reads each agent's history (and its neighbours) in its own heading frame: turning and
    moving the whole scene gives it the same inputs, and the model's means turn and move with the scene."""
    torch.manual_seed(seed)
    m = HumanSceneTransformer(PRIOR.replace(prior_neighbours=neighbours)).eval()
    with torch.no_grad():
        for layer in m.prior.net:  # as if fitted: a prior that bends the paths
            if isinstance(layer, torch.nn.Linear):
                layer.weight.normal_(0, 0.3)
    b = walks(1, 3, seed)
    R = torch.tensor([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    t = torch.tensor([dx, dy])
    moved = SceneBatch(b.positions @ R.T + t, b.score_mask, H, 0.4)
    x = [m.prior.inputs(s.history(), *m.motion(s)[:1], m.heading(s), m.motion(s)[1]) for s in (b, moved)]
    torch.testing.assert_close(x[1], x[0], atol=1e-4, rtol=1e-4)
    with torch.no_grad():
        ref, got = (m.prior(s.history(), m.motion(s)[0], m.heading(s), m.motion(s)[1]) for s in (b, moved))
    # float32 inputs equal to 1e-4 (positions 50 m out); the bent prior's layers of N(0, 0.3) weights and
    # width 256 amplify that about 5x each (theta=-0.5, dy=15, seed 807: 2.3e-4 m): 1e-3 m of metres-sized means
    torch.testing.assert_close(got, ref, atol=1e-3, rtol=1e-3)
    assert ref.abs().max() > 0.1  # the prior does act


def test_neighbours_are_the_nearest_others_in_the_agents_heading_frame_nearest_first():
    """Agent 0 walks north (heading frame: x north, y west); agent 1 is 3 m east of it walking west, agent 2
    is 1 m north of it standing, agent 3 30 m away and agent 4 never seen. With K = 4: agent 2, agent 1,
    agent 3 (clipped to 20 m), then zeros; they permute with the agents."""
    from hstorch.models.hst.prior import nearest_neighbours

    last = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [0.0, 1.0], [30.0, 0.0], [math.nan, math.nan]]])  # [1, 5, 2]
    vel = torch.tensor([[[0.0, 0.5], [-0.4, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    north = torch.tensor([[[0.0, 1.0]] + [[1.0, 0.0]] * 4])
    got = nearest_neighbours(last, vel, north, 4)[0, 0]  # [4, 5]
    want = torch.tensor([[1.0, 0.0, -0.5, 0.0, 1.0],  # 1 m ahead, standing: 0.5 m per step slower
                         [0.0, -3.0, -0.5, 0.4, 1.0],  # 3 m to the right (east), coming from the right
                         [0.0, -20.0, -0.5, 0.0, 1.0],  # 30 m to the right, clipped
                         [0.0, 0.0, 0.0, 0.0, 0.0]])  # nobody
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    assert nearest_neighbours(last, vel, north, 4)[0, 4].abs().sum() == 0  # the unseen agent has none
    perm = torch.tensor([3, 0, 4, 2, 1])
    torch.testing.assert_close(nearest_neighbours(last[:, perm], vel[:, perm], north[:, perm], 4),
                               nearest_neighbours(last, vel, north, 4)[:, perm], atol=0, rtol=0)
    assert nearest_neighbours(last[:, :1], vel[:, :1], north[:, :1], 2).abs().sum() == 0  # alone: zeros


def test_with_max_seen_only_agents_with_short_histories_read_their_neighbours():
    """prior_neighbours_max_seen=7: an agent seen at all 8 history steps gets the inputs (and the prior's
    trajectories) of a prior without neighbours, wherever the others are; one seen at fewer reads them."""
    torch.manual_seed(0)
    m = HumanSceneTransformer(PRIOR.replace(prior_neighbours=3, prior_neighbours_max_seen=7)).eval()
    with torch.no_grad():
        for layer in m.prior.net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.normal_(0, 0.3)
    b = walks(2, 5, seed=4)  # batch 1, agent 0 has a short history (3 of 8 steps missing)
    moved = b.positions.clone()
    moved[:, 2:] += 1.5  # the other agents elsewhere
    c = SceneBatch(moved, b.score_mask, H, 0.4)

    def prior_of(s: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        motion = m.motion(s)
        direction = m.heading(s, motion=motion)
        args = (s.history(), motion[0], direction, motion[1])
        return m.prior.inputs(*args), m.prior(*args)

    (xb, pb), (_, pc) = prior_of(b), prior_of(c)
    whole = torch.isfinite(b.history()).all(-1).all(-1)  # [B, A]
    assert whole[0, :2].all() and not whole[1, 0]
    nb = slice(3 * H, None)  # the neighbour block
    assert xb[whole][:, nb].abs().sum() == 0  # whole histories: no neighbours read
    torch.testing.assert_close(pc[0, :2], pb[0, :2], atol=0, rtol=0)  # agents 0, 1 of batch 0 do not move
    assert xb[1, 0, nb].abs().sum() > 0  # the short history reads them
    assert not torch.allclose(pc[1, 0], pb[1, 0])  # and its trajectories follow where they are


def test_the_mirror_sign_is_the_inputs_of_the_mirrored_scene():
    """The fit mirrors each example across its heading; the mirrored inputs must be those of the scene
    mirrored (so that a left turn past a neighbour on the left is as likely as a right one past one on the right)."""
    m = HumanSceneTransformer(PRIOR.replace(prior_neighbours=3))
    b = walks(2, 5, seed=3)
    flip = torch.tensor([1.0, -1.0])
    mirrored = SceneBatch(b.positions * flip, b.score_mask, H, 0.4)
    x = [m.prior.inputs(s.history(), m.motion(s)[0], m.heading(s), m.motion(s)[1]) for s in (b, mirrored)]
    assert x[0].shape[-1] == 3 * H + 5 * 3
    torch.testing.assert_close(x[1], x[0] * m.prior.mirror_sign, atol=1e-5, rtol=1e-5)


def curve(kind: str, rng: np.random.Generator) -> np.ndarray:
    """[H + F, 2]: a walk at 1 m per step whose future follows from its history: on straight ('straight'),
    on round a circle it was already turning on ('turn', 0.15 rad per step to the left), or slowing to a
    stop at the rate it was already slowing ('slow')."""
    heading, start = rng.uniform(-math.pi, math.pi), rng.uniform(-5, 5, 2)
    rate = {"straight": 0.0, "turn": 0.15, "slow": 0.0}[kind]
    speeds = np.maximum(1.0 - 0.08 * np.arange(H + F), 0.0) if kind == "slow" else np.ones(H + F)
    angles = heading + rate * np.arange(H + F)
    steps = np.stack([np.cos(angles), np.sin(angles)], -1) * speeds[:, None]
    return (start + np.cumsum(steps, 0)).astype(np.float32)


def curve_scenes(n: int, seed: int) -> list[Scene]:
    rng = np.random.default_rng(seed)
    return [Scene(curve(["straight", "turn", "slow"][i % 3], rng)[None], np.ones(1, bool), np.arange(1), H, 0.4)
            for i in range(n)]


def test_fit_learns_what_the_history_says_about_the_future():
    """With one mode, no fixed trajectory can be right for walks that go on straight, turning or slowing;
    the fitted prior, which reads the history, is right for each of them."""
    one = PRIOR.replace(num_modes=1)
    m = HumanSceneTransformer(one)
    x, y = prior_examples(m, curve_scenes(90, seed=0), windows=90, progress=False)  # [N, 3H], [N, F, 2]
    assert x.shape == (90, 3 * H) and y.shape == (90, F, 2)
    fixed = (y - y.mean(0)).norm(dim=-1).mean()  # the best single fixed trajectory's error (roughly)
    fit_motion_prior(m, curve_scenes(90, seed=0), windows=90, steps=400, batch_size=90, lr=3e-3, progress=False)
    held_out = curve_scenes(30, seed=1)
    x, y = prior_examples(m, held_out, windows=30, progress=False)
    with torch.no_grad():
        err = (m.prior.net(x).view(len(x), F, 2) - y).norm(dim=-1).mean(-1)  # [N] ADE of the one mode
    assert fixed > 1.0 and float(err.max()) < 0.25 * float(fixed)
    with pytest.raises(ValueError, match="too few"):
        fit_motion_prior(HumanSceneTransformer(PRIOR), curve_scenes(2, seed=0), windows=2, progress=False)
    with pytest.raises(ValueError, match="no motion prior"):
        fit_motion_prior(HumanSceneTransformer(PRIOR.replace(motion_prior=False)), curve_scenes(5, 0),
                         progress=False)


class Drawn(torch.utils.data.Dataset):
    """Scenes whose history is cut short at random, a new draw per epoch (as a WindowDataset's transforms)."""

    def __init__(self, scenes: list[Scene]) -> None:
        self.scenes, self.epoch, self.cut = scenes, 0, RandomHistoryTruncation()

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, i: int) -> Scene:
        return self.cut(self.scenes[i], np.random.default_rng([0, self.epoch, i]))


def test_examples_come_from_every_window_and_each_pass_draws_the_transforms_anew():
    m = HumanSceneTransformer(PRIOR)
    data = Drawn(curve_scenes(40, seed=0))
    data.set_epoch(5)
    x1, y1 = prior_examples(m, data, windows=None, progress=False)  # every window, the epoch-0 draw
    assert data.epoch == 5 and x1.shape == (40, 3 * H) and y1.shape == (40, F, 2)
    assert x1[:, 2 * H:].sum(-1).min() < H  # cut histories (the presence flags)
    x3, y3 = prior_examples(m, data, windows=None, progress=False, passes=3)
    assert data.epoch == 5 and x3.shape == (120, 3 * H)
    torch.testing.assert_close(x3[:40], x1, atol=0, rtol=0)
    assert not torch.equal(x3[40:80, 2 * H:], x1[:, 2 * H:])  # the same windows with other cuts
    assert len(prior_examples(m, data, windows=10, progress=False)[0]) == 10
    with pytest.raises(ValueError, match="set_epoch"):
        prior_examples(m, curve_scenes(5, seed=0), progress=False, passes=2)
    with pytest.raises(ValueError, match="passes"):
        prior_examples(m, data, progress=False, passes=0)


def test_the_prior_stays_float32_in_a_bf16_model():
    m = HumanSceneTransformer(PRIOR).eval()
    m.to_bfloat16()
    assert all(p.dtype == torch.float32 for p in m.prior.parameters())
    assert torch.isfinite(m(walks(1, 2, seed=0)).means).all()
