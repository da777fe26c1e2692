"""Hand-computed losses and Q* values for every oracle (worked out in the comments)."""

from __future__ import annotations

import math

import pytest

from seqil.oracles import get_oracle

EOS = 0
OTHER = 9  # not in any reference below


def q(
    name: str, prefix: list[int], reference: list[int], tokens: list[int], **options: object
) -> list[float]:
    oracle = get_oracle(name, EOS, **options)
    return oracle.cost_to_go(prefix, reference, tokens)


def test_hamming() -> None:
    oracle = get_oracle("hamming", EOS)
    assert oracle.loss([1, 2], [1, 3, 3]) == 2.0  # one mismatch + one missing
    assert oracle.loss([1, 2, 3, 4], [1, 2, 3]) == 1.0
    # prefix [1, 5] against [1, 2, 3]: one error so far, next gold is 3.
    assert q("hamming", [1, 5], [1, 2, 3], [3, 1, OTHER, EOS]) == [1.0, 2.0, 2.0, 2.0]
    assert oracle.optimal_actions([1, 5], [1, 2, 3]) == {3}
    # Past the end: stopping costs the overrun, every extra token one more.
    assert q("hamming", [1, 2, 3, 4], [1, 2, 3], [EOS, 1, OTHER]) == [1.0, 2.0, 2.0]
    assert oracle.optimal_actions([1, 2, 3, 4], [1, 2, 3]) == {EOS}


def test_kendall_tau() -> None:
    oracle = get_oracle("kendall_tau", EOS)
    assert oracle.loss([3, 2, 1], [1, 2, 3]) == 3.0  # all three pairs discordant
    assert oracle.loss([1, 2, 3], [1, 2, 3]) == 0.0
    # [1, 1] vs [1, 2] (w = 2): second 1 unmatched, position of 2 unmatched → 2·(1 + 1).
    assert oracle.loss([1, 1], [1, 2]) == 4.0
    assert oracle.loss([], []) == 0.0
    assert oracle.loss([5], []) == 1.0  # empty reference: w = 1
    # Prefix [2] vs [1, 2, 3]: R = {0, 2}, after(0) = 1, after(2) = 0 → V* = 1.
    # Q(1) = 1 + 0, Q(3) = 1 + #{r < 2} = 2, 2 is used up: 1 + w = 4, EOS: w·|R| = 6.
    assert q("kendall_tau", [2], [1, 2, 3], [1, 3, 2, OTHER, EOS]) == [1.0, 2.0, 4.0, 4.0, 6.0]
    assert oracle.optimal_actions([2], [1, 2, 3]) == {1}
    # Repeated tokens: [1] vs [1, 2, 1] matched position 0; next remaining is position 1.
    assert oracle.optimal_actions([1], [1, 2, 1]) == {2}
    assert oracle.optimal_actions([1, 2, 1], [1, 2, 1]) == {EOS}


def test_edit_distance_with_three_way_tie() -> None:
    oracle = get_oracle("edit_distance", EOS)
    assert oracle.loss([1, 3], [1, 2, 3]) == 1.0
    assert oracle.loss([], [1, 2]) == 2.0
    # Rows: D(ε) = [0,1,2,3], D([1]) = [1,0,1,2], D([1,3]) = [2,1,1,1]; m_t = 1 at k = 1,2,3:
    # y*_2 = 2 ([1,3,2,3]: drop the 3), y*_3 = 3 ([1,3,3]: one substitution) and EOS.
    assert q("edit_distance", [1, 3], [1, 2, 3], [2, 3, EOS, 1, OTHER]) == [1, 1, 1, 2, 2]
    assert oracle.optimal_actions([1, 3], [1, 2, 3]) == {2, 3, EOS}


def test_rouge_l() -> None:
    oracle = get_oracle("rouge_l", EOS)
    assert oracle.loss([1, 2], [1, 3, 2]) == pytest.approx(1 - 2 * 2 / 5)  # LCS 2, F1 = 0.8
    assert oracle.loss([], []) == 0.0
    assert oracle.loss([], [1]) == 1.0
    assert oracle.loss([1], []) == 1.0
    # Prefix [2, 1] vs [1, 2, 3, 4]: L = [0, 1, 1, 1, 1], F(k) = 2(L_k + 4 − k)/(10 − k)
    # = 0.8, 8/9, 0.75, 4/7, 1/3; wasted-token value max_k 2(L_k + 4 − k)/(11 − k) = 0.8.
    # Q(2) = 1 − 8/9; Q(1) = 1 − max(F(0), 0.8) = 0.2; Q(3) = 1 − max(F(2), 0.8) = 0.2:
    # for 3 and 4, wasting the token beats taking the formula's own continuation.
    costs = q("rouge_l", [2, 1], [1, 2, 3, 4], [2, 1, 3, 4, OTHER, EOS])
    assert costs == pytest.approx([1 / 9, 0.2, 0.2, 0.2, 0.2, 2 / 3])
    assert oracle.optimal_actions([2, 1], [1, 2, 3, 4]) == {2}
    # β = 2 (recall-weighted): loss([1], [1, 2]) = 1 − 5·1/(1 + 4·2).
    assert get_oracle("rouge_l", EOS, beta=2.0).loss([1], [1, 2]) == pytest.approx(1 - 5 / 9)


def test_rouge_l_empty_reference() -> None:
    oracle = get_oracle("rouge_l", EOS)
    assert oracle.optimal_actions([], []) == {EOS}
    assert not oracle.other_is_optimal([], [])
    # Once a token is out, every output scores 0: all actions tie, outsiders included.
    assert oracle.cost_to_go([3], [], [EOS, OTHER]) == [1.0, 1.0]
    assert oracle.optimal_actions([3], []) == {EOS}
    assert oracle.other_is_optimal([3], [])


def test_rouge_1() -> None:
    oracle = get_oracle("rouge_1", EOS)
    assert oracle.loss([1, 1, 1], [1, 2]) == pytest.approx(1 - 2 * 1 / 5)  # clipped overlap 1
    # Prefix [1, 3] vs [1, 1, 2] (m = 3): O = 1, U = 2. V* = 6/(2 + 2 + 3) = 6/7;
    # a wasted token: 6/(2 + 1 + 2 + 3) = 3/4; EOS: 2·1/(2 + 3) = 0.4.
    costs = q("rouge_1", [1, 3], [1, 1, 2], [1, 2, 3, OTHER, EOS])
    assert costs == pytest.approx([1 / 7, 1 / 7, 0.25, 0.25, 0.6])
    assert oracle.optimal_actions([1, 3], [1, 1, 2]) == {1, 2}
    assert oracle.optimal_actions([1, 3, 2, 1], [1, 1, 2]) == {EOS}
    # After both 1s are used, a third 1 is wasted.
    assert oracle.optimal_actions([1, 1], [1, 1, 2]) == {2}


def test_rouge_1_recall_is_degenerate() -> None:
    oracle = get_oracle("rouge_1", EOS, variant="recall")
    assert oracle.loss([1, 5, 5, 5], [1, 2]) == 0.5  # recall ignores length
    # Any token keeps every remaining unigram reachable: all non-EOS tokens cost 0.
    assert oracle.cost_to_go([1, 1], [1, 2], [1, 2, OTHER, EOS]) == [0.0, 0.0, 0.0, 0.5]
    assert oracle.optimal_actions([1, 1], [1, 2]) == {1, 2}
    assert oracle.other_is_optimal([1, 1], [1, 2])
    assert oracle.optimal_actions([2, 1], [1, 2]) == {1, 2, EOS}


def test_bleu() -> None:
    oracle = get_oracle("bleu", EOS)
    assert oracle.loss([1, 2, 3, 4], [1, 2, 3, 4]) == 0.0
    assert oracle.loss([5, 6], [1, 2]) == 1.0  # no unigram match
    assert oracle.loss([], []) == 0.0
    assert oracle.loss([], [1]) == 1.0
    # [1, 2] vs [1, 2, 3, 4]: p1 = 2/2, p2 = (1+1)/(1+1), p3 = p4 = (0+1)/(0+1) (no
    # hypothesis trigrams), BP = e^{1 − 4/2}.
    assert oracle.loss([1, 2], [1, 2, 3, 4]) == pytest.approx(1 - math.exp(-1))
    # [1, 2, 5, 3] vs [1, 2, 3]: p1 = 3/4, p2 = (1+1)/(3+1), p3 = (0+1)/(2+1), p4 = 1/2, BP = 1.
    expected = 1 - (0.75 * 0.5 * (1 / 3) * 0.5) ** 0.25
    assert oracle.loss([1, 2, 5, 3], [1, 2, 3]) == pytest.approx(expected)
    # A correct prefix: the remaining reference is a suffix, so Q̃(3) = 0 is exact.
    assert oracle.cost_to_go([1, 2], [1, 2, 3, 4], [3])[0] == pytest.approx(0.0)
    assert oracle.optimal_actions([1, 2], [1, 2, 3, 4]) == {3}


def test_gleu_best_suffix() -> None:
    oracle = get_oracle("gleu", EOS)
    # [1, 2, OTHER] + suffix of [1, 2, 3, 4], σ = 0..4 → 3/10, 4/10, 6/14, 8/18, 10/22:
    # the whole reference wins (1..4-gram matches 4 + 3 + 2 + 1 over 22 hypothesis n-grams).
    assert oracle.cost_to_go([1, 2], [1, 2, 3, 4], [OTHER]) == [pytest.approx(12 / 22)]
    assert oracle.claimed_suffix([1, 2], [1, 2, 3, 4], OTHER) == [1, 2, 3, 4]
    assert oracle.cost_to_go([1, 2], [1, 2, 3, 4], [3]) == [pytest.approx(0.0)]
    assert oracle.claimed_suffix([1, 2], [1, 2, 3, 4], 3) == [4]


def test_rouge_2_best_suffix() -> None:
    oracle = get_oracle("rouge_2", EOS)
    assert oracle.loss([1, 2, 3], [1, 2, 3]) == 0.0
    assert oracle.loss([1], [1]) == 1.0  # no bigrams on either side: rouge_score's 0
    # Prefix [1] then 3 vs [1, 2, 3]: σ = 0, 1, 2, 3 → F = 0, 0, 0.4, 2/3 ([1,3,1,2,3]: 2
    # matches, P = 2/4, R = 2/2). No completion does better (both reference bigrams must
    # follow the 3, so ≥ 5 tokens), so here the approximation is exact.
    assert oracle.cost_to_go([1], [1, 2, 3], [3]) == [pytest.approx(1 / 3)]
    assert oracle.claimed_suffix([1], [1, 2, 3], 3) == [1, 2, 3]
    assert oracle.optimal_actions([1], [1, 2, 3]) == {2}
