"""Lazy policies (kNN / LWL): the vote against brute force, the kernel by hand, tie-breaking
and masks, cached against teacher-forced features, the store through safetensors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from seqil.errors import SeqilError
from seqil.models import build_default_model, load_model
from seqil.models.features import decoder_states
from seqil.models.lazy import (
    MANIFEST_FILE,
    STORE_FILE,
    LazyPolicy,
    LazySettings,
    NeighbourIndex,
    kernel_weights,
    median_bandwidth,
    vote_scores,
)

VOCAB = 40


def _brute_force(store, actions, queries, k):
    """Numpy kNN: (squared distances [Q, k], neighbour actions [Q, k]), nearest first."""
    squared = ((queries[:, None, :] - store[None, :, :]) ** 2).sum(-1)
    order = np.argsort(squared, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(squared, order, 1), actions[order]


def _expected_scores(vote, policy_logits, eps):
    """log((1 − ε) v + ε softmax(policy)) in float64."""
    logits = policy_logits.astype(np.float64)
    probs = np.exp(logits - logits.max(1, keepdims=True))
    probs /= probs.sum(1, keepdims=True)
    return np.log((1 - eps) * vote + eps * probs)


@pytest.fixture(scope="module")
def store():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(300, 8)).astype(np.float32)
    actions = rng.integers(3, 12, size=300)
    queries = rng.normal(size=(50, 8)).astype(np.float32)
    policy = rng.normal(size=(50, VOCAB)).astype(np.float32)
    return features, actions, queries, policy


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_default_model(VOCAB, dropout_rate=0.0).eval()


@pytest.mark.parametrize("k", [1, 5, 8])
def test_knn_vote_equals_brute_force(store, k: int) -> None:
    features, actions, queries, policy = store
    index = NeighbourIndex(features)
    assert index.kind == "flat"
    squared, ids = index.search(queries, k)
    want_sq, want_actions = _brute_force(features, actions, queries, k)
    np.testing.assert_allclose(squared, want_sq, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(actions[ids], want_actions)

    got_actions = torch.from_numpy(actions[ids])
    weights = kernel_weights(torch.from_numpy(squared), got_actions >= 0, "uniform", None)
    eps = 1e-3
    scores = vote_scores(got_actions, weights, torch.from_numpy(policy), eps).numpy()
    vote = np.zeros((len(queries), VOCAB))
    for q in range(len(queries)):
        for a in want_actions[q]:
            vote[q, a] += 1.0 / k
    np.testing.assert_allclose(scores, _expected_scores(vote, policy, eps), atol=1e-5)
    # The argmax is a majority action; among tied majorities, the policy's favourite.
    for q in range(len(queries)):
        best = np.flatnonzero(vote[q] == vote[q].max())
        assert scores[q].argmax() == best[policy[q, best].argmax()]


@pytest.mark.parametrize("k", [3, 7])
def test_a_lazy_policys_scores_are_the_k_neighbour_vote(store, model, k: int) -> None:
    """LazyPolicy.scores against a brute-force vote of the k nearest stored states (a
    policy that searched one neighbour whatever k is would fail here)."""
    features, actions, queries, policy_logits = store
    lazy = LazyPolicy(
        model, torch.from_numpy(features), torch.from_numpy(actions), LazySettings(k=k)
    )
    eps = lazy.settings.tie_epsilon
    got = lazy.scores(torch.from_numpy(queries), torch.from_numpy(policy_logits)).numpy()
    _, want_actions = _brute_force(features, actions, queries, k)
    vote = np.zeros((len(queries), VOCAB))
    for q in range(len(queries)):
        for a in want_actions[q]:
            vote[q, a] += 1.0 / k
    np.testing.assert_allclose(got, _expected_scores(vote, policy_logits, eps), atol=1e-5)


def test_lwl_weights_are_the_hand_computed_kernel() -> None:
    h = 0.5
    squared = torch.tensor([[0.0, h**2, 4 * h**2, 9.0], [1e4, 1e4, 1e4 + 2 * h**2, 0.0]])
    valid = torch.tensor([[True, True, True, False], [True, True, True, False]])
    weights = kernel_weights(squared, valid, "gaussian", h)
    raw = np.array([1.0, math.exp(-0.5), math.exp(-2.0), 0.0])
    np.testing.assert_allclose(weights[0].numpy(), raw / raw.sum(), rtol=1e-6)
    # Far neighbourhoods: exp(−2e4 / 0.5) underflows, the normalised weights do not.
    far = np.array([1.0, 1.0, math.exp(-1.0), 0.0])
    np.testing.assert_allclose(weights[1].numpy(), far / far.sum(), rtol=1e-6)
    uniform = kernel_weights(squared, valid, "uniform", None)
    np.testing.assert_allclose(uniform.numpy(), [[1 / 3] * 3 + [0.0]] * 2, rtol=1e-6)
    none = kernel_weights(squared[:1], torch.zeros(1, 4, dtype=torch.bool), "gaussian", h)
    assert none.sum() == 0


def test_lwl_vote_is_the_kernel_weighted_vote(store) -> None:
    features, actions, queries, policy = store
    k, h, eps = 6, 1.3, 1e-4
    want_sq, want_actions = _brute_force(features, actions, queries, k)
    weights = kernel_weights(
        torch.from_numpy(want_sq), torch.ones(len(queries), k, dtype=bool), "gaussian", h
    )
    scores = vote_scores(torch.from_numpy(want_actions), weights, torch.from_numpy(policy), eps)
    vote = np.zeros((len(queries), VOCAB))
    for q in range(len(queries)):
        w = np.exp(-want_sq[q] / (2 * h * h))
        for a, wi in zip(want_actions[q], w / w.sum(), strict=True):
            vote[q, a] += wi
    np.testing.assert_allclose(scores.numpy(), _expected_scores(vote, policy, eps), atol=1e-5)


def test_missing_neighbours_and_disallowed_votes_fall_back_to_the_policy() -> None:
    policy = torch.zeros(3, 6)
    policy[:, 4] = 2.0  # the frozen policy's favourite
    policy[:, 5] = 1.0
    policy[:, 3] = 0.5  # above 2
    actions = torch.tensor([[2, 2, -1], [-1, -1, -1], [3, 2, -1]])
    weights = kernel_weights(torch.zeros(3, 3), actions >= 0, "uniform", None)
    scores = vote_scores(actions, weights, policy, 1e-4)
    assert torch.isfinite(scores).all()
    assert scores[0].argmax() == 2  # both found neighbours say 2
    assert scores[1].argmax() == 4  # no neighbour at all: the policy's choice
    assert scores[2].argmax() == 3  # a 1–1 tie between 3 and 2, broken by the policy
    # The task mask removes every voted action: the policy's best allowed one remains.
    allowed = torch.tensor([True, True, False, False, False, True])
    assert scores[0].masked_fill(~allowed, float("-inf")).argmax() == 5


def test_ties_between_votes_go_to_the_policy_favourite() -> None:
    policy = torch.tensor([[0.0, 0.0, 0.5, 3.0]])
    actions = torch.tensor([[2, 3]])
    weights = kernel_weights(torch.zeros(1, 2), actions >= 0, "uniform", None)
    assert vote_scores(actions, weights, policy, 1e-4)[0].argmax() == 3
    assert vote_scores(actions, weights, policy.flip(1), 1e-4)[0].argmax() == 2


def test_ivf_with_every_cell_probed_is_exact(store) -> None:
    features, _, queries, _ = store
    flat = NeighbourIndex(features, kind="flat")
    ivf = NeighbourIndex(features, kind="ivf", nlist=4, nprobe=4)
    assert ivf.kind == "ivf" and ivf.nlist == 4
    np.testing.assert_array_equal(ivf.search(queries, 5)[1], flat.search(queries, 5)[1])
    assert NeighbourIndex(features, exact_max=100).kind == "ivf"  # auto, above the threshold
    assert NeighbourIndex(features, exact_max=300).kind == "flat"


def test_median_bandwidth_skips_the_state_itself() -> None:
    line = np.array([[0.0], [1.0], [3.0], [6.0]], dtype=np.float32)
    # Nearest other state: 1, 1, 2, 3 -> median 1.5.
    assert median_bandwidth(NeighbourIndex(line), line, k=1) == pytest.approx(1.5)
    same = np.zeros((5, 2), dtype=np.float32)
    assert median_bandwidth(NeighbourIndex(same), same, k=2) == 1.0


def _tiny_store(model, sources, references):
    """The expert states of (sources, references) under teacher forcing."""
    features, actions = [], []
    for source, reference in zip(sources, references, strict=True):
        x = torch.tensor([source])
        decoder = torch.tensor([[0, *reference]])
        states = decoder_states(model, x, torch.ones_like(x), decoder)[0]
        features.append(states)
        actions.append(torch.tensor([*reference, 1]))
    return torch.cat(features), torch.cat(actions)


SOURCES = [[5, 6, 7, 1], [8, 9, 10, 1], [11, 5, 12, 1]]
REFERENCES = [[20, 21, 22], [23, 24, 25], [26, 20, 27]]


def test_k1_on_its_own_store_replays_the_expert(model) -> None:
    """Teacher-forced and KV-cached features agree, so a 1-NN policy built from three
    demonstrations decodes each of their sources back into its reference."""
    from seqil.mdp.rollin import roll_in

    features, actions = _tiny_store(model, SOURCES, REFERENCES)
    policy = LazyPolicy(model, features, actions, LazySettings(k=1))
    x = torch.tensor(SOURCES)
    rollin = roll_in(policy, x, torch.ones_like(x), max_length=6, eos_id=1, pad_id=0)
    assert rollin.outputs() == REFERENCES
    # Teacher-forced scores pick the expert's action at every state, EOS included.
    decoder = torch.tensor([[0, *r] for r in REFERENCES])
    scores = policy(input_ids=x, attention_mask=torch.ones_like(x), decoder_input_ids=decoder)
    assert scores.logits.argmax(-1).tolist() == [[*r, 1] for r in REFERENCES]


def test_cached_features_equal_teacher_forced(model) -> None:
    from transformers.cache_utils import DynamicCache, EncoderDecoderCache

    from seqil.models.features import decoder_pass

    x = torch.tensor(SOURCES)
    mask = torch.ones_like(x)
    decoder = torch.tensor([[0, *r] for r in REFERENCES])
    full = decoder_states(model, x, mask, decoder)
    encoder = model.get_encoder()(input_ids=x, attention_mask=mask)
    cache = EncoderDecoderCache(DynamicCache(), DynamicCache())
    with torch.no_grad():
        steps = [
            decoder_pass(
                model, encoder_outputs=encoder, attention_mask=mask,
                decoder_input_ids=decoder[:, t : t + 1], use_cache=True, cache=cache,
            )[0]
            for t in range(decoder.shape[1])
        ]  # fmt: skip
    torch.testing.assert_close(torch.cat(steps, dim=1), full, atol=1e-5, rtol=1e-5)


def test_features_skip_the_output_layer_and_equal_the_full_pass(model) -> None:
    """decoder_states runs the encoder and decoder stacks only; its numbers are exactly
    the full model pass's last decoder hidden state, and the output layer never runs."""
    from seqil.models.features import decoder_pass

    x = torch.tensor(SOURCES)
    mask = torch.ones_like(x)
    decoder = torch.tensor([[0, *r] for r in REFERENCES])
    with torch.no_grad():
        full, _ = decoder_pass(model, input_ids=x, attention_mask=mask, decoder_input_ids=decoder)
    calls = []
    handle = model.get_output_embeddings().register_forward_hook(lambda *a: calls.append(1))
    try:
        fast = decoder_states(model, x, mask, decoder)
    finally:
        handle.remove()
    assert calls == [] and torch.equal(fast, full)


def test_every_decoded_action_is_allowed(model) -> None:
    """A mask that forbids what the neighbours vote for still yields allowed outputs."""
    from seqil.mdp.rollin import roll_in

    features, actions = _tiny_store(model, SOURCES, REFERENCES)
    policy = LazyPolicy(model, features, actions, LazySettings(kind="lwl", k=3, kernel="gaussian"))
    assert policy.settings.bandwidth is not None and policy.settings.bandwidth > 0
    odd = torch.zeros(VOCAB, dtype=torch.bool)
    odd[1::2] = True  # odd ids only (EOS = 1 included): half the reference tokens are out

    def only_odd(source, prefix):
        return odd.expand(source.shape[0], -1).clone()

    x = torch.tensor(SOURCES)
    rollin = roll_in(
        policy, x, torch.ones_like(x), max_length=5, eos_id=1, pad_id=0, action_mask=only_odd
    )
    for row, n in zip(rollin.tokens.tolist(), rollin.lengths.tolist(), strict=True):
        assert all(t % 2 == 1 for t in row[:n])


def test_store_round_trips_through_safetensors(model, tmp_path: Path) -> None:
    features, actions = _tiny_store(model, SOURCES, REFERENCES)
    settings = LazySettings(kind="lwl", k=2, kernel="gaussian", bandwidth=0.7, tie_epsilon=1e-3)
    policy = LazyPolicy(model, features, actions, settings, {"source": "runs/bc"})
    policy.save_pretrained(tmp_path)
    assert (tmp_path / STORE_FILE).read_bytes()[8:9] == b"{"  # safetensors: a JSON header
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    assert manifest["format_version"] == 1 and manifest["store"]["size"] == len(actions)
    assert (
        manifest["settings"]["bandwidth"] == 0.7
        and manifest["feature_model"]["source"] == "runs/bc"
    )
    loaded = load_model(tmp_path)
    assert isinstance(loaded, LazyPolicy)
    assert loaded.settings == settings and loaded.feature_model == {"source": "runs/bc"}
    torch.testing.assert_close(loaded.store_features, features, rtol=0, atol=0)
    assert torch.equal(loaded.store_actions, actions)
    x = torch.tensor(SOURCES)
    decoder = torch.tensor([[0, *r] for r in REFERENCES])
    args = {"input_ids": x, "attention_mask": torch.ones_like(x), "decoder_input_ids": decoder}
    torch.testing.assert_close(loaded(**args).logits, policy(**args).logits)


def test_bad_settings_and_folders_are_one_line_errors(model, tmp_path: Path) -> None:
    for bad, message in [
        ({"k": 0}, "k must be an integer >= 1"),
        ({"k": 4, "tie_epsilon": 0.3}, r"tie_epsilon must be in \(0, 1 / \(k \+ 1\)\)"),
        ({"kernel": "box"}, "kernel must be one of"),
        ({"bandwidth": -1.0}, "bandwidth must be > 0"),
        ({"index": "hnsw"}, "index must be one of"),
        ({"nprobe": 0}, "index_nprobe must be >= 1"),
    ]:
        with pytest.raises(SeqilError, match=message) as info:
            LazySettings(**bad)
        assert "\n" not in str(info.value)
    features, actions = _tiny_store(model, SOURCES, REFERENCES)
    with pytest.raises(SeqilError, match="token ids"):
        LazyPolicy(model, features, actions + VOCAB, LazySettings())
    LazyPolicy(model, features, actions, LazySettings()).save_pretrained(tmp_path)
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    (tmp_path / MANIFEST_FILE).write_text(json.dumps({**manifest, "format_version": 9}))
    with pytest.raises(SeqilError, match="format version 9"):
        load_model(tmp_path)
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(manifest))
    (tmp_path / STORE_FILE).unlink()
    with pytest.raises(SeqilError, match="could not read the lazy store"):
        load_model(tmp_path)


def test_a_lazy_policy_is_neither_trained_nor_beam_searched(model) -> None:
    features, actions = _tiny_store(model, SOURCES, REFERENCES)
    policy = LazyPolicy(model, features, actions, LazySettings())
    assert not policy.training and not hasattr(policy, "lm_head")
    policy.eval()  # allowed: it is always in eval mode
    with pytest.raises(SeqilError, match="not trained by gradient steps"):
        policy.train()
    with pytest.raises(SeqilError, match="no beam search"):
        policy.generate()
    with pytest.raises(SeqilError, match="eval mode"):
        decoder_states(
            model.train(), torch.tensor([[5, 1]]), torch.ones(1, 2), torch.zeros(1, 1).long()
        )
    model.eval()
