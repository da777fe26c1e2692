"""Callbacks for a plain Hugging Face ``Seq2SeqTrainer``.

``ExposureBiasCallback`` measures exposure bias at every evaluation::

    callback = ExposureBiasCallback(task, tokenizer, task.load(split="validation"))
    trainer = Seq2SeqTrainer(..., callbacks=[callback])
    callback.attach(trainer)   # so the figures reach report_to (TensorBoard, W&B, …)
    trainer.train()
"""

from __future__ import annotations

from typing import Any

from transformers import TrainerCallback

from seqil.errors import SeqilError

PREFIX = "eval_exposure/"


class ExposureBiasCallback(TrainerCallback):
    """At each evaluation, the headline exposure-bias figures on a bounded dev sample.

    Logged with the ``eval_exposure/`` prefix: ``tf_error``, ``fr_error``, ``error_gap``,
    ``tf_nll``, ``recovery_rate``, ``regret``, ``fit_b`` (the l² coefficient of the
    cumulative FR error), ``ex_acc_err`` (ExAccErr at the longest usable length) and the
    task's metrics under greedy decoding (``greedy_<name>``).

    The figures are added to the ``metrics`` of the evaluation (so ``trainer.evaluate()``
    returns them) and, once :meth:`attach` has given the callback its trainer, logged with
    ``trainer.log`` — the route to every ``report_to`` integration. (A callback alone cannot
    log: the Trainer has already logged the evaluation when ``on_evaluate`` runs.)

    Args:
        task: a ``seqil.tasks`` task; tokenizer: the model's tokenizer.
        dataset: the dev split as ``task.load`` returns it (source, target, references).
        max_examples: evaluate on the first N examples (the cost is a batched forward and a
            greedy decode of N examples).
        batch_size: examples per batch.
        min_count: positions with fewer examples are left out of the fit and ExAccErr.
    """

    def __init__(
        self,
        task: Any,
        tokenizer: Any,
        dataset: Any,
        *,
        max_examples: int = 128,
        batch_size: int = 64,
        min_count: int = 10,
    ) -> None:
        if max_examples < 1:
            raise SeqilError(f"max_examples must be >= 1, got {max_examples}")
        missing = {"source", "references"} - set(getattr(dataset, "column_names", []) or [])
        if missing:
            raise SeqilError(
                f"ExposureBiasCallback needs the split as task.load returns it; missing "
                f"column(s) {sorted(missing)}"
            )
        self.task, self.tokenizer = task, tokenizer
        self.raw = dataset.select(range(min(max_examples, len(dataset))))
        self.encoded = task.encode(self.raw, tokenizer)
        self.batch_size, self.min_count = batch_size, min_count
        self.trainer: Any = None
        self.history: list[dict[str, float]] = []

    def attach(self, trainer: Any) -> ExposureBiasCallback:
        """Let the callback log through ``trainer`` (adds it to the trainer if needed)."""
        self.trainer = trainer
        if self not in trainer.callback_handler.callbacks:
            trainer.add_callback(self)
        return self

    def figures(self, model: Any) -> dict[str, float]:
        """The headline figures of ``model`` on the sample, without the prefix."""
        import torch

        from seqil.evaluation.evaluate import evaluate_exposure
        from seqil.evaluation.policies import ModelPolicy
        from seqil.evaluation.report import build_report

        was_training = model.training
        model.eval()
        try:
            with torch.no_grad():
                result = evaluate_exposure(
                    ModelPolicy(model, self.tokenizer.pad_token_id), self.task, self.tokenizer,
                    self.encoded, self.raw, batch_size=self.batch_size,
                    vocab_size=int(model.config.vocab_size), progress=False,
                )  # fmt: skip
        finally:
            if was_training:
                model.train()
        report = build_report(result, min_count=self.min_count)
        out: dict[str, float] = {}
        for key in ("tf_error", "fr_error", "error_gap", "tf_nll"):
            if report["errors"].get(key) is not None:
                out[key] = float(report["errors"][key])
        if report["recovery"]["rate"] is not None:
            out["recovery_rate"] = float(report["recovery"]["rate"])
        out["regret"] = float(report["regret"]["mean"])
        if report["cumulative_fit"]:
            out["fit_b"] = float(report["cumulative_fit"]["b"])
        rows = [r for r in report["accumulation"]["lengths"] if r["ex_acc_err"] is not None]
        if rows:
            out["ex_acc_err"] = float(rows[-1]["ex_acc_err"])
        for key, value in report["metrics"]["greedy"].items():
            out[f"greedy_{key}"] = float(value)
        return out

    def on_evaluate(self, args, state, control, model=None, metrics=None, **kwargs):  # type: ignore[override]
        if model is None:
            return control
        figures = {PREFIX + k: v for k, v in self.figures(model).items()}
        self.history.append({"step": float(state.global_step), **figures})
        if metrics is not None:
            metrics.update(figures)
        if self.trainer is not None:
            self.trainer.log(figures)
        return control
