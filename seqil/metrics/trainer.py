"""``compute_metrics`` for a Hugging Face ``Trainer``: a task's metrics on its eval split.

``compute_metrics_for(task, tokenizer)`` returns the function a ``Seq2SeqTrainer`` calls
with an ``EvalPrediction`` after each evaluation. It turns what the Trainer gathered into
text the task's way (:meth:`Task.decode`: pad dropped, cut at the first EOS, ``<unk>``
kept) and returns :meth:`Task.compute_metrics` plus the means of
:meth:`Task.token_scores` (descrambling's ``token_kendall_tau``), as floats.

The task is taken as an object and used by its methods only: this package must not import
``seqil.tasks`` (the tasks import the metrics, not the other way round).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from seqil.errors import SeqilError

IGNORE_INDEX = -100
"""What the Trainer pads gathered predictions and labels with, and labels' ignored value."""


def compute_metrics_for(
    task: Any,
    tokenizer: Any = None,
    *,
    decoder_start_token_id: int | None = None,
) -> Callable[[Any], dict[str, float]]:
    """The ``compute_metrics`` argument of a (Seq2Seq)Trainer for ``task``.

    The returned function accepts what the Trainer passes, an ``EvalPrediction`` (or a
    ``(predictions, label_ids)`` tuple), in either form:

    - ``predict_with_generate=True``: predictions are generated token ids ``[N, T]``,
      padded with the pad id or -100; the decoder start token of T5-style models is the pad
      id and drops out with the padding. For a model whose decoder starts with another
      token (BART: EOS), pass ``decoder_start_token_id`` and a leading one is removed;
    - otherwise predictions are teacher-forced logits ``[N, T, V]`` (or a tuple whose first
      item they are, as the Trainer gives for models with several outputs), scored by
      their argmax at each labelled position: the per-step choice given the reference
      prefix, not a free-running output.

    Neither form applies the task's action mask. A ``SeqilTrainerMixin`` trainer
    (``SeqilSeq2SeqTrainer``) therefore reads the task and tokenizer this function carries
    (``seqil_task``, ``seqil_tokenizer``) and predicts by the task's masked greedy decode,
    generated ids like the first form: the output ``seqil evaluate`` scores.

    A prediction ends at its first EOS. The references are the labels decoded the same
    way, i.e. the *encoded* targets: truncated to ``max_target_length`` and with words
    outside the vocabulary as ``<unk>``, so the numbers can differ slightly from
    ``seqil evaluate``, which scores against the raw reference texts.

    Args:
        task: a task object, e.g. ``seqil.tasks.get_task("ner")`` (not its name).
        tokenizer: the tokenizer the labels were encoded with; default ``task.tokenizer``.
        decoder_start_token_id: a token to strip from the start of generated ids.
    """
    if isinstance(task, str):
        raise SeqilError(
            f"compute_metrics_for takes a task object, not the name {task!r}: pass "
            f"seqil.tasks.get_task({task!r}) (with the tokenizer its data were encoded with)"
        )
    missing = [
        name for name in ("decode", "compute_metrics") if not callable(getattr(task, name, None))
    ]
    if missing:
        raise SeqilError(
            f"compute_metrics_for needs a seqil task (with {', '.join(missing)}), got "
            f"{type(task).__name__}; build one with seqil.tasks.get_task(name)"
        )
    if tokenizer is None:
        tokenizer = getattr(task, "tokenizer", None)
    if tokenizer is None:
        raise SeqilError(
            "compute_metrics_for needs the tokenizer the data were encoded with "
            "(pass it, or build it with task.build_tokenizer first)"
        )
    pad, eos = getattr(tokenizer, "pad_token_id", None), getattr(tokenizer, "eos_token_id", None)
    if pad is None or eos is None:
        raise SeqilError("compute_metrics_for: the tokenizer needs a pad token and an EOS token")
    pad, eos = int(pad), int(eos)
    start = None if decoder_start_token_id is None else int(decoder_start_token_id)

    def compute_metrics(eval_prediction: Any) -> dict[str, float]:
        predictions, labels = _unpack(eval_prediction)
        padded_labels = _rows(labels, "label_ids")
        label_rows = [_valid(row) for row in padded_labels]
        predictions = _first_output(predictions)
        ndim = _ndim(predictions)
        if ndim == 3:  # teacher-forced logits: the argmax at each labelled position
            import numpy as np

            # numpy arrays and torch tensors both argmax on their own (bf16 tensors have
            # no numpy form); nested lists go through numpy.
            logits = predictions if hasattr(predictions, "argmax") else np.asarray(predictions)
            ids = _rows(logits.argmax(-1), "predictions")
            _same_count(ids, padded_labels)
            widths = [_labelled_width(row) for row in padded_labels]
            prediction_rows = [row[:w] for row, w in zip(ids, widths, strict=True)]
        elif ndim == 2:
            prediction_rows = [_valid(row) for row in _rows(predictions, "predictions")]
            if start is not None:
                prediction_rows = [r[1:] if r and r[0] == start else r for r in prediction_rows]
        else:
            raise SeqilError(
                "compute_metrics: predictions must be token ids [N, T] (predict_with_generate)"
                f" or logits [N, T, V], got an array of {ndim} dimension(s)"
            )
        _same_count(prediction_rows, label_rows)
        outputs = [_content(row, pad, eos) for row in prediction_rows]
        references = [_content(row, pad, eos) for row in label_rows]
        texts = [task.decode(row, tokenizer) for row in outputs]
        reference_texts = [[task.decode(row, tokenizer)] for row in references]
        metrics = {k: float(v) for k, v in task.compute_metrics(texts, reference_texts).items()}
        token_scores = getattr(task, "token_scores", None)
        if callable(token_scores):
            for name, values in token_scores(outputs, references).items():
                values = list(values)
                metrics[name] = float(sum(values) / len(values)) if values else 0.0
        return metrics

    # A SeqilTrainerMixin trainer (SeqilSeq2SeqTrainer) reads these and predicts by the
    # task's masked greedy decode, so its figures are seqil evaluate's, not the logits'.
    compute_metrics.seqil_task = task  # type: ignore[attr-defined]
    compute_metrics.seqil_tokenizer = tokenizer  # type: ignore[attr-defined]

    return compute_metrics


def _unpack(eval_prediction: Any) -> tuple[Any, Any]:
    """(predictions, label_ids) of an ``EvalPrediction`` or a tuple."""
    if hasattr(eval_prediction, "predictions") and hasattr(eval_prediction, "label_ids"):
        predictions, labels = eval_prediction.predictions, eval_prediction.label_ids
    elif isinstance(eval_prediction, (tuple, list)) and len(eval_prediction) >= 2:
        predictions, labels = eval_prediction[0], eval_prediction[1]
    else:
        raise SeqilError(
            "compute_metrics takes the Trainer's EvalPrediction (or a (predictions, "
            f"label_ids) pair), got {type(eval_prediction).__name__}"
        )
    if labels is None:
        raise SeqilError(
            "compute_metrics: the evaluation gave no label_ids; the eval dataset needs a "
            "'labels' column to score against"
        )
    return predictions, labels


def _same_count(predictions: Sequence[Any], labels: Sequence[Any]) -> None:
    if len(predictions) != len(labels):
        raise SeqilError(
            f"compute_metrics: {len(predictions)} predictions but {len(labels)} label rows"
        )


def _first_output(predictions: Any) -> Any:
    """The logits or ids of a model that returned several outputs (a tuple)."""
    while isinstance(predictions, tuple):
        if not predictions:
            raise SeqilError("compute_metrics: the predictions are an empty tuple")
        predictions = predictions[0]
    return predictions


def _ndim(value: Any) -> int:
    if hasattr(value, "ndim"):
        return int(value.ndim)
    depth = 0
    while isinstance(value, (list, tuple)):
        depth += 1
        value = value[0] if len(value) else None
    return depth


def _on_cpu(value: Any) -> Any:
    """A torch tensor moved to the CPU (anything else as it is)."""
    if hasattr(value, "detach"):
        return value.detach().cpu()
    return value


def _rows(value: Any, what: str) -> list[list[int]]:
    """A batch as lists of ints (numpy arrays, tensors and nested lists alike)."""
    value = _on_cpu(value)
    if hasattr(value, "tolist"):
        value = value.tolist()
    if not isinstance(value, Sequence) or any(not isinstance(r, Sequence) for r in value):
        raise SeqilError(f"compute_metrics: {what} must be a 2-D batch of token ids")
    return [[int(i) for i in row] for row in value]


def _valid(row: Sequence[int]) -> list[int]:
    """A row without the Trainer's -100 padding / ignored positions."""
    return [i for i in row if i != IGNORE_INDEX]


def _labelled_width(row: Sequence[int]) -> int:
    """Positions up to the last labelled one: where teacher-forced logits mean something
    (the rest is the Trainer's padding between batches)."""
    for t in range(len(row) - 1, -1, -1):
        if row[t] != IGNORE_INDEX:
            return t + 1
    return 0


def _content(row: Sequence[int], pad: int, eos: int) -> list[int]:
    """The tokens before the first EOS, pad and -100 dropped (what a policy output is)."""
    out = []
    for i in row:
        if i == eos:
            break
        if i != pad and i != IGNORE_INDEX:
            out.append(i)
    return out


__all__ = ["compute_metrics_for"]
