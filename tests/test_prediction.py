import math

import pytest
import torch

from hstorch.prediction import Prediction


def random_prediction(B=2, A=3, F=4, M=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(B, A, F, M, 2, generator=g, dtype=torch.float64)
    raw = torch.randn(B, A, F, M, 2, 2, generator=g, dtype=torch.float64)
    tril = torch.tril(raw)
    tril.diagonal(dim1=-2, dim2=-1).copy_(raw.diagonal(dim1=-2, dim2=-1).exp())
    return Prediction(means, tril, torch.randn(B, M, generator=g, dtype=torch.float64))


def test_shapes_and_distribution():
    p = random_prediction()
    d = p.distribution()
    assert d.batch_shape == (2, 3, 4) and d.event_shape == (2,)
    assert p.most_likely().shape == (2, 3, 4, 2)
    torch.testing.assert_close(p.probs.sum(-1), torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(d.mean, (p.probs[:, None, None, :, None] * p.means).sum(3))
    with pytest.raises(ValueError, match="inconsistent"):
        Prediction(p.means, p.scale_tril[:, :1], p.logits)


def test_samples_follow_one_mode_per_scene():
    p = random_prediction()
    tiny = Prediction(p.means, p.scale_tril * 1e-9, p.logits)
    s = tiny.sample(50, generator=torch.Generator().manual_seed(1))
    assert s.shape == (50, 2, 3, 4, 2)
    for n in range(50):
        for b in range(2):
            d = (s[n, b, :, :, None] - p.means[b]).norm(dim=-1).amax(dim=(0, 1))  # [M]
            assert d.min() < 1e-6  # every agent and step follow the same mode


def test_transformed_rotates_means_and_covariances():
    p = random_prediction()
    a = 0.7
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    t = torch.tensor([1.0, -2.0], dtype=torch.float64)
    q = p.transformed(R, t)
    torch.testing.assert_close(q.means, p.means @ R.T + t)
    torch.testing.assert_close(q.covariance, R @ p.covariance @ R.T)
    x = torch.randn(2, 3, 4, 2, dtype=torch.float64)
    torch.testing.assert_close(q.distribution().log_prob(x @ R.T + t), p.distribution().log_prob(x))
