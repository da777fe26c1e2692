"""The data of lifelong IRL. The lattice: a task's coordinates of θ are exactly where its
NLL has a gradient, and its policy is the brute-force best allowed tag sequence. The sampled
form: the counts are the frozen features summed along allowed outputs, and a θ's decode is
the candidate of highest return."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from seqil.errors import SeqilError
from seqil.mdp.lifelong import (
    CountsData,
    LatticeData,
    concatenate,
    concatenate_counts,
    counts_rows,
    decode_counts,
    decode_tags,
    task_coordinates,
)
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


# ---------------------------------------------------------------------- the sampled form
def counts_toy(n: int = 3, k: int = 2, p: int = 4, seed: int = 0) -> CountsData:
    g = torch.Generator().manual_seed(seed)
    outputs = tuple(tuple((i, j) for j in range(k + 1)) for i in range(n))
    return CountsData(torch.randn(n, p, generator=g), -torch.rand(n, generator=g),
                      torch.randn(n, k, p, generator=g), -torch.rand(n, k, generator=g),
                      torch.randn(n, p, generator=g), outputs,
                      tuple((i,) for i in range(n)))  # fmt: skip


def test_the_counts_decode_is_the_best_candidate_and_zero_keeps_the_greedy_output():
    data = counts_toy()
    theta = torch.tensor([1.0, -2.0, 0.5, 0.0])
    returns = data.candidates() @ theta
    assert decode_counts(theta, data) == returns.argmax(1).tolist()
    assert decode_counts(torch.zeros(4), data) == [0, 0, 0]  # ties: the greedy output


def test_counts_data_checks_shapes_and_joins_rows():
    a, b = counts_toy(2), counts_toy(3, seed=1)
    both = concatenate_counts([a, b])
    assert len(both) == 5 and torch.equal(both.samples[2:], b.samples)
    assert both.outputs[2:] == b.outputs and len(both.head(4)) == 4
    with pytest.raises(SeqilError, match="must agree"):
        CountsData(a.expert, a.expert_log_q, a.samples[:, :1], a.log_q, a.greedy, a.outputs,
                   a.references)  # fmt: skip
    with pytest.raises(SeqilError, match="cannot produce"):
        CountsData(a.expert, a.expert_log_q, a.samples, torch.full_like(a.log_q, -math.inf),
                   a.greedy, a.outputs, a.references)  # fmt: skip
    with pytest.raises(SeqilError, match="different numbers of samples"):
        concatenate_counts([a, counts_toy(2, k=3)])


def test_counts_rows_sum_the_frozen_features_over_allowed_outputs():
    """Each row's counts are Σ_t [φ(s_t, a_t); 1] of StateFeatures along its actions, the
    samples are permutations of the source (the bag mask), log q is the masked policy's, and
    the same seed draws the same samples."""
    from seqil.mdp.batching import pad_batch
    from seqil.models.features import StateFeatures
    from tests.conftest import tiny_descramble

    _, tok, encoded, net, actions = tiny_descramble(6)
    features = StateFeatures(net, tok.pad_token_id)
    kwargs = dict(samples=3, max_length=8, eos_id=tok.eos_token_id, pad_id=tok.pad_token_id,
                  seed=5, batch_size=4)  # fmt: skip
    data = counts_rows(net, features, actions, encoded, **kwargs)
    assert data.samples.shape == (6, 3, 2 * net.config.d_model + 1)
    again = counts_rows(net, features, actions, encoded, **kwargs)
    assert torch.equal(data.samples, again.samples) and data.outputs == again.outputs
    eos = tok.eos_token_id
    for r, (source, labels) in enumerate(zip(encoded["input_ids"], encoded["labels"],
                                             strict=True)):  # fmt: skip
        assert list(data.references[r]) == [t for t in labels if t != eos]
        for output in data.outputs[r]:  # greedy and samples: the source's bag, in some order
            assert sorted(output) == sorted(t for t in source if t != eos)
        ids = torch.tensor([source])
        for j, output in enumerate(data.outputs[r][1:]):
            tokens = torch.tensor([[*output, eos]])
            pairs = features.pairs(features.states(ids, torch.ones_like(ids), tokens), tokens)
            expected = torch.cat([pairs[0].sum(0), torch.tensor([float(tokens.shape[1])])])
            assert torch.allclose(data.samples[r, j], expected, atol=1e-4)
    # log q of a demonstration: the teacher-forced masked log-probabilities, summed.
    from seqil.mdp.actions import state_masks

    ids = pad_batch([encoded["input_ids"][0]], tok.pad_token_id)
    labels = torch.tensor([encoded["labels"][0]])
    decoder = torch.cat([torch.zeros_like(labels[:, :1]), labels[:, :-1]], dim=1)
    with torch.no_grad():
        logits = net(input_ids=ids, decoder_input_ids=decoder).logits
    allowed = state_masks(actions, ids, labels, labels.shape[1], logits.shape[-1])
    log_p = torch.log_softmax(logits.masked_fill(~allowed, -math.inf), -1)
    expected = log_p.gather(2, labels[..., None]).sum()
    assert float(data.expert_log_q[0]) == pytest.approx(float(expected), abs=1e-4)
