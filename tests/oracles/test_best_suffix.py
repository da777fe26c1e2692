"""Approximate best-suffix oracles (bleu, gleu, rouge_2): metric equality and bound direction."""

from __future__ import annotations

import itertools
from functools import cache

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nltk.translate.bleu_score import SmoothingFunction
from nltk.translate.bleu_score import sentence_bleu as nltk_bleu
from nltk.translate.gleu_score import sentence_gleu as nltk_gleu
from rouge_score.rouge_scorer import _create_ngrams, _score_ngrams

from seqil.oracles import BestSuffixOracle, get_oracle

APPROXIMATE = ["bleu", "gleu", "rouge_2"]
OUTSIDE = 4
ATOL = 1e-9
token_lists = st.lists(st.integers(1, 5), max_size=9)


def _oracle(name: str, eos: int = 0) -> BestSuffixOracle:
    oracle = get_oracle(name, eos)
    assert isinstance(oracle, BestSuffixOracle)
    return oracle


@settings(max_examples=150, deadline=None)
@given(hyp=token_lists, ref=token_lists)
def test_scores_equal_reference_implementations(hyp: list[int], ref: list[int]) -> None:
    """nltk's sentence_bleu (method2) / sentence_gleu and rouge_score's ROUGE-2 F on token ids.

    BLEU agrees with nltk for |ŷ| ≥ 4; below that nltk's method2 divides by max(c_n, 1) + 1
    (see seqil.oracles.best_suffix), which the expected value below reproduces by hand.
    """
    if not hyp and not ref:  # our convention: both empty scores 1 (nltk and rouge_score: 0)
        for name in APPROXIMATE:
            assert _oracle(name).loss(hyp, ref) == 0.0
        return
    smoothing = SmoothingFunction().method2
    expected = {
        "bleu": _bleu_reference(hyp, ref, smoothing),
        "gleu": nltk_gleu([ref], hyp),
        "rouge_2": _score_ngrams(_create_ngrams(ref, 2), _create_ngrams(hyp, 2)).fmeasure,
    }
    for name, value in expected.items():
        assert 1 - _oracle(name).loss(hyp, ref) == pytest.approx(value, abs=1e-12), name


def _bleu_reference(hyp: list[int], ref: list[int], smoothing: object) -> float:
    if not ref or not hyp:
        return 0.0
    if len(hyp) >= 4:
        return nltk_bleu([ref], hyp, smoothing_function=smoothing)
    # Orders n > |ŷ| have no hypothesis n-grams: p_n = 1 here, 1/2 in nltk; undo nltk's
    # factor (1/2)^(1/4) per such order.
    missing = 4 - len(hyp)
    return nltk_bleu([ref], hyp, smoothing_function=smoothing) / 0.5 ** (missing / 4)


@cache
def _brute_min(name: str, prefix: tuple[int, ...], reference: tuple[int, ...], token: int) -> float:
    """min over completions of length ≤ m over set(reference) ∪ {OUTSIDE}.

    Every best-suffix completion is among them (length ≤ m, tokens from the reference), so this
    is ≤ Q̃; it is ≥ the true Q* (a restricted search), which is all the test needs.
    """
    oracle = _oracle(name)
    vocab = sorted(set(reference)) + [OUTSIDE]
    head = list(prefix) + [token]
    return min(
        oracle.loss(head + list(c), list(reference))
        for length in range(len(reference) + 1)
        for c in itertools.product(vocab, repeat=length)
    )


@pytest.mark.parametrize("name", APPROXIMATE)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    prefix=st.lists(st.integers(1, OUTSIDE), max_size=4),
    reference=st.lists(st.integers(1, 3), max_size=4),
)
def test_bound_direction(name: str, prefix: list[int], reference: list[int]) -> None:
    """brute-force min ≤ Q̃ = loss of the claimed completion."""
    oracle = _oracle(name)
    assert not oracle.exact
    for token in [*sorted(set(reference)), OUTSIDE]:
        approx = oracle.cost_to_go(prefix, reference, [token])[0]
        claimed = oracle.claimed_suffix(prefix, reference, token)
        assert claimed == reference[len(reference) - len(claimed) :]
        assert approx == pytest.approx(oracle.loss(prefix + [token] + claimed, reference))
        assert _brute_min(name, tuple(prefix), tuple(reference), token) <= approx + ATOL
    # EOS is exact: the loss of stopping now.
    assert oracle.cost_to_go(prefix, reference, [0]) == [oracle.loss(prefix, reference)]
    assert oracle.claimed_suffix(prefix, reference, 0) == []


@pytest.mark.parametrize("name", APPROXIMATE)
@settings(max_examples=25, deadline=None)
@given(reference=st.lists(st.integers(1, 3), min_size=1, max_size=4), data=st.data())
def test_exact_on_gold_prefixes(name: str, reference: list[int], data: st.DataObject) -> None:
    """On a gold prefix the reference continuation scores 1, so Q̃ = Q* = 0 for it."""
    oracle = _oracle(name)
    t = data.draw(st.integers(0, len(reference) - 1))
    prefix, gold = reference[:t], reference[t]
    if name == "rouge_2" and len(reference) == 1:
        return  # a one-token reference has no bigrams: nothing scores 1 but the empty pair
    assert oracle.cost_to_go(prefix, reference, [gold]) == [pytest.approx(0.0, abs=ATOL)]
    assert gold in oracle.optimal_actions(prefix, reference)
