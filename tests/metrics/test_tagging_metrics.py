"""span_f1 must equal seqeval; token_accuracy against hand-computed values."""

from __future__ import annotations

import random

import pytest
from seqeval.metrics import f1_score, precision_score, recall_score
from seqeval.scheme import IOB2

from seqil.errors import SeqilError
from seqil.metrics import get_metric

# WNUT-17-style sentences (tags for tokens such as "@paris_hilton is in new york tonight").
GOLD = [
    "B-person O O B-location I-location O",
    "O O O O",
    "B-corporation O B-product I-product O",
    "O B-creative-work I-creative-work I-creative-work O O B-person",
    "B-group I-group O O O B-location",
    "O O O",
    "B-person I-person O B-person",
    "O O B-location O O O O",
]
PRED = [
    "B-person O O B-location I-location O",  # perfect
    "O O O O",  # perfect, no entities
    "B-corporation O B-product O O",  # product span too short
    "O I-creative-work I-creative-work I-creative-work O O B-person",  # I- after O
    "B-group I-group O O O B-person",  # wrong type
    "B-location B-group O",  # spurious entities
    "B-person I-person O",  # too short: last entity missing (padded with O)
    "O O B-location O O O O O B-person",  # too long: the extra entity is cut
]


def _aligned(pred: list[str], n: int) -> list[str]:
    return (pred + ["O"] * n)[:n]


def _seqeval(y_true: list[list[str]], y_pred: list[list[str]], **kw: object) -> dict:
    return {
        "span_f1": f1_score(y_true, y_pred, **kw),
        "span_precision": precision_score(y_true, y_pred, **kw),
        "span_recall": recall_score(y_true, y_pred, **kw),
    }


def _random_tags(rng: random.Random, n: int) -> list[str]:
    types = ["person", "location", "group"]
    return [
        rng.choice(["O", "O", "O", f"B-{rng.choice(types)}", f"I-{rng.choice(types)}"])
        for _ in range(n)
    ]


@pytest.mark.parametrize("zero_division", [0, 1])
def test_span_f1_equals_seqeval(zero_division: int) -> None:
    y_true = [g.split() for g in GOLD]
    y_pred = [_aligned(p.split(), len(t)) for p, t in zip(PRED, y_true, strict=True)]
    metric = get_metric("span_f1", zero_division=zero_division)
    expected = _seqeval(y_true, y_pred, zero_division=zero_division)
    assert metric.compute(PRED, GOLD) == expected
    for pred, gold, t, p in zip(PRED, GOLD, y_true, y_pred, strict=True):
        assert metric.score(pred, gold) == f1_score([t], [p], zero_division=zero_division)


def test_span_f1_known_values() -> None:
    metric = get_metric("span_f1")
    result = metric.compute(PRED, GOLD)
    # Gold entities 11; predicted 12 (an I- after O starts one in default mode); correct 8:
    # s0 2, s2 1, s3 2, s4 1, s6 1 (second person missing), s7 1 (extra person cut).
    assert result["span_precision"] == pytest.approx(8 / 12)
    assert result["span_recall"] == pytest.approx(8 / 11)
    assert metric.score("O O O O", "O O O O") == 1.0  # no entities, none predicted
    assert get_metric("span_f1", zero_division=0).score("O O", "O O") == 0.0  # seqeval default
    assert metric.score("B-x O", "O O") == 0.0
    assert metric.score("O O", "B-x O") == 0.0


def test_span_f1_random_sequences_equal_seqeval() -> None:
    rng = random.Random(0)
    y_true = [_random_tags(rng, rng.randint(1, 12)) for _ in range(300)]
    y_pred = [_random_tags(rng, len(t)) for t in y_true]
    assert get_metric("span_f1", zero_division=0).compute(y_pred, y_true) == _seqeval(
        y_true, y_pred, zero_division=0
    )
    strict = get_metric("span_f1", mode="strict", zero_division=0).compute(y_pred, y_true)
    assert strict == _seqeval(y_true, y_pred, zero_division=0, mode="strict", scheme=IOB2)


def test_span_f1_strict_iob2() -> None:
    gold = ["B-loc I-loc O"]
    pred = ["I-loc I-loc O"]  # a span without B-: counts by default, not under strict IOB2
    assert get_metric("span_f1").compute(pred, gold)["span_f1"] == 1.0
    strict = get_metric("span_f1", mode="strict")
    assert strict.compute(pred, gold)["span_f1"] == 0.0
    assert strict.compute(pred, gold) == _seqeval(
        [gold[0].split()], [pred[0].split()], mode="strict", scheme=IOB2, zero_division=1
    )
    # A scheme alone implies strict mode.
    assert get_metric("span_f1", scheme="IOB2").score(pred[0], gold[0]) == 0.0
    with pytest.raises(SeqilError, match="not valid"):
        strict.score("S-loc O O", gold[0])
    with pytest.raises(SeqilError, match="example 1: .*not valid.*Q"):
        strict.compute(["B-loc O", "O Q"], ["B-loc O", "O O"])


def test_span_f1_options_checked() -> None:
    with pytest.raises(SeqilError, match="mode"):
        get_metric("span_f1", mode="lenient")
    with pytest.raises(SeqilError, match="scheme"):
        get_metric("span_f1", scheme="XYZ")
    with pytest.raises(SeqilError, match="strict"):
        get_metric("span_f1", mode="default", scheme="IOB2")
    with pytest.raises(SeqilError, match="zero_division"):
        get_metric("span_f1", zero_division=0.5)


def test_span_f1_input_shapes() -> None:
    metric = get_metric("span_f1")
    gold = "B-person I-person O B-location"
    as_list = gold.split()
    assert metric.score(as_list, as_list) == 1.0  # tag lists, one reference
    assert metric.score(gold, [gold, "O O O O"]) == 1.0  # several references: the first
    assert metric.score(gold, ["O O O O", gold]) == 0.0  # ... only the first
    assert metric.score(gold, [as_list, ["O"] * 4]) == 1.0
    assert metric.score("B-x", [["O"], ["B-x"]]) == 0.0  # one-tag references as lists
    assert metric.score("B-x", ["B-x"]) == 1.0  # a list of bare tags is ONE reference
    assert metric.compute([as_list, gold], [gold, [as_list]])["span_f1"] == 1.0
    with pytest.raises(SeqilError, match="example 1: empty list of references"):
        metric.compute([gold, gold], [gold, []])
    with pytest.raises(SeqilError, match="example 0: prediction"):
        metric.compute([3], [gold])


# -- token accuracy ------------------------------------------------------------------------


def test_token_accuracy_hand_computed() -> None:
    metric = get_metric("token_accuracy")
    assert metric.score("a b c d", "a b c d") == 1.0
    assert metric.score("a x c d", "a b c d") == 0.75
    assert metric.score("a b", "a b c d") == 0.5  # missing tokens are errors
    assert metric.score("a b c d e f", "a b c d") == pytest.approx(4 / 6)  # so are extra ones
    assert metric.score("b c d", "a b c d") == 0.0  # positional, not alignment
    assert metric.score("", "") == 1.0
    assert metric.score("", "a") == 0.0
    assert metric.score("a  b\tc", " a b c ") == 1.0  # whitespace tokens
    assert metric.score("a b", ["x y", "a y", "a b"]) == 1.0  # best reference
    # Micro average: 3 of 4, 1 of 2 (best reference), 0 of 3 (max length) → 4 / 9.
    result = metric.compute(["a b c x", "p q", "z"], ["a b c d", ["p r s", "p r"], "u v w"])
    assert result == {"token_accuracy": pytest.approx(4 / 9)}
    assert metric.compute(["", ""], ["", ""]) == {"token_accuracy": 1.0}
    assert metric.score("O B-x", "O B-x") == 1.0


def test_token_accuracy_unicode() -> None:
    metric = get_metric("token_accuracy")
    assert metric.score("Ça va très bien", "Ça va bien merci") == 0.5
    assert metric.score("東京 に 行く", "東京 へ 行く") == pytest.approx(2 / 3)
