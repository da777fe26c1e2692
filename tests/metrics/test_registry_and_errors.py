"""The registry, the shared interface and the input errors, for every metric."""

from __future__ import annotations

import subprocess
import sys

import pytest

from seqil.errors import SeqilError, UnknownNameError
from seqil.metrics import Metric, get_metric, list_metrics

ALL = [
    "bleu",
    "chrf",
    "exact_match",
    "gleu",
    "kendall_tau",
    "rouge1",
    "rouge2",
    "rougeL",
    "rougeLsum",
    "span_f1",
    "span_margin",
    "token_accuracy",
]

# A valid two-example input for each metric (span_f1 and span_margin need tags).
TEXT = (["the cat sat", "a dog"], ["the cat sat", ["a dog", "one dog"]])
TAGS = (["B-x O", "O"], ["B-x O", ["O", "B-x"]])


def _inputs(name: str) -> tuple[list, list]:
    return TAGS if name in ("span_f1", "span_margin") else TEXT


def test_list_metrics() -> None:
    assert list_metrics() == ALL


@pytest.mark.parametrize("name", ALL)
def test_interface(name: str) -> None:
    metric = get_metric(name)
    assert isinstance(metric, Metric)
    assert metric.name == name
    assert metric.higher_is_better is True
    predictions, references = _inputs(name)
    result = metric.compute(predictions, references)
    assert name in result
    assert all(isinstance(v, float) for v in result.values())
    value = metric.score(predictions[0], references[0])
    assert isinstance(value, float)
    assert get_metric(name) is not metric  # a fresh object each time


def test_unknown_metric() -> None:
    with pytest.raises(UnknownNameError) as info:
        get_metric("rouge3")
    assert isinstance(info.value, SeqilError)
    assert "unknown metric 'rouge3'" in str(info.value)
    assert "rougeLsum" in str(info.value)


@pytest.mark.parametrize("name", ["rouge1", "exact_match", "kendall_tau", "span_f1", "gleu"])
def test_unknown_option(name: str) -> None:
    with pytest.raises(SeqilError, match="no option 'colour'"):
        get_metric(name, colour="red")


@pytest.mark.parametrize("name", ALL)
def test_input_errors(name: str) -> None:
    metric = get_metric(name)
    predictions, references = _inputs(name)
    with pytest.raises(SeqilError, match="2 predictions but 1 references"):
        metric.compute(predictions, references[:1])
    with pytest.raises(SeqilError, match="example 1: empty list of references"):
        metric.compute(predictions, [references[0], []])
    with pytest.raises(SeqilError, match="empty list of references"):
        metric.score(predictions[0], [])
    with pytest.raises(SeqilError, match="no examples"):
        metric.compute([], [])
    with pytest.raises(SeqilError, match="list of examples"):
        metric.compute("the cat", ["the cat"])
    with pytest.raises(SeqilError, match="example 1"):
        metric.compute([predictions[0], None], references)
    with pytest.raises(SeqilError, match="example 0"):
        metric.compute(predictions, [42, references[1]])


@pytest.mark.parametrize("name", [n for n in ALL if n not in ("span_f1", "span_margin")])
def test_text_metrics_reject_non_string_references(name: str) -> None:
    with pytest.raises(SeqilError, match="example 0: reference 1 must be a string"):
        get_metric(name).compute(["a b"], [["a b", ["a", "b"]]])


def test_import_is_cheap() -> None:
    # The reference libraries load only when a metric that needs them is built.
    code = (
        "import sys, seqil.metrics\n"
        "heavy = [m for m in ('rouge_score', 'nltk', 'sacrebleu', 'seqeval', 'torch') "
        "if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
