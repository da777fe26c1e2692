"""Exact match and Kendall's τ (word descrambling), on whitespace tokens, in pure Python."""

from __future__ import annotations

from collections import deque
from typing import Any

from seqil.metrics.base import Metric, normalize_whitespace


class ExactMatchMetric(Metric):
    """1.0 when the prediction equals ANY reference after whitespace normalisation, else 0.

    Normalisation collapses runs of whitespace and strips the ends; case and punctuation
    count. ``compute`` (key ``exact_match``) is the fraction of examples that match.
    """

    name = "exact_match"

    def _prediction(self, prediction: Any, index: int | None) -> str:
        return normalize_whitespace(super()._prediction(prediction, index))

    def _references(self, reference: Any, index: int | None) -> list[str]:
        return [normalize_whitespace(r) for r in super()._references(reference, index)]

    def _compute(self, predictions: list[str], references: list[list[str]]) -> dict[str, float]:
        hits = sum(self._score(p, refs) for p, refs in zip(predictions, references, strict=True))
        return {"exact_match": hits / len(predictions)}

    def _score(self, prediction: str, references: list[str]) -> float:
        return 1.0 if prediction in references else 0.0


def count_inversions(values: list[int]) -> int:
    """Pairs i < j with values[i] > values[j], by merge sort in O(n log n).

    Rewards are computed for every sampled sequence during RL training, so this avoids the
    O(n²) pair loop (the tests check it against that loop).
    """
    if len(values) < 2:
        return 0
    inversions = 0
    width = 1
    current = list(values)
    n = len(current)
    # Bottom-up merge sort: no recursion limit for long inputs.
    while width < n:
        merged: list[int] = []
        for start in range(0, n, 2 * width):
            left = current[start : start + width]
            right = current[start + width : start + 2 * width]
            i = j = 0
            while i < len(left) and j < len(right):
                if left[i] <= right[j]:
                    merged.append(left[i])
                    i += 1
                else:
                    # right[j] precedes every remaining left item: one inversion each.
                    merged.append(right[j])
                    inversions += len(left) - i
                    j += 1
            merged.extend(left[i:])
            merged.extend(right[j:])
        current = merged
        width *= 2
    return inversions


def kendall_tau(prediction: list[str], reference: list[str]) -> float:
    """Kendall's τ between the predicted and the reference order of the reference's words.

    Definition (also for predictions that are not a permutation of the reference):

    1. Match words as a multiset: the k-th occurrence of a word in the prediction is the
       k-th occurrence of that word in the reference (so repeated words are never counted
       as swapped with each other). Predicted words left over are EXTRA, reference words
       never matched are MISSING.
    2. Over the N = len(reference) + #extra items, a pair of matched words is discordant
       when the prediction has them in the other order than the reference; every pair
       that involves a missing or an extra word counts as discordant too.
    3. τ = 1 − 2·D / (N(N−1)/2), in [−1, 1].

    For a permutation this is the classical τ (1 for the reference order, −1 reversed,
    about 0 for a random shuffle). A word dropped or added costs about 2/N, and an empty
    or completely wrong prediction scores −1, the minimum, rather than looking perfect.
    A reference of fewer than two words has no pair to order: 1.0 for an exact match
    (same token list), else 0.0.
    """
    m = len(reference)
    if m < 2:
        return 1.0 if prediction == reference else 0.0
    positions: dict[str, deque[int]] = {}
    for position, word in enumerate(reference):
        positions.setdefault(word, deque()).append(position)
    matched: list[int] = []
    extra = 0
    for word in prediction:
        queue = positions.get(word)
        if queue:
            matched.append(queue.popleft())
        else:
            extra += 1
    n_items = m + extra
    pairs = n_items * (n_items - 1) // 2
    k = len(matched)
    # Pairs not made of two matched words are exactly those touching an unmatched item.
    discordant = count_inversions(matched) + pairs - k * (k - 1) // 2
    return 1.0 - 2.0 * discordant / pairs


class KendallTauMetric(Metric):
    """Kendall's τ of the word order for descrambling; see :func:`kendall_tau`.

    ``compute`` (key ``kendall_tau``) is the mean over examples; with several references
    each example takes the maximum over them.
    """

    name = "kendall_tau"

    def _prediction(self, prediction: Any, index: int | None) -> list[str]:
        return super()._prediction(prediction, index).split()

    def _references(self, reference: Any, index: int | None) -> list[list[str]]:
        return [r.split() for r in super()._references(reference, index)]

    def _compute(
        self, predictions: list[list[str]], references: list[list[list[str]]]
    ) -> dict[str, float]:
        total = sum(self._score(p, refs) for p, refs in zip(predictions, references, strict=True))
        return {"kendall_tau": total / len(predictions)}

    def _score(self, prediction: list[str], references: list[list[str]]) -> float:
        return max(kendall_tau(prediction, reference) for reference in references)
