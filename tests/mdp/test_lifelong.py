"""The lattice data of lifelong IRL: a task's coordinates of θ are exactly where its NLL
has a gradient, and its policy is the brute-force best allowed tag sequence."""

from __future__ import annotations

import itertools

import torch

from seqil.mdp.lifelong import LatticeData, concatenate, decode_tags, task_coordinates
from seqil.models import lattice as crf

K, D = 4, 3


def toy(rows: int = 3, steps: int = 4, seed: int = 0, own=(True, False, True, True)) -> LatticeData:
    g = torch.Generator().manual_seed(seed)
    own_t = torch.tensor(own)
    allowed_tags = torch.nonzero(own_t).flatten()
    tags = allowed_tags[torch.randint(len(allowed_tags), (rows, steps), generator=g)]
    lengths = torch.randint(1, steps + 1, (rows,), generator=g)
    states = torch.randn(rows, steps, D, generator=g)
    allowed = own_t.view(1, 1, K).expand(rows, steps, K).clone()
    return LatticeData(states, lengths, tags, allowed)


def test_a_tasks_coordinates_are_the_support_of_its_gradient():
    data = toy()
    theta = torch.randn(crf.linear_crf_size(D, K), generator=torch.Generator().manual_seed(1))
    theta.requires_grad_(True)
    nll = crf.linear_crf_nll(theta, data.states, data.tags, data.lengths, K, data.allowed)
    (grad,) = torch.autograd.grad(nll, theta)
    mine = task_coordinates(data.allowed[0, 0], D)
    assert mine.shape == theta.shape
    assert torch.all(grad[~mine] == 0)
    assert torch.all(grad[mine] != 0)  # a random θ: every own coordinate has a gradient


def test_the_policy_is_the_best_allowed_sequence_by_enumeration():
    data = toy(rows=4, steps=3, seed=2)
    theta = torch.randn(crf.linear_crf_size(D, K), generator=torch.Generator().manual_seed(3))
    path = decode_tags(theta, data, K, None)
    unary, transitions, start, end = crf.linear_crf_terms(theta, data.states, K)
    allowed = torch.nonzero(data.allowed[0, 0]).flatten().tolist()
    for b in range(4):
        n = int(data.lengths[b])
        best = max(
            itertools.product(allowed, repeat=n),
            key=lambda y: float(
                start[y[0]] + sum(unary[b, t, y[t]] for t in range(n))
                + sum(transitions[y[t - 1], y[t]] for t in range(1, n)) + end[y[-1]]
            ),
        )  # fmt: skip
        assert path[b, :n].tolist() == list(best)


def test_concatenate_pads_and_keeps_rows():
    a, b = toy(rows=2, steps=3), toy(rows=3, steps=5, seed=4)
    both = concatenate([a, b])
    assert both.states.shape == (5, 5, D) and len(both) == 5
    assert torch.equal(both.tags[:2, :3], a.tags) and torch.equal(both.states[2:], b.states)
    assert not both.allowed[:2, 3:].any()
    assert torch.equal(both.head(2).lengths, a.lengths)
