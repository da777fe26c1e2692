"""Task metrics behind one interface: ``get_metric(name, **options)`` and ``list_metrics()``.

Every metric has ``name``, ``higher_is_better`` and

- ``compute(predictions, references) -> dict[str, float]``: corpus level;
- ``score(prediction, reference) -> float``: one example's headline value.

A reference is one string or a list of strings (several references for one example).
Mismatched lengths, an empty list of references or a non-string input raise
:class:`seqil.errors.SeqilError` naming the example index.

========================  =====================================  ==========================
name                      ``compute`` keys                       several references
========================  =====================================  ==========================
rouge1/rouge2/rougeL/     ``<name>``, ``<name>_precision``,      max F-measure
rougeLsum                 ``<name>_recall`` (means over          (``score_multi``)
                          examples, 0–1)
bleu                      ``bleu`` (0–100), ``bleu_precision_``  sacrebleu multi-reference
                          ``1..4``, ``bleu_brevity_penalty``,    BLEU (counts clipped over
                          ``bleu_length_ratio``,                 all references)
                          ``bleu_hyp_len``, ``bleu_ref_len``
chrf                      ``chrf`` (0–100)                       best reference per example
gleu                      ``gleu`` (0–1, corpus GLEU)            best reference per example
span_f1                   ``span_f1``, ``span_precision``,       the FIRST reference only
                          ``span_recall`` (micro, 0–1)
span_margin               ``span_margin`` (mean of TP − ½(FP +   the FIRST reference only
                          FN) per sentence), ``span_tp``,
                          ``span_fp``, ``span_fn`` (totals)
token_accuracy            ``token_accuracy`` (micro, 0–1)        best reference per example
exact_match               ``exact_match`` (0–1)                  any reference
kendall_tau               ``kendall_tau`` (mean, −1..1)          max over references
========================  =====================================  ==========================

The reference libraries (rouge_score, sacrebleu, nltk, seqeval) are imported only when a
metric that needs them is built, so importing this package is cheap.

Hugging Face doors: ``evaluate_module(name, **options)`` is every metric as an ``evaluate``
module loaded from this package (``evaluate.load(evaluate_module_path(name))``, no hub;
``evaluate`` is imported only then), and ``compute_metrics_for(task, tokenizer)`` is a
Trainer's ``compute_metrics`` reporting a task's metrics.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from functools import partial
from typing import Any

from seqil.errors import SeqilError, UnknownNameError
from seqil.metrics.base import Metric
from seqil.metrics.hf import evaluate_module, evaluate_module_path
from seqil.metrics.ordering import ExactMatchMetric, KendallTauMetric, kendall_tau
from seqil.metrics.tagging import SpanF1Metric, SpanMarginMetric, TokenAccuracyMetric
from seqil.metrics.text import BleuMetric, ChrfMetric, GleuMetric, RougeMetric
from seqil.metrics.trainer import compute_metrics_for

_REGISTRY: dict[str, Callable[..., Metric]] = {
    "rouge1": partial(RougeMetric, "rouge1"),
    "rouge2": partial(RougeMetric, "rouge2"),
    "rougeL": partial(RougeMetric, "rougeL"),
    "rougeLsum": partial(RougeMetric, "rougeLsum"),
    "bleu": BleuMetric,
    "chrf": ChrfMetric,
    "gleu": GleuMetric,
    "span_f1": SpanF1Metric,
    "span_margin": SpanMarginMetric,
    "token_accuracy": TokenAccuracyMetric,
    "exact_match": ExactMatchMetric,
    "kendall_tau": KendallTauMetric,
}


def list_metrics() -> list[str]:
    """The names ``get_metric`` accepts, sorted."""
    return sorted(_REGISTRY)


def get_metric(name: str, **options: Any) -> Metric:
    """A new metric object by name; ``options`` are the metric's own (see its class)."""
    factory = _REGISTRY.get(name)
    if factory is None:
        raise UnknownNameError("metric", name, _REGISTRY)
    # bleu / chrf forward arbitrary keywords to sacrebleu and check them there; for the
    # others, check the names here so a typo is a SeqilError, not a TypeError traceback.
    parameters = inspect.signature(factory).parameters.values()
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
        allowed = [p.name for p in parameters if p.kind is inspect.Parameter.KEYWORD_ONLY]
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise SeqilError(
                f"metric {name!r} has no option {', '.join(map(repr, unknown))}; "
                f"its options: {', '.join(allowed) if allowed else '(none)'}"
            )
    return factory(**options)


__all__ = [
    "BleuMetric",
    "ChrfMetric",
    "ExactMatchMetric",
    "GleuMetric",
    "KendallTauMetric",
    "Metric",
    "RougeMetric",
    "SpanF1Metric",
    "SpanMarginMetric",
    "TokenAccuracyMetric",
    "compute_metrics_for",
    "evaluate_module",
    "evaluate_module_path",
    "get_metric",
    "kendall_tau",
    "list_metrics",
]
