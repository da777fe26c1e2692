"""The shared body of every seqil ``evaluate`` module script (``hf/<name>/<name>.py``).

A script is::

    import evaluate

    from seqil.metrics.hf.module import SeqilEvaluateMetric


    class SeqilBleu(SeqilEvaluateMetric, evaluate.Metric):
        metric_name = "bleu"

:class:`SeqilEvaluateMetric` is deliberately *not* an ``evaluate.EvaluationModule``:
``evaluate.load`` takes the first non-abstract ``EvaluationModule`` subclass it finds in
the script's namespace, and an imported base class would come before the script's own.

The scores are ``get_metric(metric_name, **options).compute(predictions, references)``,
so an ``evaluate`` module cannot drift from the seqil metric. This module imports
``evaluate`` and ``datasets``; only the scripts import it, and only ``evaluate.load`` runs
those.
"""

from __future__ import annotations

import inspect
from functools import lru_cache
from typing import Any, ClassVar

import datasets
import evaluate

from seqil.metrics import get_metric
from seqil.metrics.tagging import _TagInputs

_TEXT = datasets.Value("string")
_TEXTS = datasets.Sequence(datasets.Value("string"))
_TEXT_LISTS = datasets.Sequence(datasets.Sequence(datasets.Value("string")))

_INPUTS = """
Args:
    predictions: one string per example{tag_predictions}.
    references: one entry per example: a string, or a list of strings (several
        references){tag_references}. ``evaluate`` infers the form from the first example,
        so give every example's references in the same form.
    **options: the metric's own options for this call only (see ``get_metric``).
Returns:
    dict[str, float]: exactly ``seqil.metrics.get_metric("{name}").compute(...)``.
"""


@lru_cache(maxsize=1)
def _evaluate_init_keywords() -> frozenset[str]:
    """The keywords ``evaluate.EvaluationModule.__init__`` itself takes; every other
    keyword given to ``evaluate.load`` is a metric option."""
    parameters = inspect.signature(evaluate.EvaluationModule.__init__).parameters.values()
    return frozenset(
        p.name
        for p in parameters
        if p.name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)
    )


class SeqilEvaluateMetric:
    """Mixin putting ``get_metric(metric_name)`` behind the ``evaluate.Metric`` interface."""

    metric_name: ClassVar[str]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        own = _evaluate_init_keywords()
        self._metric_options = {k: kwargs.pop(k) for k in list(kwargs) if k not in own}
        # Build the metric now: an unknown option is a SeqilError at load time, not at the
        # first compute, and compute reuses the object (rouge / sacrebleu set-up is not free).
        self._metric = get_metric(self.metric_name, **self._metric_options)
        super().__init__(*args, **kwargs)
        # evaluate names a module after its class (SeqilRougeL -> seqil_rouge_l, which also
        # names its cache folder, away from the hub's own "bleu", "rouge" …); show the seqil
        # name instead.
        self._module_info.module_name = self.metric_name

    def _info(self) -> evaluate.MetricInfo:
        tags = isinstance(self._metric, _TagInputs)
        predictions = [_TEXT, _TEXTS] if tags else [_TEXT]
        # Order matters: evaluate takes the first form that accepts the first example, and
        # it lets a list of lists pass as a list of strings, so lists of lists come first.
        references = [_TEXT, _TEXT_LISTS, _TEXTS] if tags else [_TEXT, _TEXTS]
        features = [
            datasets.Features({"predictions": p, "references": r})
            for p in predictions
            for r in references
        ]
        description = inspect.getdoc(type(self._metric)) or self.metric_name
        return evaluate.MetricInfo(
            description=f"seqil metric {self.metric_name!r}: {description}",
            citation="",
            inputs_description=_INPUTS.format(
                name=self.metric_name,
                tag_predictions=" (a tag string) or a list of tags" if tags else "",
                tag_references=(
                    "; for tags, a list of tags is ONE reference and a list of tag strings "
                    "or of tag lists is several"
                    if tags
                    else ""
                ),
            ),
            features=features,
        )

    def _compute(
        self, predictions: Any = None, references: Any = None, **options: Any
    ) -> dict[str, float]:
        metric = (
            get_metric(self.metric_name, **{**self._metric_options, **options})
            if options
            else self._metric
        )
        # evaluate hands over its Arrow-backed columns; the seqil metric wants lists.
        return metric.compute(list(predictions), list(references))


__all__ = ["SeqilEvaluateMetric"]
