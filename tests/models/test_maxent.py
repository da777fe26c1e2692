"""The sampled MaxEnt likelihood of a linear reward on feature counts: by hand, and its
Hessian against autograd."""

from __future__ import annotations

import math

import pytest
import torch

from seqil.models.maxent import sampled_counts_hessian, sampled_counts_nll, sampled_log_partition


def test_the_sampled_counts_nll_by_hand() -> None:
    """One source, one sample (counts [1, 0], log q = −1) and its demonstration (counts
    [0, 2], log q = −2), θ = [1, 0.5]: log Ẑ = log ½(e^{1+1} + e^{1+2}), NLL = log Ẑ − 1."""
    theta = torch.tensor([1.0, 0.5])
    expert = torch.tensor([[0.0, 2.0]])
    samples, log_q = torch.tensor([[[1.0, 0.0]]]), torch.tensor([[-1.0]])
    nll = sampled_counts_nll(theta, expert, samples, log_q, torch.tensor([-2.0]))
    assert float(nll) == pytest.approx(math.log((math.exp(2) + math.exp(3)) / 2) - 1.0)
    # The Hessian: the 2-point weighted covariance w(1 − w)(μ_1 − μ_D)(μ_1 − μ_D)ᵀ.
    w = math.exp(2) / (math.exp(2) + math.exp(3))
    hessian = sampled_counts_hessian(theta, expert, samples, log_q, torch.tensor([-2.0]))
    diff = torch.tensor([1.0, -2.0], dtype=torch.float64)
    assert torch.allclose(hessian, w * (1 - w) * torch.outer(diff, diff))


def test_the_sampled_counts_hessian_is_the_nll_s_and_positive_semidefinite() -> None:
    g = torch.Generator().manual_seed(3)
    n, k, p = 5, 4, 3
    expert, samples = torch.randn(n, p, generator=g), torch.randn(n, k, p, generator=g)
    log_q, expert_q = -torch.rand(n, k, generator=g) * 3, -torch.rand(n, generator=g) * 3
    theta = torch.randn(p, generator=g, dtype=torch.float64)
    by_autograd = torch.autograd.functional.hessian(
        lambda t: sampled_counts_nll(t, expert, samples, log_q, expert_q), theta
    )
    closed = sampled_counts_hessian(theta, expert, samples, log_q, expert_q)
    assert torch.allclose(closed, by_autograd, atol=1e-10)
    assert float(torch.linalg.eigvalsh(closed).min()) > -1e-12


def test_the_log_partition_estimate_of_equal_weights_is_their_log_weight():
    assert float(sampled_log_partition(torch.full((1, 4), 2.0))[0]) == pytest.approx(2.0)
