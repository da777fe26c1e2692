"""exact_match and kendall_tau: hand-computed values, a brute-force count, the classical τ."""

from __future__ import annotations

import itertools
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seqil.metrics import get_metric, kendall_tau
from seqil.metrics.ordering import count_inversions

# -- exact match ---------------------------------------------------------------------------


def test_exact_match_hand_computed() -> None:
    metric = get_metric("exact_match")
    assert metric.score("the cat sat", "the cat sat") == 1.0
    assert metric.score("  the  cat\tsat\n", "the cat sat") == 1.0  # whitespace normalised
    assert metric.score("The cat sat", "the cat sat") == 0.0  # case counts
    assert metric.score("the cat sat.", "the cat sat") == 0.0  # punctuation counts
    assert metric.score("", "") == 1.0
    assert metric.score("b", ["a", "b"]) == 1.0  # any reference
    assert metric.score("c", ["a", "b"]) == 0.0
    assert metric.score("Ça va", "Ça  va") == 1.0
    result = metric.compute(["a", "b c", "x"], ["a", ["q", "b  c"], "y"])
    assert result == {"exact_match": pytest.approx(2 / 3)}


# -- Kendall's tau -------------------------------------------------------------------------


def brute_tau(prediction: list[str], reference: list[str]) -> float:
    """The documented definition, literally: enumerate every pair of the N items."""
    if len(reference) < 2:
        return 1.0 if prediction == reference else 0.0
    seen: dict[str, int] = {}
    items: list[tuple[int | None, int | None]] = []  # (predicted rank, reference position)
    used: set[int] = set()
    for rank, word in enumerate(prediction):
        k = seen.get(word, 0)
        seen[word] = k + 1
        occurrences = [i for i, w in enumerate(reference) if w == word]
        if k < len(occurrences):
            items.append((rank, occurrences[k]))
            used.add(occurrences[k])
        else:
            items.append((rank, None))  # extra
    items += [(None, i) for i in range(len(reference)) if i not in used]  # missing
    concordant = discordant = 0
    for (pa, ra), (pb, rb) in itertools.combinations(items, 2):
        if None in (pa, ra, pb, rb):
            discordant += 1
        elif (pa - pb) * (ra - rb) > 0:
            concordant += 1
        else:
            discordant += 1
    return (concordant - discordant) / (concordant + discordant)


def classical_tau(order: list[int]) -> float:
    """τ_a of a permutation of distinct ranks: Σ sign(i−j)·sign(x_i−x_j) / (n(n−1)/2)."""
    n = len(order)
    total = sum(
        (1 if i < j else -1) * (1 if order[i] < order[j] else -1)
        for i in range(n)
        for j in range(n)
        if i != j
    )
    return total / (n * (n - 1))


@pytest.mark.parametrize(
    ("prediction", "reference", "expected"),
    [
        ("a b c d", "a b c d", 1.0),
        ("d c b a", "a b c d", -1.0),
        ("b a c d", "a b c d", 1 - 2 * 1 / 6),  # one adjacent swap
        ("c d a b", "a b c d", 1 - 2 * 4 / 6),
        ("a b c", "a b c d", 0.0),  # missing "d": its 3 pairs are discordant, 3 of 6
        ("a b c d e", "a b c d", 1 - 2 * 4 / 10),  # extra "e": 4 of 10 pairs
        ("", "a b c d", -1.0),  # nothing right
        ("w x y z", "a b c d", -1.0),  # no word right: 8 items, all 28 pairs discordant
        # Repeats match k-th to k-th: the→0, dog→4, saw→2, the→3, cat→1: 5 inversions of 10.
        ("the dog saw the cat", "the cat saw the dog", 0.0),
        ("the the cat", "the cat the", 1 - 2 * 1 / 3),
        ("a", "a", 1.0),  # fewer than two words: exact match or not
        ("b", "a", 0.0),
        ("a b", "a", 0.0),
        ("", "", 1.0),
        ("x", "", 0.0),
        ("  a   b ", "a b", 1.0),
    ],
)
def test_kendall_tau_hand_computed(prediction: str, reference: str, expected: float) -> None:
    metric = get_metric("kendall_tau")
    assert metric.score(prediction, reference) == pytest.approx(expected)
    assert brute_tau(prediction.split(), reference.split()) == pytest.approx(expected)


def test_kendall_tau_corpus_mean_and_multi_reference() -> None:
    metric = get_metric("kendall_tau")
    assert metric.score("b a", ["a b", "b a"]) == 1.0  # max over references
    result = metric.compute(["a b c d", "d c b a", "b a"], ["a b c d", "a b c d", ["a b", "b a"]])
    assert result == {"kendall_tau": pytest.approx((1 - 1 + 1) / 3)}
    assert metric.higher_is_better


def test_kendall_tau_permutations_match_the_classical_formula() -> None:
    rng = random.Random(1)
    words = [f"w{i}" for i in range(12)]
    for n in range(2, 12):
        for _ in range(10):
            order = list(range(n))
            rng.shuffle(order)
            prediction = [words[i] for i in order]
            assert kendall_tau(prediction, words[:n]) == pytest.approx(classical_tau(order))
    # and over every permutation of five words
    for perm in itertools.permutations(range(5)):
        assert kendall_tau([words[i] for i in perm], words[:5]) == pytest.approx(
            classical_tau(list(perm))
        )


_word = st.sampled_from(["the", "a", "cat", "dog", "sat", "on", "mat", "é", "猫"])


@settings(max_examples=300, deadline=None)
@given(st.lists(_word, max_size=9), st.lists(_word, max_size=9))
def test_kendall_tau_equals_brute_force(prediction: list[str], reference: list[str]) -> None:
    value = kendall_tau(prediction, reference)
    assert value == pytest.approx(brute_tau(prediction, reference), abs=1e-12)
    assert -1.0 <= value <= 1.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 20), max_size=40))
def test_count_inversions_equals_pair_count(values: list[int]) -> None:
    expected = sum(
        1 for i, j in itertools.combinations(range(len(values)), 2) if values[i] > values[j]
    )
    assert count_inversions(values) == expected


def test_kendall_tau_scores_shuffled_real_sentences() -> None:
    reference = "the committee approved its new budget on tuesday after long debate".split()
    assert kendall_tau(reference, reference) == 1.0
    assert kendall_tau(reference[::-1], reference) == -1.0
    one_dropped = reference[:5] + reference[6:]
    assert kendall_tau(one_dropped, reference) == pytest.approx(1 - 2 * 10 / 55)
