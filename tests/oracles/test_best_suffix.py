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
    """Q̃ is the BEST reference suffix, bounds brute force from above, and is exact where tight.

    - Q̃(s, a) equals a plain loop min_σ ℓ(ŷ_<t · a · y*_{m−σ+1..m}) (so a search that
      returns some suffix but not the best one fails), and the claimed suffix reaches it;
    - brute force over all completions is ≤ Q̃ (the direction ``exact = False`` promises);
    - in a state where Q̃ equals brute force for every action, the oracle's optimal set
      (and whether outside tokens are optimal) is brute force's.
    """
    oracle = _oracle(name)
    assert not oracle.exact
    m = len(reference)
    suffixes = [reference[m - sigma :] for sigma in range(m + 1)]
    tokens = [*sorted(set(reference)), OUTSIDE]
    approx = dict(zip(tokens, oracle.cost_to_go(prefix, reference, tokens), strict=True))
    brute: dict[int, float] = {}
    for token in tokens:
        best_suffix = min(oracle.loss(prefix + [token] + suffix, reference) for suffix in suffixes)
        assert approx[token] == pytest.approx(best_suffix, abs=ATOL)
        claimed = oracle.claimed_suffix(prefix, reference, token)
        assert claimed in suffixes
        assert approx[token] == pytest.approx(oracle.loss(prefix + [token] + claimed, reference))
        brute[token] = _brute_min(name, tuple(prefix), tuple(reference), token)
        assert brute[token] <= approx[token] + ATOL
    # EOS is exact: the loss of stopping now.
    assert oracle.cost_to_go(prefix, reference, [0]) == [oracle.loss(prefix, reference)]
    assert oracle.claimed_suffix(prefix, reference, 0) == []
    brute[0] = approx[0] = oracle.loss(prefix, reference)
    if all(approx[a] <= brute[a] + ATOL for a in approx):
        best = min(brute.values())
        optimal = {a for a, value in brute.items() if value <= best + ATOL}
        assert oracle.optimal_actions(prefix, reference) == optimal - {OUTSIDE}
        assert oracle.other_is_optimal(prefix, reference) == (OUTSIDE in optimal)


def test_gleu_bound_is_strict_off_the_reference_path() -> None:
    """A hand case where no reference suffix is optimal, so Q̃ > Q* (the bound is real).

    y* = [1, 2] (n-grams 1, 2, 12: three), state ε, token 2. GLEU = matches / max(hyp
    n-grams, 3). The reference suffixes after 2: [2] → 1/3, [2, 2] → 1/3, [2, 1, 2] → (2 + 1)/6
    = 1/2, so Q̃ = 1/2. But [2, 1] scores 2/3 (both unigrams, no bigram): Q* ≤ 1/3.
    """
    oracle = _oracle("gleu")
    assert oracle.cost_to_go([], [1, 2], [2]) == [pytest.approx(0.5)]
    assert oracle.claimed_suffix([], [1, 2], 2) == [1, 2]
    assert oracle.loss([2, 1], [1, 2]) == pytest.approx(1 / 3)
    assert _brute_min("gleu", (), (1, 2), 2) == pytest.approx(1 / 3)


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
