"""The span oracle (docs/design.md §3.11) is exact: brute force, seqeval, hand cases, paths.

Brute force: Q*(s, a) = min over completions c of loss(prefix · a · c) over the tags and one
non-tag token, completions of length ≤ m − len(prefix · a) + 1 (a longer one has a tag past
the m-th, which the metric drops and the length term charges, so removing it never raises
the loss). With IOB2 constraints the completions are restricted to valid continuations
(``I-X`` only after ``B-X`` / ``I-X``) and only the allowed actions are compared.
"""

from __future__ import annotations

import itertools
from functools import cache

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from seqeval.metrics.sequence_labeling import get_entities

from seqil.errors import SeqilError
from seqil.oracles import get_oracle

EOS = 1
TAGS = {2: "O", 3: "B-A", 4: "I-A", 5: "B-B", 6: "I-B"}
NON_TAG = 7
OUT, BA, IA, BB, IB = 2, 3, 4, 5, 6
ORACLE = get_oracle("span", EOS, tags=TAGS)
SETTINGS = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)


def allowed_after(previous: int | None, token: int) -> bool:
    """IOB2 constraints: I-X only after B-X or I-X."""
    name = TAGS.get(token, "O")
    if not name.startswith("I-"):
        return True
    before = TAGS.get(previous, "O") if previous is not None else "O"
    return before != "O" and before[2:] == name[2:]


def valid(sequence: tuple[int, ...], previous: int | None) -> bool:
    for token in sequence:
        if not allowed_after(previous, token):
            return False
        previous = token
    return True


@cache
def _completions(length: int) -> tuple[tuple[int, ...], ...]:
    vocab = (*TAGS, NON_TAG)
    return tuple(c for n in range(length + 1) for c in itertools.product(vocab, repeat=n))


@cache
def brute_force(
    prefix: tuple[int, ...], reference: tuple[int, ...], constrained: bool
) -> dict[int, float]:
    q = {EOS: ORACLE.loss(list(prefix), list(reference))}
    for token in (*TAGS, NON_TAG):
        head = (*prefix, token)
        room = max(len(reference) - len(head), 0) + 1
        options = [c for c in _completions(room) if not constrained or valid(c, head[-1])]
        q[token] = min(ORACLE.loss(list(head + c), list(reference)) for c in options)
    return q


def gold_sequences(max_size: int = 5) -> st.SearchStrategy[list[int]]:
    """Valid IOB2 gold tag sequences (what the NER task's loader produces)."""

    def repair(tags: list[int]) -> list[int]:
        out: list[int] = []
        for tag in tags:
            out.append(tag if allowed_after(out[-1] if out else None, tag) else tag - 1)
        return out

    return st.lists(st.sampled_from([OUT, BA, IA, BB, IB]), max_size=max_size).map(repair)


prefixes = st.lists(st.sampled_from([OUT, BA, IA, BB, IB, NON_TAG]), max_size=6)


def _check(prefix: list[int], reference: list[int], constrained: bool) -> None:
    want = brute_force(tuple(prefix), tuple(reference), constrained)
    python = ORACLE.state_costs(prefix, reference)
    batched = ORACLE.state_costs_batch([prefix], [reference])[0]
    previous = prefix[-1] if prefix else None
    for token, cost in want.items():
        if constrained and token != EOS and not allowed_after(previous, token):
            continue
        assert python.cost(token) == pytest.approx(cost), (prefix, reference, token, "python")
        assert batched.cost(token) == pytest.approx(cost), (prefix, reference, token, "batched")


@SETTINGS
@given(reference=gold_sequences(), prefix=prefixes, constrained=st.booleans())
def test_matches_brute_force(reference: list[int], prefix: list[int], constrained: bool) -> None:
    _check(prefix[: len(reference) + 1], reference, constrained)


@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize(
    ("prefix", "reference"),
    [
        ([BA, IB], [BA, IA, OUT]),  # an I- continuing a wrong type (starts a B chunk)
        ([BB, IB], [BB, IB, IB, OUT]),  # a chunk still running towards its gold end
        ([BA], [OUT, BA, IA]),  # a chunk opened one word early
        ([OUT, BA, IA, IA], [OUT, BA, IA, OUT, OUT]),  # a chunk left open past its gold end
        ([BA, IA, IA], [BA, IA, BA, OUT]),  # runs into the next gold chunk of the same type
        ([IA], [BA, IA]),  # a lenient I- start that matches a gold chunk's start
        ([OUT], [BA, IA, OUT]),  # the gold chunk's start missed
        ([BA, OUT, IA], [BA, OUT, BA]),  # an I- after OUT (lenient start) where a gold B- starts
        ([NON_TAG, BA], [OUT, BA, OUT]),  # a token that is not a tag reads as OUT
        ([BA, IA, OUT], [BA, IA, OUT]),  # complete: only EOS is optimal
        ([BA, IA, OUT, OUT], [BA, IA, OUT]),  # past the end: one more per extra tag
    ],
)
def test_wrong_prefixes_match_brute_force(
    prefix: list[int], reference: list[int], constrained: bool
) -> None:
    _check(prefix, reference, constrained)


def _seqeval_loss(hypothesis: list[int], reference: list[int]) -> int:
    m = len(reference)
    names = [TAGS.get(t, "O") for t in hypothesis[:m]] + ["O"] * (m - len(hypothesis))
    predicted = set(get_entities(names))
    gold = set(get_entities([TAGS[t] for t in reference]))
    return len(predicted ^ gold) + abs(len(hypothesis) - m)


@SETTINGS
@given(
    reference=gold_sequences(7), hypothesis=st.lists(st.sampled_from([*TAGS, NON_TAG]), max_size=8)
)
def test_loss_is_seqeval_fp_plus_fn(reference: list[int], hypothesis: list[int]) -> None:
    """The loss reads spans exactly as the task's metric (seqeval's default mode) does."""
    assert ORACLE.loss(hypothesis, reference) == _seqeval_loss(hypothesis, reference)


def test_hand_case_where_hamming_and_span_disagree() -> None:
    """Gold ``B-A I-A O``, prefix ``O``: the gold chunk is lost. Hamming still wants the
    gold ``I-A`` (one wrong tag either way), but ``I-A`` after ``O`` opens a chunk at word
    2 that matches nothing: span loss 2 (FN + FP) against 1 for ``O``."""
    reference, prefix = [BA, IA, OUT], [OUT]
    hamming = get_oracle("hamming", EOS)
    assert hamming.optimal_actions(prefix, reference) == {IA}
    costs = ORACLE.state_costs(prefix, reference)
    assert costs.cost(OUT) == 1.0  # FN
    assert costs.cost(IA) == 2.0  # FN + FP
    assert costs.cost(BA) == 2.0
    assert ORACLE.optimal_actions(prefix, reference) == {OUT}
    # Past the lost chunk both oracles agree again: gold OUT at word 3.
    assert (
        hamming.optimal_actions([OUT, OUT], reference)
        == ORACLE.optimal_actions([OUT, OUT], reference)
        == {OUT}
    )


def test_batched_matches_per_example_on_random_batches() -> None:
    """Rows of different lengths, roll-ins finished by EOS, prefixes past the reference,
    references with a trailing EOS, padding of any value."""
    generator = torch.Generator().manual_seed(0)
    size, steps, width = 24, 9, 8
    tokens = torch.tensor([OUT, BA, IA, BB, IB, NON_TAG])
    prefixes = tokens[torch.randint(0, 6, (size, steps), generator=generator)]
    references = tokens[torch.randint(0, 5, (size, width), generator=generator)]
    lengths = torch.randint(0, steps + 1, (size,), generator=generator)
    ref_lengths = torch.randint(0, width + 1, (size,), generator=generator)
    prefixes[::5, 3] = EOS  # some roll-ins end early
    references[1::4, -1] = EOS
    ref_lengths[1::4] = width
    labels = ORACLE.label(prefixes, lengths, references, ref_lengths)
    assert labels.ref_tokens.shape == (size, len(TAGS))
    for b in range(size):
        reference = references[b, : ref_lengths[b]].tolist()
        if reference and reference[-1] == EOS:
            reference = reference[:-1]
        prefix = prefixes[b, : lengths[b]].tolist()
        if EOS in prefix:
            prefix = prefix[: prefix.index(EOS)]
        for t, expected in enumerate(ORACLE.label_python(prefix, reference)):
            assert bool(labels.valid[b, t])
            for k, token in enumerate(labels.ref_tokens[b].tolist()):
                assert labels.ref_costs[b, t, k].item() == expected.cost(token), (b, t, token)
            assert labels.other_cost[b, t].item() == expected.other
            assert labels.eos_cost[b, t].item() == expected.eos


@SETTINGS
@given(reference=gold_sequences(8))
def test_teacher_forced_targets_are_the_gold_tags(reference: list[int]) -> None:
    """On the reference's own prefixes the expert names the gold tag, then EOS."""
    m = len(reference)
    labels = ORACLE.label(
        torch.tensor([reference + [EOS]]), torch.tensor([m + 1]),
        torch.tensor([reference + [EOS]]), torch.tensor([m + 1]),
    )  # fmt: skip
    assert labels.targets()[0, : m + 1].tolist() == reference + [EOS]
    assert labels.eos_cost[0, m].item() == 0.0


def test_ties_resolve_towards_o_and_b() -> None:
    """Continuing a chunk that can no longer match ties with OUT; a lenient I- start ties
    with B-: the hard target is OUT / B- (valid IOB2)."""
    labels = ORACLE.label(
        torch.tensor([[BB, OUT, OUT]]),
        torch.tensor([1]),
        torch.tensor([[OUT, OUT, OUT]]),
        torch.tensor([3]),
    )
    costs = dict(zip(labels.ref_tokens[0].tolist(), labels.ref_costs[0, 1].tolist(), strict=True))
    assert costs[IB] == costs[OUT] == 1.0
    assert labels.targets()[0, 1].item() == OUT
    labels = ORACLE.label(
        torch.tensor([[OUT]]), torch.tensor([0]), torch.tensor([[BA, OUT]]), torch.tensor([2])
    )
    costs = dict(zip(labels.ref_tokens[0].tolist(), labels.ref_costs[0, 0].tolist(), strict=True))
    assert costs[IA] == costs[BA] == 0.0
    assert labels.targets()[0, 0].item() == BA


def test_cursor_matches_label_targets() -> None:
    generator = torch.Generator().manual_seed(1)
    size, steps, width = 32, 8, 7
    tokens = torch.tensor([OUT, BA, IA, BB, IB, NON_TAG])
    references = tokens[torch.randint(0, 5, (size, width), generator=generator)]
    ref_lengths = torch.randint(0, width + 1, (size,), generator=generator)
    prefixes = tokens[torch.randint(0, 6, (size, steps), generator=generator)]
    lengths = torch.randint(0, steps + 1, (size,), generator=generator)
    expected = ORACLE.label(prefixes, lengths, references, ref_lengths).targets(ignore_index=-1)
    cursor = ORACLE.expert_cursor(references, ref_lengths)
    for t in range(steps + 1):
        live = t <= lengths
        want = torch.where(expected[:, t] < 0, EOS, expected[:, t])
        assert torch.equal(cursor.actions()[live], want[live]), t
        if t < steps:
            cursor.advance(prefixes[:, t], t < lengths)


@pytest.mark.parametrize(
    ("tags", "match"),
    [
        ({}, "non-empty mapping"),
        ({2: "B-A", 3: "I-A"}, "need an 'O'"),
        ({2: "O", 3: "I-A"}, "I-A has no B-A"),
        ({2: "O", 3: "S-A"}, "not an IOB2 tag"),
        ({2: "O", 3: "O"}, "same tag"),
        ({1: "O", 3: "B-A"}, "not a tag token id"),
        ({"x": "O"}, "not an integer"),
    ],
)
def test_bad_tag_sets(tags: dict, match: str) -> None:
    with pytest.raises(SeqilError, match=match):
        get_oracle("span", EOS, tags=tags)


def test_empty_shapes() -> None:
    empty = ORACLE.label(
        torch.zeros(0, 3, dtype=torch.long),
        torch.zeros(0, dtype=torch.long),
        torch.zeros(0, 2, dtype=torch.long),
        torch.zeros(0, dtype=torch.long),
    )
    assert empty.ref_costs.shape == (0, 4, len(TAGS))
    labels = ORACLE.label(
        torch.zeros(2, 0, dtype=torch.long),
        torch.zeros(2, dtype=torch.long),
        torch.zeros(2, 0, dtype=torch.long),
        torch.zeros(2, dtype=torch.long),
    )
    assert labels.eos_cost.tolist() == [[0.0], [0.0]]
    assert labels.targets().tolist() == [[EOS], [EOS]]
