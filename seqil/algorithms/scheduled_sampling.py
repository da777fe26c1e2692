"""Scheduled sampling (Bengio, Vinyals, Jaitly and Shazeer 2015; DESIGN.md §3).

Online, per token: at training step i each decoder input is the gold token with
probability ε_i and the model's own prediction otherwise, ε_i decaying on one of the
schedules of ``schedules.py``. The model's predictions come from a first, gradient-free
teacher-forced pass over the batch (the parallel approximation of Duckworth et al. 2019:
one extra forward instead of T sequential decoder passes); the loss is taken on the second
pass over the mixed inputs.

Labels stay the reference (``labels=reference``: Bengio et al.'s choice, inconsistent once
the prefix has drifted — the reference's next word may no longer be the right one) or come
from the oracle given the mixed prefix (``labels=oracle``: the consistent target, as in
DAgger).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from seqil.algorithms.config import ImitationConfig
from seqil.algorithms.engine import (
    IGNORE_INDEX,
    Prepared,
    check_not_clobbering,
    finish_run,
    make_trainer,
    prepare,
)
from seqil.algorithms.schedules import SCHEDULES, schedule_value
from seqil.errors import SeqilError

LABEL_SOURCES = ("reference", "oracle")


@dataclass
class ScheduledSamplingConfig(ImitationConfig):
    """Scheduled sampling's options (plus the shared ones)."""

    algo: str = field(default="scheduled_sampling", metadata={"help": "the learner"})
    epsilon_schedule: str = field(
        default="linear",
        metadata={"help": f"gold-token probability ε_i over steps: {', '.join(SCHEDULES)}"},
    )
    epsilon_start: float = field(default=1.0, metadata={"help": "ε at step 0"})
    epsilon_end: float = field(
        default=0.25, metadata={"help": "ε at the last step (linear schedule)"}
    )
    epsilon_p: float = field(default=0.999, metadata={"help": "exponential: ε_i = p^i"})
    epsilon_k: float = field(
        default=500.0, metadata={"help": "inverse sigmoid: ε_i = k / (k + exp(i / k))"}
    )
    labels_from: str = field(
        default="reference",
        metadata={"help": "targets: 'reference' (Bengio et al.) or 'oracle' (consistent)"},
    )

    def __post_init__(self) -> None:
        if self.epsilon_schedule not in SCHEDULES:
            raise SeqilError(f"epsilon_schedule must be one of {', '.join(SCHEDULES)}")
        if self.labels_from not in LABEL_SOURCES:
            raise SeqilError(f"labels_from must be one of {', '.join(LABEL_SOURCES)}")
        for name in ("epsilon_start", "epsilon_end", "epsilon_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SeqilError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        super().__post_init__()


class MixInputs:
    """The per-batch hook: replace gold decoder inputs by the model's predictions.

    Args:
        prepared: the run (for the oracle, ids and references).
        config: the schedule.
        seed: the random source of the gold/model coin flips.
    """

    def __init__(self, prepared: Prepared, config: ScheduledSamplingConfig, seed: int) -> None:
        self.prepared = prepared
        self.config = config
        self.generator = torch.Generator().manual_seed(seed)
        self.last_epsilon = config.epsilon_start

    def epsilon(self, step: int, total: int) -> float:
        c = self.config
        return schedule_value(
            c.epsilon_schedule,
            step,
            start=c.epsilon_start,
            end=c.epsilon_end,
            horizon=max(total, 1),
            p=c.epsilon_p,
            k=c.epsilon_k,
        )

    def __call__(self, trainer: Any, model: torch.nn.Module, inputs: dict[str, Any]):
        labels = inputs["labels"]
        gold = getattr(model, "module", model).prepare_decoder_input_ids_from_labels(labels=labels)
        eps = self.epsilon(trainer.state.global_step, trainer.state.max_steps)
        self.last_epsilon = eps
        with torch.no_grad():
            logits = model(
                input_ids=inputs["input_ids"],
                attention_mask=inputs["attention_mask"],
                decoder_input_ids=gold,
            ).logits
        predicted = logits.argmax(-1)  # predicted[:, t] is the guess for position t
        eos, pad = self.prepared.eos_id, self.prepared.pad_id
        # Decoder input t+1 is the token at position t: the gold one or the model's guess.
        coin = torch.rand(labels.shape, generator=self.generator).to(labels.device) >= eps
        usable = (labels != IGNORE_INDEX) & (predicted != eos) & (predicted != pad)
        use_model = coin & usable
        mixed_tokens = torch.where(use_model, predicted, labels.clamp(min=0))
        mixed = gold.clone()
        mixed[:, 1:] = torch.where(use_model[:, :-1], mixed_tokens[:, :-1], gold[:, 1:])
        inputs["decoder_input_ids"] = mixed
        if self.config.labels_from == "oracle":
            inputs["labels"] = self._oracle_labels(mixed[:, 1:], labels)
        return inputs

    def _oracle_labels(self, prefix_tokens: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """The oracle's action at every state of the mixed prefix ([B, T] like ``labels``)."""
        prepared = self.prepared
        valid = labels != IGNORE_INDEX
        lengths = valid.long().sum(1)
        content = (valid & (labels != prepared.eos_id)).long().sum(1)
        references = torch.where(valid, labels, prepared.pad_id).cpu()
        tokens = prefix_tokens.cpu()
        # States 0..len-1 of the mixed prefix; the last state's prefix has len-1 tokens.
        oracle_labels = prepared.oracle.label(
            tokens, (lengths - 1).clamp(min=0), references, content
        )
        targets = oracle_labels.targets(ignore_index=IGNORE_INDEX)[:, : labels.shape[1]]
        return torch.where(valid.cpu(), targets, IGNORE_INDEX).to(labels.device)


def train(config: ScheduledSamplingConfig) -> dict[str, Any]:
    """Train with scheduled sampling; return the dev metrics."""
    check_not_clobbering(config)
    prepared = prepare(config)
    dataset = prepared.train.select_columns(["input_ids", "labels"])
    hook = MixInputs(prepared, config, seed=config.seed)
    trainer = make_trainer(prepared, dataset, batch_hook=hook)
    result = trainer.train()
    return finish_run(prepared, result.global_step, {"final_epsilon": float(hook.last_epsilon)})
