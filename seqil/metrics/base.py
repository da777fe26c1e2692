"""The common interface of every metric and the input checks they share.

A metric scores predictions against references at two levels:

- ``compute(predictions, references) -> dict[str, float]``: the corpus-level value (how it
  aggregates is the metric's own: a mean over examples, micro-averaged counts, or the
  reference library's corpus statistic), plus secondary keys where there are any;
- ``score(prediction, reference) -> float``: one example's headline value, e.g. a reward.

A reference is one string or a sequence of strings (several references for one example).
The checks here turn every malformed input into a :class:`~seqil.errors.SeqilError` whose
message names the metric and the example index, so the CLI can print it without a traceback.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

from seqil.errors import SeqilError


def _describe(value: object) -> str:
    return type(value).__name__


class Metric(ABC):
    """Base class: subclasses set ``name`` and implement ``_compute`` and ``_score``.

    Subclasses may override ``_prediction`` / ``_references`` to accept other input shapes
    (``span_f1`` takes tag lists as well as tag strings).
    """

    name: str = ""
    higher_is_better: bool = True

    # -- public API --------------------------------------------------------------------

    def compute(self, predictions: Sequence[Any], references: Sequence[Any]) -> dict[str, float]:
        """Corpus-level scores of ``predictions`` against ``references`` (one per example)."""
        if isinstance(predictions, str) or not isinstance(predictions, Sequence):
            raise SeqilError(
                f"metric {self.name!r}: predictions must be a list of examples, "
                f"got {_describe(predictions)}"
            )
        if isinstance(references, str) or not isinstance(references, Sequence):
            raise SeqilError(
                f"metric {self.name!r}: references must be a list (one entry per example), "
                f"got {_describe(references)}"
            )
        if len(predictions) != len(references):
            raise SeqilError(
                f"metric {self.name!r}: {len(predictions)} predictions but "
                f"{len(references)} references; expected one reference entry per prediction"
            )
        if not predictions:
            # Every aggregate here (a mean, a ratio of counts, sacrebleu's corpus statistic)
            # is undefined on no examples; a silent 0 would hide an empty split.
            raise SeqilError(f"metric {self.name!r}: no examples to score (empty predictions)")
        preds = [self._prediction(p, i) for i, p in enumerate(predictions)]
        refs = [self._references(r, i) for i, r in enumerate(references)]
        return {key: float(value) for key, value in self._compute(preds, refs).items()}

    def score(self, prediction: Any, reference: Any) -> float:
        """The headline value for one example (``reference``: one string or several)."""
        checked = self._prediction(prediction, None)
        return float(self._score(checked, self._references(reference, None)))

    def __repr__(self) -> str:
        return f"<metric {self.name}>"

    # -- to implement ------------------------------------------------------------------

    @abstractmethod
    def _compute(self, predictions: list[Any], references: list[list[Any]]) -> dict[str, float]:
        """Corpus scores on checked inputs: ``references[i]`` is a non-empty list."""

    @abstractmethod
    def _score(self, prediction: Any, references: list[Any]) -> float:
        """One example's headline value on checked inputs (``references`` non-empty)."""

    # -- input normalisation (overridable) ---------------------------------------------

    def _where(self, index: int | None) -> str:
        return f"metric {self.name!r}" + ("" if index is None else f", example {index}")

    def _prediction(self, prediction: Any, index: int | None) -> Any:
        if not isinstance(prediction, str):
            raise SeqilError(
                f"{self._where(index)}: prediction must be a string, got {_describe(prediction)}"
            )
        return prediction

    def _references(self, reference: Any, index: int | None) -> list[Any]:
        if isinstance(reference, str):
            return [reference]
        if not isinstance(reference, Sequence):
            raise SeqilError(
                f"{self._where(index)}: reference must be a string or a list of strings, "
                f"got {_describe(reference)}"
            )
        if len(reference) == 0:
            raise SeqilError(f"{self._where(index)}: empty list of references")
        for k, ref in enumerate(reference):
            if not isinstance(ref, str):
                raise SeqilError(
                    f"{self._where(index)}: reference {k} must be a string, got {_describe(ref)}"
                )
        return list(reference)


def normalize_whitespace(text: str) -> str:
    """Collapse runs of whitespace to one space and strip both ends."""
    return " ".join(text.split())
