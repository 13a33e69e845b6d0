"""Mode anchors (``HSTConfig.mode_anchors``): the config rules, the head's offsets and their fit."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.dataset import SceneBatch
from hstorch.data.windows import Scene
from hstorch.models.hst import PRESETS, HumanSceneTransformer
from hstorch.train.anchors import fit_mode_anchors, heading_deviations

ANCHORED = PRESETS["eth_ucy"].replace(hidden=32, ff=32, num_modes=3, dropout=0.0, anchor="velocity",
                                      head_frame="heading", mode_anchors=True)
H, F = 8, 12


def test_config_needs_the_heading_frame_and_an_anchor():
    with pytest.raises(ValueError, match="mode_anchors"):
        ANCHORED.replace(head_frame="scene")
    with pytest.raises(ValueError, match="mode_anchors"):
        ANCHORED.replace(anchor="origin")
    assert ANCHORED.replace(anchor="last").mode_anchors
    assert HumanSceneTransformer(ANCHORED.replace(mode_anchors=False)).head.mode_anchors is None


def walk(heading: float, speed: float, turn: str, rng: np.random.Generator) -> np.ndarray:
    """[H + F, 2]: straight along ``heading`` for the history, then on ('straight'), stopped ('stop') or
    turned by 90 degrees to the left ('left') for the future, from a random start."""
    d = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([-d[1], d[0]])
    start = rng.uniform(-5, 5, 2)
    t = np.arange(H + F, dtype=float)
    pos = start + np.outer(t, d) * speed
    ahead = np.arange(1, F + 1, dtype=float)[:, None]
    last = pos[H - 1]
    if turn == "stop":
        pos[H:] = last
    elif turn == "left":
        pos[H:] = last + ahead * left * speed
    return pos.astype(np.float32)


def scenes(n: int, seed: int, outliers: int = 0) -> list[Scene]:
    """Scenes of one or two walkers at 1 m per step in random directions, each doing one of the three
    futures; ``outliers`` more scenes whose walker jumps 60 m to the side (a broken track)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n + outliers):
        agents = [walk(rng.uniform(-math.pi, math.pi), 1.0, ["straight", "stop", "left"][(i + j) % 3], rng)
                  for j in range(1 + i % 2)]
        if i >= n:
            agents[0][H:] += np.array([0.0, 60.0], dtype=np.float32)
        pos = np.stack(agents)
        out.append(Scene(pos, np.ones(len(pos), bool), np.arange(len(pos)), H, 0.4))
    return out


def test_heading_deviations_are_turned_into_each_agents_heading_frame():
    m = HumanSceneTransformer(ANCHORED)
    dev = heading_deviations(m, scenes(30, seed=0), windows=30, progress=False)  # [N, F, 2]
    assert dev.shape == (45, F, 2)
    ahead = torch.arange(1, F + 1, dtype=torch.float32)
    straight = torch.zeros(F, 2)
    stop = torch.stack([-ahead, torch.zeros(F)], -1)  # one step per step less than walking on
    left = torch.stack([-ahead, ahead], -1)  # the walk's own steps undone, the same to the left
    for d in dev:
        assert min(float((d - ref).abs().max()) for ref in (straight, stop, left)) < 1e-4


def test_fit_finds_the_three_futures_and_leaves_out_the_broken_tracks():
    m = HumanSceneTransformer(ANCHORED)
    anchors = fit_mode_anchors(m, scenes(60, seed=1, outliers=2), windows=62, progress=False)  # [F, M, 2]
    assert anchors is m.head.mode_anchors and anchors.shape == (F, 3, 2)
    final = sorted(tuple(round(v) for v in a.tolist()) for a in anchors[-1])
    assert final == [(-12, 0), (-12, 12), (0, 0)]  # stop, left, straight at the last step
    with pytest.raises(ValueError, match="too few"):
        fit_mode_anchors(m, scenes(1, seed=0), windows=1, progress=False)
    with pytest.raises(ValueError, match="no mode anchors"):
        fit_mode_anchors(HumanSceneTransformer(ANCHORED.replace(mode_anchors=False)), scenes(5, 0), progress=False)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16), spread=st.sampled_from([1.0, 0.7]))
def test_each_modes_anchor_moves_its_means_by_the_anchor_turned_with_the_agent(seed, spread):
    """The same weights with and without anchors: the means differ by each mode's anchor, turned out of
    the agent's heading frame and scaled by the mode spread; covariances and weights are unchanged."""
    torch.manual_seed(seed)
    m = HumanSceneTransformer(ANCHORED.replace(mode_spread=spread)).eval()
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(2, 4, H + F, 2, generator=g).cumsum(2) * 0.3
    pos[1, 3] = math.nan  # a padding agent
    b = SceneBatch(pos, torch.isfinite(pos).all(-1).any(-1), H, 0.4)
    with torch.no_grad():
        ref = m(b)
        m.head.mode_anchors.copy_(torch.randn(F, 3, 2, generator=g))
        got = m(b)
    c, s = m.heading(b).unbind(-1)  # [B, A]
    a = m.head.mode_anchors  # [F, M, 2]
    c, s = c[:, :, None, None], s[:, :, None, None]
    turned = torch.stack([c * a[..., 0] - s * a[..., 1], s * a[..., 0] + c * a[..., 1]], -1) * spread
    torch.testing.assert_close(got.means - ref.means, turned, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got.scale_tril, ref.scale_tril)
    torch.testing.assert_close(got.logits, ref.logits)


def test_anchors_stay_float32_in_a_bf16_model():
    m = HumanSceneTransformer(ANCHORED).eval()
    with torch.no_grad():
        m.head.mode_anchors.copy_(torch.full((F, 3, 2), 1 / 3))
    m.to_bfloat16()
    assert m.head.mode_anchors.dtype == torch.float32 and float(m.head.mode_anchors[0, 0, 0]) == pytest.approx(1 / 3)
