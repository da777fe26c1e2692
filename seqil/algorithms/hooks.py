"""The one way to extend a Trainer's training step: input hooks, a loss hook, log providers.

Every seqil Trainer — the learners' :class:`~seqil.algorithms.trainer.ImitationTrainer` and a
user's ``SeqilSeq2SeqTrainer`` — mixes in :class:`SeqilTrainerMixin`; scheduled sampling
rewrites batches through an input hook, the RL objectives replace the loss through the loss
hook, and both add their statistics to the logged dict through log providers. The learners
(``seqil train``) and the callbacks (``seqil.callbacks``) install the same hooks.

See docs/design.md §4.1, §4.10.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

InputHook = Callable[[Any, torch.nn.Module, dict[str, Any]], dict[str, Any]]
"""``f(trainer, model, inputs) -> inputs``: rewrites a training batch before the loss."""
LossHook = Callable[[Any, torch.nn.Module, dict[str, Any]], Any]
"""``f(trainer, model, inputs) -> (loss, outputs) | None``: the training loss; None defers
to the Trainer's own loss for this batch (e.g. a BC step between RL steps)."""
LogProvider = Callable[[], dict[str, float]]
"""``f() -> {name: value}``: added to every training log (the dict that has ``loss``)."""

EXTRA_COLUMNS = ("example_index",)
"""Batch columns the hooks may read that the model must never see."""


class SeqilTrainerMixin:
    """Lets seqil rewrite training batches (``seqil_input_hooks``), replace the training
    loss (``seqil_loss_hook``) and add log keys (``seqil_log_providers``). Mix it in before
    the Trainer class::

        class MyTrainer(SeqilTrainerMixin, Seq2SeqTrainer): ...

    Subclasses that change the default loss override :meth:`base_loss`, not
    ``compute_loss``, so that hooks run the same way for every trainer.
    """

    seqil_input_hooks: list[InputHook]
    seqil_loss_hook: LossHook | None
    seqil_log_providers: list[LogProvider]

    def add_input_hook(self, hook: InputHook) -> None:
        self.seqil_input_hooks = [*getattr(self, "seqil_input_hooks", []), hook]

    def set_loss_hook(self, hook: LossHook | None) -> None:
        self.seqil_loss_hook = hook

    def add_log_provider(self, provider: LogProvider) -> None:
        self.seqil_log_providers = [*getattr(self, "seqil_log_providers", []), provider]

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        inputs = dict(inputs)
        if model.training:
            for hook in getattr(self, "seqil_input_hooks", ()):
                inputs = hook(self, model, inputs)
            loss_hook = getattr(self, "seqil_loss_hook", None)
            if loss_hook is not None:
                result = loss_hook(self, model, inputs)
                if result is not None:
                    loss, outputs = result
                    return (loss, outputs) if return_outputs else loss
        for key in EXTRA_COLUMNS:
            inputs.pop(key, None)
        return self.base_loss(model, inputs, return_outputs, num_items_in_batch)

    def base_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        """The loss when no hook replaces it: the Trainer's own."""
        return super().compute_loss(  # type: ignore[misc]
            model, inputs, return_outputs=return_outputs, num_items_in_batch=num_items_in_batch
        )

    def prediction_step(self, model, inputs, prediction_loss_only, ignore_keys=None, **kwargs):
        """With ``compute_metrics_for(task, tokenizer)`` as ``compute_metrics``, predict by
        the task's masked greedy decode (``seqil evaluate``'s greedy output) instead of the
        Trainer's unmasked teacher-forced logits, whose argmax repeats frequent tokens
        (descrambling's τ near −1 where the masked decode gives −0.1). The loss is the
        Trainer's, unchanged."""
        task = getattr(self.compute_metrics, "seqil_task", None)
        if task is None or prediction_loss_only:
            return super().prediction_step(  # type: ignore[misc]
                model, inputs, prediction_loss_only, ignore_keys=ignore_keys, **kwargs
            )
        loss, _, _ = super().prediction_step(  # type: ignore[misc]
            model, inputs, True, ignore_keys=ignore_keys, **kwargs
        )
        return (
            loss,
            masked_greedy(model, task, self.compute_metrics.seqil_tokenizer, inputs),
            inputs.get("labels"),
        )

    def log(self, logs: dict[str, float], *args: Any, **kwargs: Any) -> None:
        # Added here, not in a callback's on_log: by then log_history and the report_to
        # integrations have already taken the dict.
        if "loss" in logs:
            for provider in getattr(self, "seqil_log_providers", ()):
                logs.update(provider())
        super().log(logs, *args, **kwargs)  # type: ignore[misc]


def masked_greedy(model: torch.nn.Module, task: Any, tokenizer: Any, inputs: dict[str, Any]):
    """[B, T] greedy outputs of ``model`` under ``task``'s action mask for a batch's sources
    (EOS kept, padded with the pad id): the decode ``seqil evaluate`` scores."""
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.rollin import roll_in

    pad, eos = int(tokenizer.pad_token_id), int(tokenizer.eos_token_id)
    input_ids = inputs["input_ids"]
    attention_mask = inputs.get("attention_mask")
    if attention_mask is None:
        attention_mask = (input_ids != pad).long()
    was_training = model.training
    model.eval()
    with torch.no_grad():
        rollin = roll_in(
            model, input_ids, attention_mask, max_length=task.max_target_length, eos_id=eos,
            pad_id=pad, action_mask=TaskActions(task, tokenizer, model.config.vocab_size),
        )  # fmt: skip
    model.train(was_training)
    return rollin.tokens  # EOS included where a row ended, pad after it
