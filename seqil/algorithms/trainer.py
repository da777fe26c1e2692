"""The learners' Trainer, and how every run ends: a free-running dev evaluation, saved.

``ImitationTrainer`` is a ``Seq2SeqTrainer`` with seqil's hooks (``SeqilTrainerMixin``) whose
default loss trains a whole trajectory per example: hard labels (the oracle's action at every
position, cross-entropy summed over tokens) or, when the batch carries a cost table, the
cost-sensitive soft targets of ``seqil.algorithms.losses``. ``finish_run`` decodes the dev
split greedily through the MDP layer, scores it (task metrics, oracle loss, TF / FR error)
and writes the run folder with ``seqil.runs.save_run``.

See docs/design.md §4.1, §4.2.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from transformers import Seq2SeqTrainer

from seqil.algorithms.data import Collator
from seqil.algorithms.hooks import InputHook, LogProvider, LossHook, SeqilTrainerMixin
from seqil.algorithms.losses import (
    ACTION_SOFTMAXES,
    SOFT_TEMPERATURE,
    allowed_nll,
    cost_sensitive_loss,
)
from seqil.algorithms.setup import Prepared
from seqil.errors import SeqilError
from seqil.mdp.actions import StateActions, rollin_state_actions
from seqil.mdp.batching import IGNORE_INDEX, strip_reference
from seqil.mdp.token_errors import token_errors
from seqil.models.heads import candidate_head, supports_candidate_head
from seqil.runs import push_run, save_run
from seqil.tasks.family import MultiTask


class ImitationTrainer(SeqilTrainerMixin, Seq2SeqTrainer):
    """A ``Seq2SeqTrainer`` that trains on roll-ins and, when present, soft targets.

    Args (beyond the Trainer's):
        soft_temperature: τ of the soft targets built from the batch's cost table, in units
            of each state's smallest non-zero cost gap (``soft_targets``).
        eos_id: the EOS id (the column of ``cost_eos``).
        actions: the task's action constraint (``Prepared.action_mask()``, a
            ``TaskActions``): the soft targets live on each state's allowed actions only.
            Required for batches with a cost table; the hard-label path never uses it.
        input_hooks, loss_hook, log_providers: installed through
            :class:`~seqil.algorithms.hooks.SeqilTrainerMixin` (scheduled sampling rewrites
            decoder inputs with an input hook; the RL learners' objective is a loss hook).
        in_order: read the training rows in dataset order (a task family's schedule has
            already drawn and ordered them, ``family_schedule``) instead of shuffling.
        action_softmax: the hard-label loss's softmax (``ACTION_SOFTMAXES``): ``full`` over
            the vocabulary, ``allowed`` over each state's allowed actions (``allowed_nll``),
            ``auto`` allowed where the task has a fixed candidate set per source.
    """

    def __init__(
        self,
        *args: Any,
        soft_temperature: float = SOFT_TEMPERATURE,
        eos_id: int = 1,
        actions: Any = None,
        input_hooks: Sequence[InputHook] = (),
        loss_hook: LossHook | None = None,
        log_providers: Sequence[LogProvider] = (),
        in_order: bool = False,
        action_softmax: str = "full",
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.in_order = in_order
        if action_softmax not in ACTION_SOFTMAXES:
            raise SeqilError(
                f"action_softmax must be one of {', '.join(ACTION_SOFTMAXES)}, got "
                f"{action_softmax!r}"
            )
        if action_softmax != "full" and actions is None:
            raise SeqilError(f"action_softmax {action_softmax!r} needs the task's actions=")
        self.action_softmax = action_softmax
        if soft_temperature <= 0:
            raise SeqilError(f"soft_temperature must be > 0, got {soft_temperature}")
        self.soft_temperature = soft_temperature
        self.eos_id = eos_id
        self.actions = actions
        self.seqil_input_hooks = list(input_hooks)
        self.seqil_loss_hook = loss_hook
        self.seqil_log_providers = list(log_providers)

    def _get_train_sampler(self, train_dataset: Any = None) -> Any:
        if self.in_order:
            dataset = train_dataset if train_dataset is not None else self.train_dataset
            return torch.utils.data.SequentialSampler(dataset)
        return super()._get_train_sampler(train_dataset)

    def base_loss(
        self,
        model: torch.nn.Module,
        inputs: dict[str, Any],
        return_outputs: bool = False,
        num_items_in_batch: Any = None,
    ):
        """Hard labels: token-summed cross-entropy; a cost table: the soft-target loss."""
        cost_keys = ("cost_ref_tokens", "cost_ref", "cost_other", "cost_eos")
        if "cost_ref" not in inputs:
            for key in cost_keys:
                inputs.pop(key, None)
            if num_items_in_batch is None or not model.training:
                return super().base_loss(model, inputs, return_outputs, num_items_in_batch)
            return self._token_sum_loss(model, inputs, return_outputs, num_items_in_batch)
        if self.args.label_smoothing_factor:
            raise SeqilError(
                "label_smoothing_factor smooths hard labels; a cost-sensitive target "
                "(AggreVaTe's, LOLS's) is already a distribution over the actions: set it to 0"
            )
        costs = [inputs.pop(key) for key in cost_keys]
        labels = inputs.pop("labels")
        decoder_input_ids = inputs.pop("decoder_input_ids", None)
        if decoder_input_ids is None:
            decoder_input_ids = self.accelerator.unwrap_model(
                model
            ).prepare_decoder_input_ids_from_labels(labels=labels.clamp(min=0))
        if self.actions is None:
            raise SeqilError(
                "cost-sensitive targets live on the task's allowed actions: build the trainer "
                "with actions=prepared.action_mask() (make_trainer does)"
            )
        outputs = model(**inputs, decoder_input_ids=decoder_input_ids)
        logits = outputs.logits
        # The allowed actions of every state t = decoder_input_ids[:, 1 : t + 1], built on
        # the CPU from the task's masks (the candidate form where it has one, else [B, T, V]).
        allowed = rollin_state_actions(
            self.actions, inputs["input_ids"], decoder_input_ids, logits.shape[1], logits.shape[2]
        )
        loss = cost_sensitive_loss(
            logits, *costs, self.eos_id, self.soft_temperature, labels != IGNORE_INDEX, allowed
        )
        return (loss, outputs) if return_outputs else loss

    def _allowed_actions(
        self, model: torch.nn.Module, inputs: dict[str, Any], steps: int
    ) -> StateActions | None:
        """The allowed actions of the batch's states when the loss normalises over them
        (``action_softmax``), else None (the softmax over the vocabulary)."""
        if self.action_softmax == "full":
            return None
        source, prefix = inputs["input_ids"], inputs["decoder_input_ids"]
        if self.action_softmax == "auto":
            if self.actions.candidates(source) is None:
                return None
        vocab = model.config.vocab_size
        return rollin_state_actions(self.actions, source, prefix, steps, vocab)

    def _token_sum_loss(
        self, model: torch.nn.Module, inputs: dict[str, Any], return_outputs: bool, count: Any
    ):
        """Cross-entropy summed over the batch's label tokens, divided by ``count`` — the
        Trainer's ``num_items_in_batch``: the label tokens of every gradient-accumulation
        micro-batch and, with ``average_tokens_across_devices``, of every rank.

        The Trainer would pass ``count`` to the model, but T5 (transformers 5) accepts and
        ignores it, so each rank would average its own tokens and then be scaled by the
        number of processes. With the sum / global count here, DDP's gradient mean equals
        one process on the global batch (tested), and gradient accumulation is exact.
        """
        labels = inputs.pop("labels")
        # The Trainer's own label smoother never runs here (this loss replaces its loss).
        smoothing = float(self.args.label_smoothing_factor)
        unwrapped = self.accelerator.unwrap_model(model)
        if inputs.get("decoder_input_ids") is None:
            inputs["decoder_input_ids"] = unwrapped.prepare_decoder_input_ids_from_labels(
                labels=labels
            )
        allowed = self._allowed_actions(unwrapped, inputs, labels.shape[1])
        if allowed is None:
            outputs = model(**inputs)
            logits = outputs.logits
            loss = torch.nn.functional.cross_entropy(
                logits.float().reshape(-1, logits.shape[-1]),
                labels.reshape(-1).to(logits.device),
                ignore_index=IGNORE_INDEX,
                reduction="sum",
                label_smoothing=smoothing,
            )
        elif allowed.ids is not None and supports_candidate_head(unwrapped):
            with candidate_head(unwrapped, allowed.ids.to(labels.device)):
                outputs = model(**inputs)
            loss = allowed_nll(outputs.logits, labels.to(outputs.logits.device), allowed,
                               label_smoothing=smoothing)  # fmt: skip
        else:
            outputs = model(**inputs)
            if allowed.ids is not None:  # a head that cannot be swapped (BART's)
                allowed = StateActions(mask=allowed.dense(outputs.logits.shape[-1]))
            loss = allowed_nll(outputs.logits, labels.to(outputs.logits.device), allowed,
                               label_smoothing=smoothing)  # fmt: skip
        loss = loss / torch.as_tensor(count, device=loss.device, dtype=loss.dtype)
        if self.args.average_tokens_across_devices:
            loss = loss * self.accelerator.num_processes  # undone by DDP's gradient mean
        return (loss, outputs) if return_outputs else loss


def make_trainer(
    prepared: Prepared,
    train_dataset: Any,
    *,
    args: Any = None,
    callbacks: list[Any] | None = None,
    **kwargs: Any,
) -> ImitationTrainer:
    """An ``ImitationTrainer`` on ``train_dataset`` with the engine's collator and the
    task's allowed actions (for soft targets; ``actions=`` in ``kwargs`` overrides them).
    For a task family the rows are first drawn and ordered by ``family_schedule``."""
    kwargs.setdefault("actions", prepared.action_mask())
    kwargs.setdefault("action_softmax", getattr(prepared.config, "action_softmax", "full"))
    args = args or prepared.config
    if isinstance(prepared.task, MultiTask):
        train_dataset, args = family_schedule(prepared, train_dataset, args)
        kwargs["in_order"] = True
    return ImitationTrainer(
        model=prepared.model,
        args=args,
        train_dataset=train_dataset,
        data_collator=kwargs.pop("data_collator", None) or Collator(prepared.pad_id),
        processing_class=prepared.tokenizer,
        callbacks=callbacks,
        eos_id=prepared.eos_id,
        **kwargs,
    )


def family_schedule(prepared: Prepared, dataset: Any, args: Any) -> tuple[Any, Any]:
    """A task family's training rows in the order they are trained on, and ``args`` with
    the ``max_steps`` they fill.

    The run's step budget (``max_steps``, or epochs × updates per epoch over ``dataset``) is
    laid out up front as batches drawn by ``task_schedule``: task i with p_i ∝ (w_i n_i)^(1/T)
    (``task_sampling``: proportional is T = 1, temperature is ``sampling_temperature``),
    one task per batch or mixed (``task_batching``).
    """
    import copy
    import math

    from seqil.algorithms.data import task_schedule
    from seqil.tasks.family import task_probabilities

    task = prepared.task
    rows = task.row_tasks(dataset["input_ids"], prepared.tokenizer)
    counts = [0] * len(task.members)
    for index in rows:
        counts[index] += 1
    sampling = getattr(args, "task_sampling", "proportional")
    temperature = (
        float(getattr(args, "sampling_temperature", 1.0)) if sampling == "temperature" else 1.0
    )
    probabilities = task_probabilities(counts, [m.weight for m in task.members], temperature)
    world = max(1, int(getattr(args, "world_size", 1) or 1))
    accumulation = max(1, int(args.gradient_accumulation_steps))
    batch = int(args.per_device_train_batch_size)
    if args.max_steps and args.max_steps > 0:
        steps = int(args.max_steps)
    else:
        per_epoch = math.ceil(math.ceil(len(dataset) / (batch * world)) / accumulation)
        steps = max(1, math.ceil(args.num_train_epochs * max(1, per_epoch)))
    order = task_schedule(
        rows, probabilities, batches=steps * accumulation * world, batch_size=batch,
        per_task=getattr(args, "task_batching", "per_task") == "per_task", seed=int(args.seed),
    )  # fmt: skip
    args = copy.copy(args)
    args.max_steps = steps
    return dataset.select(order), args


def evaluate_policy(
    prepared: Prepared, dataset: Any = None, raw: Any = None
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """Greedy free-running decode of the evaluation split.

    Returns the metrics — the task's, the mean oracle loss and the teacher-forced vs
    free-running per-token error (``tf_error``, ``fr_error``, ``error_gap``) — and one record
    per example (source, prediction, references, oracle loss) for paired comparisons.
    """
    dataset = prepared.eval if dataset is None else dataset
    raw = prepared.eval_raw if raw is None else raw
    if isinstance(prepared.task, MultiTask):
        return evaluate_family(prepared, dataset, raw)
    outputs = prepared.decode(dataset)
    predictions = [prepared.task.decode(o, prepared.tokenizer) for o in outputs]
    references = [list(r) for r in raw["references"]]
    metrics = dict(prepared.task.compute_metrics(predictions, references))
    refs = [strip_reference(x, prepared.eos_id, prepared.pad_id) for x in dataset["labels"]]
    losses = [float(prepared.oracle.loss(o, r)) for o, r in zip(outputs, refs, strict=True)]
    metrics["oracle_loss"] = float(sum(losses) / max(len(losses), 1))
    scores = prepared.task.token_scores(outputs, refs)
    for name, values in scores.items():
        metrics[name] = float(sum(values) / max(len(values), 1))
    metrics.update(
        token_errors(
            prepared.model,
            prepared.action_mask(),
            prepared.oracle,
            dataset,
            outputs,
            eos_id=prepared.eos_id,
            pad_id=prepared.pad_id,
            batch_size=prepared.config.per_device_eval_batch_size,
        )  # fmt: skip
    )
    metrics["examples"] = float(len(outputs))
    records = [
        {"source": src, "prediction": pred, "references": refs_, "oracle_loss": loss}
        for src, pred, refs_, loss in zip(
            raw["source"], predictions, references, losses, strict=True
        )
    ]
    for name, values in scores.items():
        for record, value in zip(records, values, strict=True):
            record[name] = value
    return metrics, records


def evaluate_family(
    prepared: Prepared, dataset: Any, raw: Any
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """:func:`evaluate_policy` per task of a family: ``<task>/<metric>`` for every task,
    then the summary — ``score`` (the mean of the tasks' headline metrics), ``tf_error`` /
    ``fr_error`` / ``error_gap`` (means over tasks) and ``examples``."""
    from dataclasses import replace

    family = prepared.task
    metrics: dict[str, float] = {}
    records: list[dict[str, Any]] = []
    headline, errors = [], {"tf_error": [], "fr_error": [], "error_gap": []}
    for member in family.members:
        task = family.member_task(member.name)
        view = replace(prepared, task=task, oracle=task.oracle(prepared.tokenizer))
        task_metrics, task_records = evaluate_policy(
            view, family.rows_of(dataset, member.name), family.rows_of(raw, member.name)
        )
        metrics.update({f"{member.name}/{key}": value for key, value in task_metrics.items()})
        records.extend({"task": member.name, **record} for record in task_records)
        if member.metric in task_metrics:
            headline.append(task_metrics[member.metric])
        for key, values in errors.items():
            if task_metrics.get(key) is not None:
                values.append(task_metrics[key])
    metrics["score"] = float(sum(headline) / len(headline)) if headline else float("nan")
    for key, values in errors.items():
        metrics[key] = float(sum(values) / len(values)) if values else float("nan")
    metrics["examples"] = float(len(dataset))
    return metrics, records


def decode_and_score(prepared: Prepared, dataset: Any = None, raw: Any = None) -> dict[str, float]:
    """The metrics of :func:`evaluate_policy` alone."""
    return evaluate_policy(prepared, dataset, raw)[0]


# Gradient steps a run spends besides its policy's own (``train_steps``): every one counts
# in a comparison at equal steps. ``init_steps`` are the steps of the run it started from.
OTHER_STEP_KEYS = ("init_steps", "ensemble_steps", "reward_prefit_steps")


def step_totals(config: Any, metrics: dict[str, float]) -> dict[str, float]:
    """``init_steps`` (the ``total_steps`` of the seqil run ``--model`` names, when it is
    one) and ``total_steps``: the policy's steps plus every other step that went into it
    (the init, DRIL's ensemble, RED's pre-fit)."""
    out: dict[str, float] = {}
    model = getattr(config, "model", None)
    if model and (Path(model) / "metrics.json").is_file():
        import json

        start = json.loads((Path(model) / "metrics.json").read_text(encoding="utf-8"))
        steps = start.get("total_steps", start.get("train_steps"))
        if isinstance(steps, (int, float)):
            out["init_steps"] = float(steps)
    merged = {**metrics, **out}
    out["total_steps"] = float(metrics["train_steps"]) + sum(
        float(merged.get(key) or 0.0) for key in OTHER_STEP_KEYS
    )
    return out


def finish_run(
    prepared: Prepared, train_steps: int, extra: dict[str, float] | None = None
) -> dict[str, float]:
    """Evaluate the trained policy, save the run folder, return the metrics."""
    from seqil.algorithms.distributed import barrier, is_main

    metrics, records = evaluate_policy(prepared)
    metrics["train_steps"] = float(train_steps)
    metrics.update(extra or {})
    metrics.update(step_totals(prepared.config, metrics))
    if is_main():  # under DDP every rank evaluates the same policy; rank 0 saves
        out = save_run(prepared, prepared.config.output_dir, metrics, records)
        if getattr(prepared.config, "push_to_hub", False):
            push_run(prepared.config, out)
    barrier()
    return metrics
