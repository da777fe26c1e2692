"""Tagging metrics: entity-level F1 (seqeval), the span margin reward and token accuracy.

``span_f1`` and ``span_margin`` take an example as a space-separated tag string
(``"B-person I-person O"``) or as a list of tags (``["B-person", "I-person", "O"]``). A
reference is one of those, or several of them:

- a string, or a list of strings none of which contains whitespace, is ONE tag sequence;
- a list whose items are lists of tags, or strings with whitespace, is SEVERAL references.

So ``["B-x O", "O O"]`` is two references while ``["B-x", "O"]`` is one two-tag
reference; to give several one-tag references, write them as lists: ``[["B-x"], ["O"]]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from seqil.errors import SeqilError
from seqil.metrics.base import Metric

SEQEVAL_SCHEMES = ("IOB1", "IOB2", "IOE1", "IOE2", "IOBES", "BILOU")


class _TagInputs(Metric):
    """Input normalisation for tag sequences (see the module docstring)."""

    def _tags(self, value: Any, what: str, index: int | None) -> list[str]:
        if isinstance(value, str):
            return value.split()
        if isinstance(value, Sequence) and all(isinstance(t, str) for t in value):
            return list(value)
        raise SeqilError(
            f"{self._where(index)}: {what} must be a tag string or a list of tag strings, "
            f"got {type(value).__name__}"
        )

    def _prediction(self, prediction: Any, index: int | None) -> list[str]:
        return self._tags(prediction, "prediction", index)

    def _references(self, reference: Any, index: int | None) -> list[list[str]]:
        if isinstance(reference, str):
            return [reference.split()]
        if not isinstance(reference, Sequence):
            raise SeqilError(
                f"{self._where(index)}: reference must be a tag string, a list of tags or a "
                f"list of references, got {type(reference).__name__}"
            )
        if len(reference) == 0:
            raise SeqilError(f"{self._where(index)}: empty list of references")
        several = any(
            not isinstance(item, str) or any(ch.isspace() for ch in item) for item in reference
        )
        if not several:
            return [list(reference)]
        return [self._tags(item, f"reference {k}", index) for k, item in enumerate(reference)]


def _aligned(prediction: list[str], length: int) -> list[str]:
    """The prediction cut or padded with ``O`` to ``length`` tags.

    seqeval needs equal lengths. A generated tag sequence may stop early or run on; the
    tags past the reference have no token to label (dropped), and the missing ones are
    read as "outside" (so a gold entity there counts as missed, a false negative).
    """
    if len(prediction) >= length:
        return prediction[:length]
    return prediction + ["O"] * (length - len(prediction))


def _span_options(name: str, mode: str | None, scheme: str | None) -> tuple[bool, str | None, Any]:
    """Check the span metrics' ``mode`` / ``scheme``: (strict, scheme name, seqeval scheme)."""
    if mode not in (None, "default", "strict"):
        raise SeqilError(
            f"metric {name!r}: option 'mode' must be 'default' or 'strict', got {mode!r}"
        )
    if scheme is not None and mode == "default":
        raise SeqilError(f"metric {name!r}: option 'scheme' needs mode='strict'")
    strict = mode == "strict" or scheme is not None
    if not strict:
        return False, scheme, None
    scheme = scheme or "IOB2"
    if scheme not in SEQEVAL_SCHEMES:
        raise SeqilError(
            f"metric {name!r}: unknown scheme {scheme!r}; expected one of: "
            + ", ".join(SEQEVAL_SCHEMES)
        )
    from seqeval import scheme as seqeval_scheme

    return True, scheme, getattr(seqeval_scheme, scheme)


class SpanF1Metric(_TagInputs):
    """Entity-level (span) micro F1, precision and recall from seqeval.

    Keys ``span_f1``, ``span_precision``, ``span_recall``: seqeval's micro averages over
    all entities of the corpus (not a mean of sentence scores); ``score`` is the F1 of one
    example. With several references only the FIRST is used: corpus-level F1 over a max
    per example is not a well-defined count, and tagging data has one gold sequence.
    Predictions are cut / padded with ``O`` to the reference's length (see ``_aligned``).

    Options:

    - ``mode``: ``"default"`` (seqeval's default, conlleval-compatible: an ``I-`` after
      ``O`` starts an entity) or ``"strict"`` (seqeval's strict mode: only spans valid in
      ``scheme`` count; an invalid tag raises an error).
    - ``scheme``: one of IOB1, IOB2 (default in strict mode), IOE1, IOE2, IOBES, BILOU.
      Giving a scheme implies strict mode.
    - ``zero_division`` (default 1): the value of a precision with no predicted entities
      and of a recall with no gold entities. seqeval's default is 0 (with a warning); we
      default to 1 so that an example with no entities, tagged all ``O``, scores 1.0 and
      not 0.0 (it is a perfect answer, and this is also a reward). An F1 is 0 whenever one
      side has entities and the other has none, either way. Pass ``zero_division=0`` to
      reproduce seqeval's default numbers exactly.
    """

    name = "span_f1"

    def __init__(
        self, *, mode: str | None = None, scheme: str | None = None, zero_division: int = 1
    ) -> None:
        if zero_division not in (0, 1):
            raise SeqilError(
                f"metric 'span_f1': option 'zero_division' must be 0 or 1, got {zero_division!r}"
            )
        self.strict, self.scheme, self._scheme = _span_options(self.name, mode, scheme)
        self.zero_division = int(zero_division)
        if self.strict:
            from seqeval.metrics.v1 import precision_recall_fscore_support
        else:
            from seqeval.metrics.sequence_labeling import precision_recall_fscore_support
        self._prfs = precision_recall_fscore_support

    def _counts(self, y_true: list[list[str]], y_pred: list[list[str]]) -> tuple[float, ...]:
        kwargs: dict[str, Any] = {"average": "micro", "zero_division": self.zero_division}
        if self.strict:
            kwargs["scheme"] = self._scheme
        try:
            precision, recall, f1, _ = self._prfs(y_true, y_pred, **kwargs)
        except (KeyError, ValueError) as err:
            # seqeval's strict-mode token parser rejects a tag the scheme does not allow:
            # a ValueError for a known but disallowed prefix ("S-x" under IOB2), a bare
            # KeyError for an unknown one ("Q"). Say which tag and which scheme.
            if not self.strict:
                raise
            problem = str(err) if isinstance(err, ValueError) else f"unknown tag prefix {err}"
            raise SeqilError(
                f"metric 'span_f1' (strict {self.scheme}): tag not valid in the scheme: {problem}"
            ) from err
        return float(precision), float(recall), float(f1)

    def _compute(
        self, predictions: list[list[str]], references: list[list[list[str]]]
    ) -> dict[str, float]:
        y_true = [refs[0] for refs in references]
        y_pred = [_aligned(p, len(t)) for p, t in zip(predictions, y_true, strict=True)]
        try:
            precision, recall, f1 = self._counts(y_true, y_pred)
        except SeqilError as err:
            # Only on the error path: find the first offending example to name it.
            for index, (truth, pred) in enumerate(zip(y_true, y_pred, strict=True)):
                try:
                    self._counts([truth], [pred])
                except SeqilError as single:
                    raise SeqilError(f"example {index}: {single}") from err
            raise
        return {"span_f1": f1, "span_precision": precision, "span_recall": recall}

    def _score(self, prediction: list[str], references: list[list[str]]) -> float:
        truth = references[0]
        return self._counts([truth], [_aligned(prediction, len(truth))])[2]


class SpanMarginMetric(_TagInputs):
    """Per-sentence span margin TP − ½(FP + FN): a reward aligned with corpus span F1.

    TP, FP and FN count one sentence's entities (spans as seqeval extracts them: same type,
    start and end) that are correct, spurious and missed. ``score`` is that sentence's
    margin; ``compute`` gives its mean over sentences (key ``span_margin``) and the corpus
    totals ``span_tp``, ``span_fp``, ``span_fn`` (from which seqeval's micro P / R / F1
    follow exactly). Predictions are cut / padded with ``O`` as for ``span_f1``.

    Why not sentence-level span F1 as the reward. With ``zero_division=1`` an entity-free
    sentence tagged all-``O`` scores 1, the maximum; on WNUT-17, 64 % of the sentences have
    no entity, so a policy-gradient learner (SCST, REINFORCE) is paid most for all-``O``.
    The corpus metric is instead F1 = 2TP / (2TP + FP + FN) over corpus totals, to which an
    entity-free sentence tagged all-``O`` contributes nothing. Here it also scores 0.

    Alignment with corpus F1. Let TP, FP be the corpus totals and G = TP + FN the number of
    gold entities (fixed by the data). If one sentence's output changes its counts by
    (Δtp, Δfp) (so Δfn = −Δtp), corpus F1 = 2TP / (TP + FP + G) rises iff

        Δtp · (G + FP) > Δfp · TP,   i.e.   Δ(tp − λ·fp) > 0,   λ = TP / (G + FP) = F1 / (2 − F1).

    Per sentence, tp − ½(fp + fn) = (3/2)(tp − fp/3) − g/2, with g the sentence's gold
    entities: a constant of the example, which a per-example baseline (SCST's greedy decode)
    cancels. So the margin is the exact ascent direction of corpus F1 where F1 = ½ (λ = ⅓),
    and at any F1 a change that gains true positives without adding false ones (or removes
    false ones without losing true ones) raises both. Below F1 = ½, λ* < ⅓, so the margin
    charges a spurious entity somewhat more than corpus F1 does; it still pays +3/2 for
    each entity found against −½ for a wrong guess, so tagging an entity pays whenever it
    is right more than a quarter of the time, where sentence F1 charged every wrong guess
    on an entity-free sentence the full reward.

    Options: ``mode`` and ``scheme`` as for ``span_f1`` (strict mode counts only spans valid
    in the scheme).
    """

    name = "span_margin"

    def __init__(self, *, mode: str | None = None, scheme: str | None = None) -> None:
        self.strict, self.scheme, self._scheme = _span_options(self.name, mode, scheme)

    def _spans(self, tags: list[str]) -> set[tuple[str, int, int]]:
        """seqeval's entity spans of one sentence as (type, start, end)."""
        if not self.strict:
            from seqeval.metrics.sequence_labeling import get_entities

            return set(get_entities(tags))
        from seqeval.scheme import Entities

        try:
            entities = Entities([tags], self._scheme).entities[0]
        except (KeyError, ValueError) as err:
            problem = str(err) if isinstance(err, ValueError) else f"unknown tag prefix {err}"
            raise SeqilError(
                f"metric 'span_margin' (strict {self.scheme}): tag not valid in the scheme: "
                f"{problem}"
            ) from err
        return {(e.tag, e.start, e.end) for e in entities}

    def _sentence_counts(self, prediction: list[str], truth: list[str]) -> tuple[int, int, int]:
        gold = self._spans(truth)
        guess = self._spans(_aligned(prediction, len(truth)))
        correct = len(gold & guess)
        return correct, len(guess) - correct, len(gold) - correct

    def counts(self, prediction: Any, reference: Any) -> tuple[int, int, int]:
        """(TP, FP, FN) of one example (several references: the first, as ``span_f1``)."""
        truth = self._references(reference, None)[0]
        return self._sentence_counts(self._prediction(prediction, None), truth)

    def _compute(
        self, predictions: list[list[str]], references: list[list[list[str]]]
    ) -> dict[str, float]:
        tp = fp = fn = 0
        for index, (prediction, refs) in enumerate(zip(predictions, references, strict=True)):
            try:
                a, b, c = self._sentence_counts(prediction, refs[0])
            except SeqilError as err:
                raise SeqilError(f"example {index}: {err}") from err
            tp, fp, fn = tp + a, fp + b, fn + c
        margin = (tp - 0.5 * (fp + fn)) / len(predictions)
        return {"span_margin": margin, "span_tp": tp, "span_fp": fp, "span_fn": fn}

    def _score(self, prediction: list[str], references: list[list[str]]) -> float:
        tp, fp, fn = self._sentence_counts(prediction, references[0])
        return tp - 0.5 * (fp + fn)


def _matches(prediction: list[str], reference: list[str]) -> tuple[int, int]:
    """(agreeing positions, max of the two lengths): extra or missing tokens are errors."""
    correct = sum(a == b for a, b in zip(prediction, reference, strict=False))
    return correct, max(len(prediction), len(reference))


def _best(prediction: list[str], references: list[list[str]]) -> tuple[int, int]:
    """The reference giving the highest accuracy (the first one on ties)."""
    best: tuple[int, int] | None = None
    best_value = -1.0
    for reference in references:
        correct, total = _matches(prediction, reference)
        value = correct / total if total else 1.0
        if value > best_value:
            best, best_value = (correct, total), value
    assert best is not None  # references are checked non-empty
    return best


class TokenAccuracyMetric(Metric):
    """Fraction of positions where predicted and reference tokens (whitespace-split) agree.

    Position i agrees when both have a token there and they are equal; the denominator is
    the LONGER of the two sequences, so every missing or extra token is one error and a
    prediction padded with junk cannot score well. Two empty sequences score 1.0.
    ``compute`` (key ``token_accuracy``) is the micro average: all agreeing positions over
    all positions of the corpus, so long examples weigh more. With several references,
    each example uses the reference that gives it the highest accuracy (the first on ties).

    Inputs are strings like every text metric (a list of strings is several references),
    not the tag lists ``span_f1`` also takes: ``["yes", "no"]`` must mean two references.
    """

    name = "token_accuracy"

    def _prediction(self, prediction: Any, index: int | None) -> list[str]:
        return super()._prediction(prediction, index).split()

    def _references(self, reference: Any, index: int | None) -> list[list[str]]:
        return [ref.split() for ref in super()._references(reference, index)]

    def _compute(
        self, predictions: list[list[str]], references: list[list[list[str]]]
    ) -> dict[str, float]:
        correct = total = 0
        for prediction, refs in zip(predictions, references, strict=True):
            c, t = _best(prediction, refs)
            correct += c
            total += t
        return {"token_accuracy": correct / total if total else 1.0}

    def _score(self, prediction: list[str], references: list[list[str]]) -> float:
        correct, total = _best(prediction, references)
        return correct / total if total else 1.0
