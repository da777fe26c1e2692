"""The soft-target losses against hand-computed values and against each other (the
masked, allowed-actions-only form on real collected data: ``test_soft_targets.py``)."""

from __future__ import annotations

import math

import torch

from seqil.algorithms.losses import cost_sensitive_loss, soft_targets

EOS = 1


def test_soft_targets_by_hand() -> None:
    # V = 5: token 2 costs 0, token 3 costs 1, EOS costs 2, tokens 0 and 4 (outside the
    # reference) cost other = 1; the task forbids token 0. The smallest non-zero gap is 1.
    ref_tokens = torch.tensor([[2, 3]])
    ref_costs = torch.tensor([[[0.0, 1.0]]])
    other, eos = torch.tensor([[1.0]]), torch.tensor([[2.0]])
    allowed = torch.tensor([[[False, True, True, True, True]]])
    p = soft_targets(ref_tokens, ref_costs, other, eos, 5, EOS, temperature=1.0, allowed=allowed)
    w = torch.tensor([0.0, math.exp(-2), 1.0, math.exp(-1), math.exp(-1)])
    assert torch.allclose(p[0, 0], w / w.sum())


def test_temperature_is_in_units_of_the_smallest_cost_gap() -> None:
    # Costs 0.3, 0.32, 0.36 (gap 0.02) give the target of costs 0, 1, 3: scale-free.
    ref_tokens = torch.tensor([[2, 3, 4]])
    allowed = torch.tensor([[[False, False, True, True, True]]])
    inf = torch.tensor([[float("inf")]])
    tau = 0.5
    small = soft_targets(
        ref_tokens, torch.tensor([[[0.3, 0.32, 0.36]]]), inf, inf, 5, EOS, tau, allowed
    )
    units = soft_targets(
        ref_tokens, torch.tensor([[[0.0, 1.0, 3.0]]]), inf, inf, 5, EOS, tau, allowed
    )
    w = torch.tensor([0.0, 0.0, 1.0, math.exp(-1 / tau), math.exp(-3 / tau)])
    assert torch.allclose(small[0, 0], w / w.sum(), atol=1e-5)
    assert torch.allclose(units[0, 0], w / w.sum())
    # Every allowed action tied: uniform over them, whatever τ.
    tied = soft_targets(
        ref_tokens, torch.tensor([[[0.7, 0.7, 0.7]]]), inf, inf, 5, EOS, tau, allowed
    )
    assert torch.allclose(tied[0, 0, 2:], torch.full((3,), 1 / 3))


def test_decomposed_loss_equals_dense_cross_entropy(fused_equals_dense) -> None:
    g = torch.Generator().manual_seed(0)
    batch, steps, vocab, width = 3, 5, 11, 4
    logits = torch.randn(batch, steps, vocab, generator=g)
    ref_tokens = torch.tensor([[2, 5, 2, -1], [3, 4, 6, 7], [-1, -1, -1, -1]])
    ref_costs = torch.randint(0, 4, (batch, steps, width), generator=g).float()
    # Repeated tokens carry equal costs, padding inf — as OracleLabels guarantees.
    ref_costs[0, :, 2] = ref_costs[0, :, 0]
    ref_costs[0, :, 3] = float("inf")
    ref_costs[2] = float("inf")
    other = torch.randint(0, 5, (batch, steps), generator=g).float()
    eos = torch.randint(0, 5, (batch, steps), generator=g).float()
    positions = torch.ones(batch, steps, dtype=torch.bool)
    positions[1, 4] = False
    allowed = torch.ones(batch, steps, vocab, dtype=torch.bool)  # every action allowed
    for tau in (0.3, 1.0, 4.0):
        _, grad = fused_equals_dense(
            logits, ref_tokens, ref_costs, other, eos, EOS, tau, positions, allowed
        )
        assert grad[1, 4].abs().max() == 0  # an untrained state gets no gradient


def test_states_without_finite_costs_are_ignored() -> None:
    logits = torch.zeros(1, 2, 5)
    ref_tokens = torch.tensor([[3]])
    inf = float("inf")
    ref_costs = torch.tensor([[[inf], [0.0]]])
    other = torch.tensor([[inf, inf]])
    eos = torch.tensor([[inf, 1.0]])
    ones = torch.ones(1, 2, dtype=torch.bool)
    allowed = torch.ones(1, 2, 5, dtype=torch.bool)
    loss = cost_sensitive_loss(logits, ref_tokens, ref_costs, other, eos, EOS, 1.0, ones, allowed)
    # Only state 1 counts: p = softmax(-[0, 1]) over {3, EOS}; uniform π gives log 1/5.
    assert torch.allclose(loss, torch.tensor(math.log(5.0)))


def test_allowed_nll_by_hand_in_both_forms() -> None:
    from seqil.algorithms.losses import allowed_nll
    from seqil.mdp.actions import StateActions

    # V = 5, candidates {1, 2, 4}. State 0 allows {2, 4}, label 2; state 1 allows {1}, label
    # 4 (not allowed: it is counted anyway); state 2 is padding.
    logits = torch.tensor([[[0.0, 1.0, 2.0, 3.0, 0.5], [0.0, 1.0, 2.0, 3.0, -1.0],
                            [9.0, 9.0, 9.0, 9.0, 9.0]]])  # fmt: skip
    labels = torch.tensor([[2, 4, -100]])
    ids = torch.tensor([[1, 2, 4]])
    ok = torch.tensor([[[False, True, True], [True, False, False], [True, True, True]]])
    expected = (math.log(math.exp(2.0) + math.exp(0.5)) - 2.0) + (
        math.log(math.exp(1.0) + math.exp(-1.0)) + 1.0
    )
    candidate = allowed_nll(logits.gather(2, ids[:, None, :].expand(-1, 3, -1)), labels,
                            StateActions(ids=ids, ok=ok))  # fmt: skip
    dense = allowed_nll(logits, labels, StateActions(mask=StateActions(ids=ids, ok=ok).dense(5)))
    assert math.isclose(float(candidate), expected, rel_tol=1e-6)
    assert math.isclose(float(dense), expected, rel_tol=1e-6)
    # Every action allowed: the plain token-summed cross-entropy.
    every = StateActions(mask=torch.ones(1, 3, 5, dtype=torch.bool))
    plain = torch.nn.functional.cross_entropy(logits[0], labels[0], reduction="sum")
    assert math.isclose(float(allowed_nll(logits, labels, every)), float(plain), rel_tol=1e-6)


def test_allowed_nll_refuses_a_label_outside_the_candidates() -> None:
    import pytest

    from seqil.algorithms.losses import allowed_nll
    from seqil.errors import SeqilError
    from seqil.mdp.actions import StateActions

    ids = torch.tensor([[1, 2]])
    ok = torch.ones(1, 1, 2, dtype=torch.bool)
    with pytest.raises(SeqilError, match="not among its row's candidate actions"):
        allowed_nll(torch.zeros(1, 1, 2), torch.tensor([[3]]), StateActions(ids=ids, ok=ok))
