"""The tag lattice's exact MaxEnt quantities against brute-force enumeration of every allowed
tag sequence (log Z, marginals, the MaxEnt gradient, the mode, the soft-optimal policy)."""

from __future__ import annotations

import itertools

import pytest
import torch

from seqil.errors import SeqilError
from seqil.models import lattice

K = 3


def problem(seed: int, rows: int = 3, steps: int = 5):
    g = torch.Generator().manual_seed(seed)
    unary = torch.randn(rows, steps, K, generator=g, dtype=torch.float64)
    transitions = torch.randn(K, K, generator=g, dtype=torch.float64)
    start = torch.randn(K, generator=g, dtype=torch.float64)
    end = torch.randn(K, generator=g, dtype=torch.float64)
    lengths = torch.tensor([steps, 1, steps - 2][:rows])
    allowed = torch.rand(rows, steps, K, generator=g) > 0.25
    allowed[:, :, 0] = True  # tag 0 always allowed: every row has a sequence
    pair_allowed = torch.ones(K, K, dtype=torch.bool)
    pair_allowed[0, 2] = False  # as IOB2's "I-X only after B-X / I-X"
    return unary, transitions, start, end, lengths, allowed, pair_allowed


def enumerate_row(row, unary, transitions, start, end, lengths, allowed, pair_allowed):
    """Every allowed sequence of row ``row`` with its reward R(y)."""
    n = int(lengths[row])
    out = []
    for tags in itertools.product(range(K), repeat=n):
        if not all(allowed[row, t, y] for t, y in enumerate(tags)):
            continue
        if not all(pair_allowed[a, b] for a, b in itertools.pairwise(tags)):
            continue
        score = start[tags[0]] + end[tags[-1]]
        score = score + sum(unary[row, t, y] for t, y in enumerate(tags))
        score = score + sum(transitions[a, b] for a, b in itertools.pairwise(tags))
        out.append((tags, score))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_log_partition_marginals_and_gradient_match_enumeration(seed: int) -> None:
    unary, transitions, start, end, lengths, allowed, pair_allowed = problem(seed)
    log_z = lattice.log_partition(unary, transitions, start, end, lengths, allowed, pair_allowed)
    node, pair = lattice.marginals(unary, transitions, start, end, lengths, allowed, pair_allowed)
    for row in range(unary.shape[0]):
        seqs = enumerate_row(row, unary, transitions, start, end, lengths, allowed, pair_allowed)
        scores = torch.stack([s for _, s in seqs])
        brute = torch.logsumexp(scores, dim=0)
        assert log_z[row].item() == pytest.approx(brute.item(), abs=1e-9)
        probs = torch.softmax(scores, dim=0)
        want_node = torch.zeros(unary.shape[1], K, dtype=torch.float64)
        want_pair = torch.zeros(unary.shape[1], K, K, dtype=torch.float64)
        for (tags, _), p in zip(seqs, probs, strict=True):
            for t, y in enumerate(tags):
                want_node[t, y] += p
            for t in range(1, len(tags)):
                want_pair[t, tags[t - 1], tags[t]] += p
        torch.testing.assert_close(node[row], want_node, atol=1e-9, rtol=0)
        torch.testing.assert_close(pair[row], want_pair, atol=1e-9, rtol=0)


def test_the_maxent_gradient_is_expected_minus_demonstrated_counts() -> None:
    """∇θ [log Z − R(y_D)] = E_p[μ] − μ_D for every potential, against enumeration."""
    unary, transitions, start, end, lengths, allowed, pair_allowed = problem(3)
    demo = lattice.viterbi(unary, transitions, start, end, lengths, allowed, pair_allowed)[0]
    params = [x.clone().requires_grad_(True) for x in (unary, transitions, start, end)]
    loss = lattice.log_partition(*params, lengths, allowed, pair_allowed) - lattice.sequence_score(
        demo, *params, lengths
    )
    grads = torch.autograd.grad(loss.sum(), params)
    brute_params = [x.clone().requires_grad_(True) for x in (unary, transitions, start, end)]
    total = 0.0
    for row in range(unary.shape[0]):
        seqs = enumerate_row(row, *brute_params, lengths, allowed, pair_allowed)
        n = int(lengths[row])
        demo_tags = tuple(demo[row, :n].tolist())
        demo_score = next(s for tags, s in seqs if tags == demo_tags)
        total = total + torch.logsumexp(torch.stack([s for _, s in seqs]), 0) - demo_score
    want = torch.autograd.grad(total, brute_params)
    for got, expected in zip(grads, want, strict=True):
        torch.testing.assert_close(got, expected, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", [0, 4])
def test_viterbi_is_the_enumerated_mode(seed: int) -> None:
    unary, transitions, start, end, lengths, allowed, pair_allowed = problem(seed)
    tags, score = lattice.viterbi(unary, transitions, start, end, lengths, allowed, pair_allowed)
    for row in range(unary.shape[0]):
        seqs = enumerate_row(row, unary, transitions, start, end, lengths, allowed, pair_allowed)
        best_tags, best = max(seqs, key=lambda item: float(item[1]))
        n = int(lengths[row])
        assert tuple(tags[row, :n].tolist()) == best_tags
        assert (tags[row, n:] == 0).all()
        assert score[row].item() == pytest.approx(float(best), abs=1e-9)
    rescored = lattice.sequence_score(tags, unary, transitions, start, end, lengths)
    torch.testing.assert_close(rescored, score)


def test_the_soft_optimal_policy_samples_the_maxent_distribution() -> None:
    """Chaining π(y_t | y_{t−1}) from the backward pass gives exp(R(y)) / Z for every
    allowed y, and its log Z from V_1 equals the forward pass's."""
    unary, transitions, start, end, lengths, allowed, pair_allowed = problem(5)
    args = (unary, transitions, start, end, lengths, allowed, pair_allowed)
    values = lattice.soft_values(*args)
    log_z = lattice.log_partition(*args)
    masked_u = unary.masked_fill(~allowed, lattice.MASKED)
    masked_a = transitions.masked_fill(~pair_allowed, lattice.MASKED)
    for row in range(unary.shape[0]):
        first = torch.logsumexp(start + masked_u[row, 0] + values[row, 1], dim=0)
        assert first.item() == pytest.approx(log_z[row].item(), abs=1e-9)
        for tags, score in enumerate_row(row, *args):
            log_p = start[tags[0]] + masked_u[row, 0, tags[0]] + values[row, 1, tags[0]] - first
            for t in range(1, len(tags)):
                i, j = tags[t - 1], tags[t]
                log_p = log_p + masked_a[i, j] + masked_u[row, t, j] + values[row, t + 1, j]
                log_p = log_p - values[row, t, i]
            assert log_p.item() == pytest.approx((score - log_z[row]).item(), abs=1e-9)


def test_a_row_without_an_allowed_sequence_and_bad_shapes() -> None:
    unary, transitions, start, end, lengths, allowed, pair_allowed = problem(0)
    allowed[1] = False  # row 1 has no allowed tag at its only step
    log_z = lattice.log_partition(unary, transitions, start, end, lengths, allowed, pair_allowed)
    assert log_z[1] == float("-inf") and torch.isfinite(log_z[[0, 2]]).all()
    node, _ = lattice.marginals(unary, transitions, start, end, lengths, allowed, pair_allowed)
    assert (node[1] == 0).all() and torch.isfinite(node).all()
    with pytest.raises(SeqilError, match="lengths must be in"):
        lattice.log_partition(unary, transitions, start, end, torch.tensor([6, 1, 1]))
    with pytest.raises(SeqilError, match="transitions must be"):
        lattice.log_partition(unary, transitions[:2], start, end, lengths)
