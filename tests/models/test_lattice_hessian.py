"""The exact Hessian of a linear CRF's MaxEnt NLL against the feature-count covariance by
enumeration of every tag sequence (the quantity ELIRL weighs its basis with)."""

from __future__ import annotations

import itertools

import pytest
import torch

from seqil.errors import SeqilError
from seqil.models.lattice import (
    linear_crf_hessian,
    linear_crf_nll,
    linear_crf_size,
    linear_crf_terms,
    sequence_score,
)


def _setup(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    batch, steps, dim, tags = 2, 3, 2, 3
    states = torch.randn(batch, steps, dim, generator=generator, dtype=torch.float64)
    lengths = torch.tensor([3, 2])
    gold = torch.tensor([[0, 2, 1], [1, 1, 0]])
    theta = 0.5 * torch.randn(linear_crf_size(dim, tags), generator=generator,
                              dtype=torch.float64)  # fmt: skip
    return states, lengths, gold, theta, tags


def _features(theta, states, row, seq, length, tags):
    """μ(y): ∂R_θ(y)/∂θ (R is linear in θ, so its gradient is the feature counts)."""
    flat = theta.clone().requires_grad_(True)
    unary, transitions, start, end = linear_crf_terms(flat, states[row : row + 1], tags)
    padded = torch.tensor([list(seq) + [0] * (states.shape[1] - length)])
    score = sequence_score(padded, unary, transitions, start, end, torch.tensor([length]))
    (grad,) = torch.autograd.grad(score.sum(), flat)
    return grad, float(score.detach())


def _enumerate(theta, states, row, length, tags):
    """(μ of every tag sequence of the row's length [N, d], their p_θ [N])."""
    feats, scores = [], []
    for seq in itertools.product(range(tags), repeat=length):
        f, s = _features(theta, states, row, seq, length, tags)
        feats.append(f)
        scores.append(s)
    return torch.stack(feats), torch.softmax(torch.tensor(scores, dtype=torch.float64), dim=0)


def test_hessian_is_the_mean_feature_covariance_by_enumeration():
    states, lengths, gold, theta, tags = _setup()
    expected = torch.zeros(theta.shape[0], theta.shape[0], dtype=torch.float64)
    for row in range(states.shape[0]):
        length = int(lengths[row])
        mu, weights = _enumerate(theta, states, row, length, tags)
        mean = (weights[:, None] * mu).sum(0)
        expected += (weights[:, None, None] * torch.einsum("ni,nj->nij", mu - mean, mu - mean)).sum(
            0
        )
    expected /= states.shape[0]
    hessian = linear_crf_hessian(theta, states, gold, lengths, tags)
    assert torch.allclose(hessian, expected, atol=1e-9)
    assert float(torch.linalg.eigvalsh(hessian).min()) > -1e-10  # positive semi-definite


def test_nll_gradient_is_expected_minus_demonstrated_counts():
    states, lengths, gold, theta, tags = _setup(1)
    flat = theta.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(linear_crf_nll(flat, states, gold, lengths, tags), flat)
    expected = torch.zeros_like(theta)
    for row in range(states.shape[0]):
        length = int(lengths[row])
        mu, weights = _enumerate(theta, states, row, length, tags)
        demo, _ = _features(theta, states, row, gold[row, :length].tolist(), length, tags)
        expected += (weights[:, None] * mu).sum(0) - demo
    assert torch.allclose(grad, expected / states.shape[0], atol=1e-10)


def test_theta_size_is_checked():
    states, lengths, gold, theta, tags = _setup()
    with pytest.raises(SeqilError, match="θ must be"):
        linear_crf_nll(theta[:-1], states, gold, lengths, tags)
