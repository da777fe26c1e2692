"""Every exact oracle equals brute force over all completions (docs/design.md §3.10).

Brute force: Q*(s, a) = min over completions c of loss(prefix · a · c), over the vocabulary
set(reference) ∪ {OUTSIDE}, completions of length ≤ m = |reference|. Why this is exact:

- Vocabulary. Every loss here only compares hypothesis tokens with reference tokens (or
  counts them), so renaming a token that is not in the reference into another such token
  never changes the loss; one outside token stands for all of them.
- Length. From any completion longer than m a token can be removed without raising the loss,
  so some optimal completion has length ≤ m:
  * hamming: the last token sits at a position ≥ m and costs 1 on its own;
  * edit_distance: an optimal alignment deletes ≥ |c| − m > 0 tokens of c; dropping one
    saves 1;
  * kendall_tau: ≥ 1 token of c is unmatched (≤ m tokens match); dropping the last
    occurrence of its type changes no other match and saves w;
  * rouge_l: some token of c is outside a fixed LCS; dropping it keeps the LCS and shortens
    ŷ, which does not lower F_β;
  * rouge_1: some type has more occurrences in ŷ than in y* and one of them lies in c
    (otherwise c alone would hold ≤ m clipped tokens); dropping it keeps the overlap.
"""

from __future__ import annotations

import itertools
import math
from functools import cache

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from seqil.oracles import get_oracle

OUTSIDE = 4  # a token that never occurs in the references below (they use 1..3)
ATOL = 1e-9

EXACT_CONFIGS: list[tuple[str, tuple[tuple[str, object], ...]]] = [
    ("hamming", ()),
    ("kendall_tau", ()),
    ("edit_distance", ()),
    ("rouge_l", ()),
    ("rouge_l", (("beta", 2.0),)),
    ("rouge_l", (("beta", 0.5),)),
    ("rouge_1", ()),
    ("rouge_1", (("beta", 2.0),)),
    ("rouge_1", (("variant", "recall"),)),
]
CONFIG_IDS = [name + "".join(f"-{k}={v}" for k, v in opts) for name, opts in EXACT_CONFIGS]

SETTINGS = settings(
    max_examples=80,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)


@cache
def _completions(vocab: tuple[int, ...], max_len: int) -> tuple[tuple[int, ...], ...]:
    return tuple(
        c for length in range(max_len + 1) for c in itertools.product(vocab, repeat=length)
    )


@cache
def brute_force(
    name: str, options: tuple, eos: int, prefix: tuple[int, ...], reference: tuple[int, ...]
) -> dict[int, float]:
    """Q*(prefix, a) for a in set(reference) ∪ {OUTSIDE, EOS}, by enumeration."""
    oracle = get_oracle(name, eos, **dict(options))
    vocab = tuple(sorted(set(reference))) + (OUTSIDE,)
    completions = _completions(vocab, len(reference))
    q = {eos: oracle.loss(list(prefix), list(reference))}
    for token in vocab:
        head = list(prefix) + [token]
        q[token] = min(oracle.loss(head + list(c), list(reference)) for c in completions)
    return q


def brute_optimal(q: dict[int, float], eos: int) -> tuple[set[int], bool]:
    best = min(q.values())
    tokens = {a for a, v in q.items() if v <= best + ATOL}
    return tokens - {OUTSIDE}, OUTSIDE in tokens


@st.composite
def cases(draw: st.DrawFn) -> tuple[list[int], list[int], int]:
    """(prefix, reference, eos): wrong, gold, near-gold, over-long prefixes, repeats, empties."""
    reference = draw(st.lists(st.integers(1, 3), max_size=4))
    kind = draw(st.sampled_from(["random", "gold", "edited"]))
    if kind == "random":
        prefix = draw(st.lists(st.integers(1, OUTSIDE), max_size=6))
    else:
        prefix = reference[: draw(st.integers(0, len(reference)))]
        if kind == "edited":
            where = draw(st.integers(0, len(prefix)))
            op = draw(st.sampled_from(["insert", "delete", "replace"]))
            token = draw(st.integers(1, OUTSIDE))
            if op == "insert":
                prefix.insert(where, token)
            elif prefix:
                where = min(where, len(prefix) - 1)
                if op == "delete":
                    del prefix[where]
                else:
                    prefix[where] = token
            prefix += draw(st.lists(st.integers(1, OUTSIDE), max_size=2))
    eos = draw(st.sampled_from([0, 9]))
    return prefix, reference, eos


@pytest.mark.parametrize(("name", "options"), EXACT_CONFIGS, ids=CONFIG_IDS)
@SETTINGS
@given(case=cases())
def test_per_example_equals_brute_force(name: str, options: tuple, case: tuple) -> None:
    prefix, reference, eos = case
    oracle = get_oracle(name, eos, **dict(options))
    assert oracle.exact
    q = brute_force(name, options, eos, tuple(prefix), tuple(reference))
    # 1..3 may or may not occur in the reference; 4 and 5 never do.
    candidates = [eos, 1, 2, 3, OUTSIDE, 5]
    got = oracle.cost_to_go(prefix, reference, candidates)
    expected = [q.get(a, q[OUTSIDE]) for a in candidates]
    assert got == pytest.approx(expected, abs=ATOL)
    optimal, outside_optimal = brute_optimal(q, eos)
    assert oracle.optimal_actions(prefix, reference) == optimal
    assert oracle.other_is_optimal(prefix, reference) == outside_optimal


@pytest.mark.parametrize(("name", "options"), EXACT_CONFIGS, ids=CONFIG_IDS)
@SETTINGS
@given(rows=st.lists(cases(), min_size=1, max_size=3), pad=st.sampled_from([0, -100, 7]))
def test_label_equals_brute_force(name: str, options: tuple, rows: list, pad: int) -> None:
    """dense / optimal_mask / targets of every state of every row against brute force."""
    eos = rows[0][2]
    oracle = get_oracle(name, eos, **dict(options))
    steps = max(len(p) for p, _, _ in rows) + 1
    width = max(len(r) for _, r, _ in rows) + 1
    prefixes = torch.full((len(rows), steps), pad)
    references = torch.full((len(rows), width), pad)
    for b, (prefix, reference, _) in enumerate(rows):
        prefixes[b, : len(prefix)] = torch.tensor(prefix, dtype=torch.long)
        references[b, : len(reference)] = torch.tensor(reference, dtype=torch.long)
    labels = oracle.label(
        prefixes,
        torch.tensor([len(p) for p, _, _ in rows]),
        references,
        torch.tensor([len(r) for _, r, _ in rows]),
    )
    vocab = max(eos, OUTSIDE) + 1
    dense = labels.dense(vocab)
    mask = labels.optimal_mask(vocab)
    targets = labels.targets(ignore_index=-100)
    for b, (prefix, reference, _) in enumerate(rows):
        for t in range(steps + 1):
            if t > len(prefix):
                assert not labels.valid[b, t]
                assert targets[b, t] == -100
                assert not mask[b, t].any()
                continue
            assert labels.valid[b, t]
            q = brute_force(name, options, eos, tuple(prefix[:t]), tuple(reference))
            row = [q.get(a, q[OUTSIDE]) for a in range(vocab)]
            assert dense[b, t].tolist() == pytest.approx(row, abs=ATOL)
            best = min(row)
            assert mask[b, t].tolist() == [v <= best + ATOL for v in row]
            # Exact oracles break ties towards stopping, then the earliest reference position.
            expected_target = (
                eos
                if q[eos] <= best + ATOL
                else next((y for y in reference if q[y] <= best + ATOL), -100)
            )
            assert targets[b, t] == expected_target


def test_brute_force_bound_is_not_binding() -> None:
    """Sanity check of the length argument: allowing m + 2 tokens never finds anything better."""
    cases_ = [([4, 1], [1, 2, 1]), ([2, 2, 2], [2, 3]), ([], [3, 1, 3, 2]), ([1, 4, 4, 4], [1])]
    for name, options in EXACT_CONFIGS:
        for prefix, reference in cases_:
            oracle = get_oracle(name, 0, **dict(options))
            vocab = tuple(sorted(set(reference))) + (OUTSIDE,)
            for token in vocab:
                longer = min(
                    oracle.loss(prefix + [token] + list(c), reference)
                    for c in _completions(vocab, len(reference) + 2)
                )
                q = brute_force(name, options, 0, tuple(prefix), tuple(reference))[token]
                assert math.isclose(longer, q, abs_tol=ATOL), (name, prefix, reference, token)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    prefix=st.lists(st.integers(1, OUTSIDE), max_size=6),
    reference=st.lists(st.integers(1, 3), min_size=1, max_size=5),
)
def test_rouge_l_f1_never_stops_while_copying_the_reference_would_pay(prefix, reference) -> None:
    """Why the exact ROUGE-L F1 expert (the one DAgger and AggreVaTe learn summarisation
    from) almost never says EOS at a summariser's own states: appending the whole reference
    to a prefix of n tokens with LCS L makes the LCS m, so F goes from 2L / (n + m) to at
    least 2m / (n + 2m), which is larger whenever L (n + 2m) < m (n + m) — for n = m,
    whenever L < 2m / 3, far above a tiny summariser's LCS. EOS is then never optimal."""
    from seqil.oracles.rouge import lcs_length

    eos = 0
    oracle = get_oracle("rouge_l", eos_id=eos)
    n, m, lcs = len(prefix), len(reference), lcs_length(prefix, reference)
    stop = 2 * lcs / (n + m)
    copied = 2 * lcs_length([*prefix, *reference], reference) / (n + 2 * m)
    assert copied >= 2 * m / (n + 2 * m) - 1e-12
    if lcs * (n + 2 * m) < m * (n + m):
        assert copied > stop
        assert eos not in oracle.optimal_actions(prefix, reference)
