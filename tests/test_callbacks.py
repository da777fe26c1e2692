"""ExposureBiasCallback inside a plain Seq2SeqTrainer."""

from __future__ import annotations

import pytest
from transformers import Seq2SeqTrainer, Seq2SeqTrainingArguments, TrainerCallback

from seqil.algorithms.engine import Collator
from seqil.callbacks import PREFIX, ExposureBiasCallback
from seqil.errors import SeqilError
from seqil.models import build_default_model
from seqil.tasks import get_task


class Recorder(TrainerCallback):
    """Stands in for a report_to integration: keeps whatever reaches on_log."""

    def __init__(self) -> None:
        self.logs: list[dict] = []

    def on_log(self, args, state, control, logs=None, **kwargs):
        self.logs.append(dict(logs or {}))


def test_exposure_figures_reach_the_logs(tmp_path) -> None:
    task = get_task("ner")
    train_raw = task.load(split="train").select(range(64))
    dev_raw = task.load(split="validation")
    tok = task.build_tokenizer(train_raw)
    model = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id)
    args = Seq2SeqTrainingArguments(
        output_dir=str(tmp_path), max_steps=6, eval_strategy="steps", eval_steps=3,
        per_device_train_batch_size=16, learning_rate=3e-3, report_to=[], save_strategy="no",
        disable_tqdm=True, seed=0, use_cpu=True,
    )  # fmt: skip
    callback = ExposureBiasCallback(task, tok, dev_raw, max_examples=24)
    recorder = Recorder()
    trainer = Seq2SeqTrainer(
        model=model, args=args,
        train_dataset=task.encode(train_raw, tok).select_columns(["input_ids", "labels"]),
        eval_dataset=task.encode(dev_raw.select(range(24)), tok).select_columns(
            ["input_ids", "labels"]
        ),
        data_collator=Collator(tok.pad_token_id), callbacks=[recorder],
    )  # fmt: skip
    callback.attach(trainer)
    trainer.train()
    logged = [log for log in recorder.logs if any(k.startswith(PREFIX) for k in log)]
    assert len(logged) == 2  # steps 3 and 6
    for key in ("tf_error", "fr_error", "error_gap", "tf_nll", "regret", "greedy_span_f1"):
        assert PREFIX + key in logged[-1], key
    assert [h["step"] for h in callback.history] == [3.0, 6.0]
    # The last logged figures are those of the final model.
    trainer.model.train()
    again = callback.figures(trainer.model)
    assert trainer.model.training  # the training mode is restored
    for key, value in again.items():
        assert logged[-1][PREFIX + key] == pytest.approx(value), key
    metrics = trainer.evaluate()
    assert metrics[PREFIX + "fr_error"] == pytest.approx(again["fr_error"])


def test_needs_the_loaded_split() -> None:
    task = get_task("ner")
    raw = task.load(split="validation")
    tok = task.build_tokenizer(raw)
    with pytest.raises(SeqilError, match="references"):
        ExposureBiasCallback(task, tok, task.encode(raw, tok).remove_columns(["references"]))
    with pytest.raises(SeqilError, match="max_examples"):
        ExposureBiasCallback(task, tok, raw, max_examples=0)
