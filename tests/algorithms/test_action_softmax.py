"""The hard-label loss normalised over each state's allowed actions (``action_softmax``):
the trainer's candidate-head path equals the same loss computed from the full logits and
the task's own per-state masks, on the tasks' embedded data."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from seqil.algorithms.config import parse_config
from seqil.algorithms.data import Collator
from seqil.algorithms.imitation.bc import BCConfig
from seqil.algorithms.setup import prepare
from seqil.algorithms.trainer import make_trainer
from seqil.errors import SeqilError
from seqil.mdp.actions import state_masks
from seqil.mdp.batching import IGNORE_INDEX


def _loss(
    task: str, softmax: str, tmp_path: Path, smoothing: float = 0.0
) -> tuple[float, float, int]:
    """(the trainer's training loss on one batch, the reference loss, label tokens); with
    ``smoothing`` ε the reference is (1 − ε)·NLL + ε·mean over the allowed actions of
    −log p (over the vocabulary for ``full``)."""
    args = ["--task", task, "--output-dir", str(tmp_path / f"{task}-{softmax}-{smoothing}"),
            "--max-train-examples", "12", "--max-eval-examples", "2", "--seed", "0",
            "--action-softmax", softmax, "--dropout-rate", "0",
            "--label-smoothing-factor", str(smoothing)]  # fmt: skip
    prepared = prepare(parse_config(BCConfig, args, algo="bc"))
    trainer = make_trainer(prepared, prepared.train.select_columns(["input_ids", "labels"]))
    batch = Collator(prepared.pad_id)([prepared.train[i] for i in range(6)])
    labels = batch["labels"]
    count = int((labels != IGNORE_INDEX).sum())
    model = prepared.model.train()
    loss = trainer.base_loss(model, dict(batch), num_items_in_batch=count)
    with torch.no_grad():
        decoder = model.prepare_decoder_input_ids_from_labels(labels=labels)
        logits = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                       decoder_input_ids=decoder).logits  # fmt: skip
    vocab = logits.shape[-1]
    if softmax == "full":  # "auto": the masked form, which only "auto" on NER should equal
        allowed = torch.ones_like(logits, dtype=torch.bool)
    else:
        allowed = state_masks(prepared.action_mask(), batch["input_ids"], labels.clamp(min=0),
                              labels.shape[1], vocab)  # fmt: skip
    log_p = torch.log_softmax(logits.masked_fill(~allowed, float("-inf")), dim=-1)
    picked = log_p.gather(2, labels.clamp(min=0)[..., None])[..., 0]
    uniform = -(log_p.masked_fill(~allowed, 0.0).sum(-1) / allowed.sum(-1))
    per_token = (1 - smoothing) * -picked + smoothing * uniform
    reference = per_token[labels != IGNORE_INDEX].sum() / count
    return float(loss.detach()), float(reference), count


@pytest.mark.parametrize("task", ["ner", "descramble"])
def test_allowed_softmax_equals_the_masked_cross_entropy(task: str, tmp_path: Path) -> None:
    allowed, reference, count = _loss(task, "allowed", tmp_path)
    assert count > 20
    assert allowed == pytest.approx(reference, rel=1e-5)
    full, full_reference, _ = _loss(task, "full", tmp_path)
    assert full == pytest.approx(full_reference, rel=1e-5)
    assert allowed < full  # the same logits, normalised over fewer actions


@pytest.mark.parametrize("softmax", ["allowed", "full"])
def test_label_smoothing_spreads_its_mass_over_the_allowed_actions(softmax, tmp_path) -> None:
    """--label-smoothing-factor reaches the training loss (the Trainer's own smoother never
    runs under seqil's loss): ε on the allowed actions (the vocabulary for ``full``)."""
    smoothed, reference, _ = _loss("descramble", softmax, tmp_path, smoothing=0.1)
    assert smoothed == pytest.approx(reference, rel=1e-5)
    plain, _, _ = _loss("descramble", softmax, tmp_path)
    assert smoothed != pytest.approx(plain, rel=1e-3)


def test_label_smoothing_is_refused_for_cost_sensitive_targets(tmp_path) -> None:
    """A cost table is already a distribution over the actions: smoothing it is refused."""
    args = ["--task", "descramble", "--output-dir", str(tmp_path / "a"),
            "--max-train-examples", "4", "--label-smoothing-factor", "0.1"]  # fmt: skip
    prepared = prepare(parse_config(BCConfig, args, algo="bc"))
    trainer = make_trainer(prepared, prepared.train.select_columns(["input_ids", "labels"]))
    with pytest.raises(SeqilError, match="label_smoothing_factor smooths hard labels"):
        trainer.base_loss(prepared.model, {"cost_ref": torch.zeros(1), "labels": None})


def test_auto_is_allowed_where_the_task_has_candidates_and_full_elsewhere(tmp_path) -> None:
    assert _loss("ner", "auto", tmp_path)[0] == pytest.approx(_loss("ner", "allowed", tmp_path)[0])
    # Summarisation has no fixed candidate set: its mask (never padding; EOS by length) is
    # left to the decoder, and the loss stays the vocabulary's softmax.
    auto, masked, _ = _loss("summarize", "auto", tmp_path)
    full, full_reference, _ = _loss("summarize", "full", tmp_path)
    assert auto == pytest.approx(full, rel=1e-6) == pytest.approx(full_reference, rel=1e-5)
    assert masked < full


def test_an_unknown_action_softmax_is_refused() -> None:
    with pytest.raises(SeqilError, match="action_softmax must be one of full, allowed, auto"):
        parse_config(BCConfig, ["--action-softmax", "tags"], algo="bc")
