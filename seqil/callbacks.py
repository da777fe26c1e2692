"""Callbacks (and a trainer mixin) for a plain Hugging Face ``Seq2SeqTrainer`` script.

- ``ExposureBiasCallback``: exposure-bias figures at every evaluation (``eval_exposure/…``);
- ``DAggerCallback``: every N epochs or steps, roll in with the current model on training
  inputs, label with the oracle and add the trajectories to an ``AggregatedDataset``;
- ``ScheduledSamplingCallback``: scheduled sampling's ε schedule driving the batches;
- ``RLLossCallback``: a mixed ML + RL loss (or any RL learner's) in place of the Trainer's.

The first two go in the usual place, ``Trainer(callbacks=[...])``, or through
``callback.attach(trainer)``; either way they log through the trainer, so their figures
reach every ``report_to`` integration. The last two rewrite batches or the loss, which a
callback cannot do alone: mix ``SeqilTrainerMixin`` into the Trainer class (or use
``SeqilSeq2SeqTrainer``) and call ``callback.attach(trainer)``. An ``AggregatedDataset``
needs seqil's ``Collator`` (its rows carry their own roll-in's decoder inputs)::

    dataset = AggregatedDataset(task.encode(train, tokenizer), start_id=tokenizer.pad_token_id)
    trainer = SeqilSeq2SeqTrainer(model=model, args=args, train_dataset=dataset,
                                  data_collator=Collator(tokenizer.pad_token_id))
    DAggerCallback(task, tokenizer, dataset, every_epochs=1).attach(trainer)
    ExposureBiasCallback(task, tokenizer, task.load(split="validation")).attach(trainer)
    trainer.train()

See docs/design.md §4.10, §5.5.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import torch
from transformers import Seq2SeqTrainer, TrainerCallback

from seqil.algorithms.hooks import SeqilTrainerMixin
from seqil.errors import SeqilError

PREFIX = "eval_exposure/"


def _constructing_trainer() -> Any:
    """The Trainer whose ``__init__`` is running, or None.

    ``Trainer(callbacks=[cb])`` calls ``cb.on_init_end`` from its own ``__init__`` but
    hands a callback no reference to itself; a callback that logs needs ``trainer.log``
    (the route to every ``report_to`` integration), so it finds the trainer on the stack.
    """
    import sys

    from transformers import Trainer

    frame = sys._getframe(1)
    while frame is not None:
        candidate = frame.f_locals.get("self")
        if isinstance(candidate, Trainer):
            return candidate
        frame = frame.f_back
    return None


def _bind_trainer(callback: Any, name: str) -> Any:
    """``callback.trainer``, found at ``on_init_end`` when the callback was passed to the
    Trainer's constructor; one clear error where no trainer can be found."""
    if callback.trainer is None:
        trainer = _constructing_trainer()
        if trainer is None:
            raise SeqilError(
                f"{name} logs through its trainer and found none: build the Trainer, then "
                f"call {name}(...).attach(trainer)"
            )
        callback.trainer = trainer
    return callback.trainer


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
        task.check_rows(self.raw)  # a split of another task would score nonsense
        self.encoded = task.encode(self.raw, tokenizer)
        self.batch_size, self.min_count = batch_size, min_count
        self.trainer: Any = None
        self.history: list[dict[str, float]] = []

    def attach(self, trainer: Any) -> ExposureBiasCallback:
        """Let the callback log through ``trainer`` (adds it to the trainer if needed).
        Passing it as ``Trainer(callbacks=[...])`` does the same."""
        self.trainer = trainer
        if self not in trainer.callback_handler.callbacks:
            trainer.add_callback(self)
        return self

    def on_init_end(self, args, state, control, **kwargs):  # type: ignore[override]
        _bind_trainer(self, "ExposureBiasCallback")
        return control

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


# ---------------------------------------------------------------------- the trainer
class SeqilSeq2SeqTrainer(SeqilTrainerMixin, Seq2SeqTrainer):
    """``Seq2SeqTrainer`` with :class:`~seqil.algorithms.hooks.SeqilTrainerMixin` (the hooks
    the learners' own trainer uses)."""


def _require_mixin(trainer: Any, what: str) -> None:
    if not isinstance(trainer, SeqilTrainerMixin):
        raise SeqilError(
            f"{what} rewrites batches or the loss: build the trainer from a class that mixes "
            "in seqil.algorithms.hooks.SeqilTrainerMixin (e.g. seqil.callbacks.SeqilSeq2SeqTrainer)"
        )


def _prepared(task: Any, tokenizer: Any, model: Any, args: Any) -> Any:
    """The engine's view of a user's own task, tokenizer, model and arguments."""
    from seqil.algorithms.setup import Prepared

    return Prepared(
        config=args, task=task, tokenizer=tokenizer, model=model, oracle=task.oracle(tokenizer),
        train_raw=None, train=None, eval_raw=None, eval=None,
    )  # fmt: skip


# ---------------------------------------------------------------------- DAgger
class AggregatedDataset(torch.utils.data.Dataset):
    """Training examples that grow: the encoded references plus every DAgger round.

    Every row has ``input_ids``, ``decoder_input_ids`` and ``labels`` (reference rows get
    decoder inputs = [start] + reference, shifted), plus ``round`` (0 for the references).
    Map-style on purpose: the Trainer's sampler reads ``len()`` when each epoch starts, so
    rows added during training are drawn from the next epoch on (that epoch keeps the step
    count the run started with; set ``max_steps`` for a fixed budget).

    Args:
        encoded: the encoded training split (``input_ids``, ``labels``).
        start_id: the decoder start token (T5: the pad id).
    """

    def __init__(self, encoded: Any, start_id: int) -> None:
        self.start_id = int(start_id)
        self.rows: list[dict[str, Any]] = []
        for row in encoded:
            labels = list(row["labels"])
            self.rows.append(
                {
                    "input_ids": list(row["input_ids"]),
                    "decoder_input_ids": [self.start_id, *labels[:-1]],
                    "labels": labels,
                    "round": 0,
                }
            )
        self.references = encoded
        self.rounds = 0

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.rows[index]

    def add_round(self, collected: Any) -> int:
        """Append the rows of a ``collect`` result as the next round; returns its number."""
        self.rounds += 1
        for row in collected:
            self.rows.append(
                {
                    "input_ids": list(row["input_ids"]),
                    "decoder_input_ids": list(row["decoder_input_ids"]),
                    "labels": list(row["labels"]),
                    "round": self.rounds,
                }
            )
        return self.rounds


class DAggerCallback(TrainerCallback):
    """DAgger inside any Trainer: every ``every_epochs`` epochs (or ``every_steps`` steps),
    roll in with π_i = β_i π* + (1 − β_i) π̂ on ``examples_per_round`` training inputs, label
    every visited state with the oracle and add the trajectories to ``dataset``.

    Args:
        task, tokenizer: the task and the model's tokenizer.
        dataset: the Trainer's ``train_dataset``, an :class:`AggregatedDataset`.
        every_epochs / every_steps: when to collect (one of them; default every epoch).
        beta: β_i of round i = 1, 2, …: a number or a function of i (default 0.5^i).
        examples_per_round: inputs rolled in per round (default: every reference input).
        mixing: ``state`` or ``roll``; sample: sampled instead of greedy roll-ins.
        seed: the roll-ins' random source (round i's streams are ``round_seed(seed, i, …)``:
            never shared with another seed's rounds).
    """

    def __init__(
        self,
        task: Any,
        tokenizer: Any,
        dataset: AggregatedDataset,
        *,
        every_epochs: int | None = None,
        every_steps: int | None = None,
        beta: float | Any = None,
        examples_per_round: int | None = None,
        mixing: str = "state",
        sample: bool = False,
        seed: int = 0,
    ) -> None:
        if not isinstance(dataset, AggregatedDataset):
            raise SeqilError("DAggerCallback needs the trainer's AggregatedDataset")
        if every_epochs is None and every_steps is None:
            every_epochs = 1
        if every_epochs is not None and every_steps is not None:
            raise SeqilError("give DAggerCallback every_epochs or every_steps, not both")
        for name, value in (("every_epochs", every_epochs), ("every_steps", every_steps)):
            if value is not None and value < 1:
                raise SeqilError(f"{name} must be >= 1, got {value}")
        if examples_per_round is not None and examples_per_round < 1:
            raise SeqilError(f"examples_per_round must be >= 1, got {examples_per_round}")
        from seqil.mdp.rollin import MIXINGS

        if mixing not in MIXINGS:
            raise SeqilError(f"mixing must be one of {', '.join(MIXINGS)}, got {mixing!r}")
        self.task, self.tokenizer, self.dataset = task, tokenizer, dataset
        self.every_epochs, self.every_steps = every_epochs, every_steps
        self.beta = beta if beta is not None else (lambda i: 0.5**i)
        if not callable(self.beta):
            if isinstance(self.beta, bool) or not isinstance(self.beta, (int, float)):
                raise SeqilError(f"beta must be a number in [0, 1] or a function, got {beta!r}")
        self.beta_of(1)  # a β outside [0, 1] is refused now, not at the first round
        self.examples_per_round = examples_per_round
        self.mixing, self.sample, self.seed = mixing, sample, seed
        self.trainer: Any = None
        self.log: list[dict[str, float]] = []
        self.skipped: list[int] = []
        """Global steps at which a round was due but skipped: no training step was left."""

    def attach(self, trainer: Any) -> DAggerCallback:
        """Let the callback log through ``trainer`` (adds it to the trainer if needed).
        Passing it as ``Trainer(callbacks=[...])`` does the same."""
        _check_collator(trainer)
        self.trainer = trainer
        if self not in trainer.callback_handler.callbacks:
            trainer.add_callback(self)
        return self

    def on_init_end(self, args, state, control, **kwargs):  # type: ignore[override]
        _check_collator(_bind_trainer(self, "DAggerCallback"))
        return control

    def beta_of(self, round_index: int) -> float:
        value = self.beta(round_index) if callable(self.beta) else float(self.beta)
        if not 0.0 <= value <= 1.0:
            raise SeqilError(f"beta of round {round_index} is {value}, outside [0, 1]")
        return float(value)

    def collect_round(self, model: Any, args: Any) -> int:
        """One DAgger round now (``seqil.algorithms.imitation.dagger.collect_round``, the round of
        ``seqil train --algo dagger``): roll in, label, aggregate. Returns the round number."""
        from seqil.algorithms.imitation.dagger import collect_round, rollin_collector

        round_index = self.dataset.rounds + 1
        prepared = _prepared(self.task, self.tokenizer, model, args)
        beta = self.beta_of(round_index)
        collected = collect_round(
            prepared, self.dataset.references.select_columns(["input_ids", "labels"]),
            round_index, beta=beta, seed=self.seed,
            collector=rollin_collector(mixing=self.mixing, sample=self.sample),
            examples=self.examples_per_round, desc=f"DAgger round {round_index}",
        )  # fmt: skip
        self.dataset.add_round(collected)
        entry = {"round": float(round_index), "beta": beta, "examples": float(len(collected))}
        self.log.append(entry)
        if self.trainer is not None:
            self.trainer.log({f"dagger/{k}": v for k, v in entry.items()})
        return round_index

    def _due(self, state: Any, model: Any) -> bool:
        """A round is due; it runs only if a training step is left to learn from it."""
        if model is None:
            return False
        if state.max_steps and state.global_step >= state.max_steps:
            self.skipped.append(int(state.global_step))
            return False
        return True

    def on_epoch_end(self, args, state, control, model=None, **kwargs):  # type: ignore[override]
        if self.every_epochs is not None:
            epoch = int(round(state.epoch or 0))
            if epoch > 0 and epoch % self.every_epochs == 0 and self._due(state, model):
                self.collect_round(model, args)
        return control

    def on_step_end(self, args, state, control, model=None, **kwargs):  # type: ignore[override]
        if self.every_steps is not None:
            step = state.global_step
            if step > 0 and step % self.every_steps == 0 and self._due(state, model):
                self.collect_round(model, args)
        return control


def _check_collator(trainer: Any) -> None:
    """An ``AggregatedDataset`` row carries the decoder inputs of its own roll-in, which
    transformers' collators cannot pad ("excessive nesting (decoder_input_ids)")."""
    from transformers import DataCollatorForSeq2Seq, DataCollatorWithPadding, default_data_collator

    collator = getattr(trainer, "data_collator", None)
    if isinstance(collator, (DataCollatorForSeq2Seq, DataCollatorWithPadding)) or (
        collator is default_data_collator
    ):
        raise SeqilError(
            f"an AggregatedDataset needs seqil's collator, not {type(collator).__name__}: "
            "pass data_collator=seqil.algorithms.data.Collator(tokenizer.pad_token_id) to "
            "the Trainer (its rows carry their roll-in's decoder_input_ids)"
        )


# ---------------------------------------------------------------------- scheduled sampling
class ScheduledSamplingCallback(TrainerCallback):
    """Scheduled sampling (Bengio et al. 2015) in a :class:`SeqilTrainerMixin` trainer: each
    training batch's decoder inputs become the model's own greedy actions with probability
    1 − ε_i, ε_i on ``schedule`` over the run's steps — the batch rewrite of ``seqil train
    --algo scheduled_sampling`` (``scheduled_sampling.mix_decoder_inputs``): the model's
    tokens are drawn in eval mode under the task's action mask of the mixed prefix
    (``model_pass`` ``sequential``: a greedy decode of the mixed prefix; ``parallel``: one
    pass on the gold prefix), so every decoder input is a reachable state; labels from the
    oracle (default) or the reference. ε is logged as ``scheduled_sampling/epsilon``; the
    hook's ``last_from_model`` marks the substituted positions of the last batch.
    """

    def __init__(
        self,
        task: Any,
        tokenizer: Any,
        *,
        schedule: str = "linear",
        start: float = 1.0,
        end: float = 0.25,
        p: float = 0.999,
        k: float = 500.0,
        labels_from: str = "oracle",
        model_pass: str = "sequential",
        seed: int = 0,
    ) -> None:
        from seqil.algorithms.imitation.scheduled_sampling import LABEL_SOURCES, MODEL_PASSES
        from seqil.algorithms.schedules import SCHEDULES

        if schedule not in SCHEDULES:
            raise SeqilError(f"schedule must be one of {', '.join(SCHEDULES)}")
        if labels_from not in LABEL_SOURCES:
            raise SeqilError(f"labels_from must be one of {', '.join(LABEL_SOURCES)}")
        if model_pass not in MODEL_PASSES:
            raise SeqilError(f"model_pass must be one of {', '.join(MODEL_PASSES)}")
        self.task, self.tokenizer, self.seed = task, tokenizer, seed
        self.options = SimpleNamespace(
            epsilon_schedule=schedule, epsilon_start=start, epsilon_end=end, epsilon_p=p,
            epsilon_k=k, labels_from=labels_from, model_pass=model_pass,
        )  # fmt: skip
        self.hook: Any = None
        self.trainer: Any = None

    def attach(self, trainer: Any) -> ScheduledSamplingCallback:
        from seqil.algorithms.imitation.scheduled_sampling import MixInputs

        _require_mixin(trainer, "ScheduledSamplingCallback")
        prepared = _prepared(self.task, self.tokenizer, trainer.model, trainer.args)
        self.hook = MixInputs(prepared, self.options, seed=self.seed)  # type: ignore[arg-type]
        trainer.add_input_hook(self.hook)
        trainer.add_log_provider(
            lambda: {"scheduled_sampling/epsilon": float(self.hook.last_epsilon)}
        )
        self.trainer = trainer
        if self not in trainer.callback_handler.callbacks:
            trainer.add_callback(self)
        return self


# ---------------------------------------------------------------------- mixed ML + RL
class RLLossCallback(TrainerCallback):
    """Replace a :class:`SeqilTrainerMixin` trainer's training loss by an RL objective —
    by default Paulus et al.'s mixed L = γ L_rl + (1 − γ) L_ml with a self-critical
    baseline — and log its reward statistics with the loss.

    Args:
        task, tokenizer: the task and the model's tokenizer.
        options: any field of ``seqil.algorithms.rl.common.RLConfig`` (``reward``, ``baseline``,
            ``rl_weight``, ``ml_weight``, ``kl_coef``, ``shaping`` …; ``reward`` defaults to the
            task's ``default_reward``); ``gamma`` sets
            rl_weight = γ and ml_weight = 1 − γ.
    """

    def __init__(self, task: Any, tokenizer: Any, *, gamma: float | None = 0.9984, **options):
        from seqil.algorithms.rl.common import rl_options

        if gamma is not None:
            if not 0.0 <= gamma <= 1.0:
                raise SeqilError(f"gamma must be in [0, 1], got {gamma}")
            options.setdefault("rl_weight", gamma)
            options.setdefault("ml_weight", 1.0 - gamma)
        options.setdefault("baseline", "greedy")
        options.setdefault("reward", task.default_reward)
        self.task, self.tokenizer = task, tokenizer
        self._given = set(options)
        self.options = rl_options(**options)  # validated now: bad options fail early
        self.objective: Any = None

    def attach(self, trainer: Any) -> RLLossCallback:
        from seqil.algorithms.rl.common import RLObjective, rl_loss_hook

        _require_mixin(trainer, "RLLossCallback")
        options = SimpleNamespace(**vars(self.options))
        options.seed = trainer.args.seed if "seed" not in self._given else options.seed
        prepared = _prepared(self.task, self.tokenizer, trainer.model, trainer.args)
        self.objective = RLObjective(prepared, options)

        trainer.set_loss_hook(rl_loss_hook(self.objective))
        trainer.add_log_provider(
            lambda: {f"rl/{k}": v for k, v in self.objective.pop_stats().items()}
        )
        if self not in trainer.callback_handler.callbacks:
            trainer.add_callback(self)
        return self
