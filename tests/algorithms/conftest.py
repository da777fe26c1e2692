"""Shared checks of the learners' tests."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from seqil.algorithms.losses import cost_sensitive_loss, soft_cross_entropy, soft_targets


def _fused_equals_dense(
    logits: torch.Tensor,
    ref_tokens: torch.Tensor,
    ref_costs: torch.Tensor,
    other: torch.Tensor,
    eos_cost: torch.Tensor,
    eos: int,
    tau: float,
    positions: torch.Tensor,
    allowed: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Assert the fused cost-sensitive loss equals the dense soft cross-entropy in value and
    in gradient (its hand-written backward π − p against autograd); returns the dense
    targets (zeroed at untrained positions) and the fused loss's logits gradient."""
    vocab = logits.shape[-1]
    targets = soft_targets(ref_tokens, ref_costs, other, eos_cost, vocab, eos, tau, allowed)
    targets = targets * positions[..., None]
    dense_logits = logits.clone().requires_grad_(True)
    dense = soft_cross_entropy(dense_logits, targets)
    fast_logits = logits.clone().requires_grad_(True)
    fast = cost_sensitive_loss(
        fast_logits, ref_tokens, ref_costs, other, eos_cost, eos, tau, positions, allowed
    )
    assert torch.allclose(dense, fast, atol=1e-5), (tau, dense, fast)
    (2.0 * dense).backward()
    (2.0 * fast).backward()
    assert torch.allclose(dense_logits.grad, fast_logits.grad, atol=1e-6), tau
    return targets, fast_logits.grad


@pytest.fixture
def fused_equals_dense() -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
    return _fused_equals_dense


def _same_update(new: tuple, old: tuple) -> None:
    """Two RL updates agree: (sampled tokens, loss, parameter gradients) of each."""
    (tokens, loss, grads), (old_tokens, old_loss, old_grads) = new, old
    assert torch.equal(tokens, old_tokens)
    torch.testing.assert_close(loss, old_loss)
    assert len(grads) == len(old_grads) > 0
    for grad, old_grad in zip(grads, old_grads, strict=True):
        torch.testing.assert_close(grad, old_grad)


@pytest.fixture
def same_update() -> Callable[[tuple, tuple], None]:
    return _same_update
