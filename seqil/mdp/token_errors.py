"""Teacher-forced and free-running per-token error: the one judge of both (exposure bias).

At every state of a batch the oracle says which actions are optimal; an error is an action
outside that set. Teacher-forced (TF) states are the reference's prefixes and the action is
the policy's masked greedy choice there; free-running (FR) states are the policy's own
output's prefixes and the action is the one it took (EOS included; an output cut at the
maximum length counts as stopped there). ``error_gap`` = FR − TF: how much worse the
policy does on its own prefixes — a setting without a gap has no exposure bias to fix.

:func:`judge_states` is the per-batch judgement the exposure evaluation reports state by
state; :func:`token_errors` sums it over a split for the learners' final dev metrics.

See docs/design.md §5.1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from seqil.mdp.actions import masked_argmax
from seqil.mdp.batching import pad_batch, references_tensor


def teacher_forced_targets(
    references: torch.Tensor, reference_lengths: torch.Tensor, eos_id: int, pad_id: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(targets [B, M + 1], states [B, M + 1] bool): the reference's actions with EOS at
    position m (state m is the stop state) and which positions are states of each row."""
    batch = references.shape[0]
    targets = torch.cat([references, torch.full((batch, 1), pad_id)], dim=1)
    targets[torch.arange(batch), reference_lengths] = eos_id
    states = torch.arange(targets.shape[1])[None, :] <= reference_lengths[:, None]
    return targets, states


def fit_actions(actions: torch.Tensor, states: int, pad_id: int) -> torch.Tensor:
    """``actions`` [B, T'] cut or padded with ``pad_id`` to ``states`` columns."""
    out = torch.full((actions.shape[0], states), pad_id, dtype=torch.long)
    width = min(states, actions.shape[1])
    out[:, :width] = actions[:, :width].to(out.device)
    return out


@dataclass(frozen=True)
class StateJudgement:
    """The oracle's verdict on every TF and FR state of a batch (CPU tensors).

    Attributes:
        tf_ok, tf_valid: [B, M + 1] the policy's greedy TF action is optimal / the state exists.
        fr_ok, fr_valid: [B, n + 1] the output's own action is optimal / the state exists.
        fr_labels: the oracle's labels of the FR states (costs, for losses and regret).
        fr_actions: [B, n + 1] the output's actions, EOS included, padded.
        content: [B] output lengths (EOS excluded).
    """

    tf_ok: torch.Tensor
    tf_valid: torch.Tensor
    fr_ok: torch.Tensor
    fr_valid: torch.Tensor
    fr_labels: Any
    fr_actions: torch.Tensor
    content: torch.Tensor

    def counts(self) -> dict[str, float]:
        """Errors and states of each kind, summed over the batch."""
        return {
            "tf_errors": float((~self.tf_ok & self.tf_valid).sum()),
            "tf_states": float(self.tf_valid.sum()),
            "fr_errors": float((~self.fr_ok & self.fr_valid).sum()),
            "fr_states": float(self.fr_valid.sum()),
        }


def judge_states(
    oracle: Any,
    actions: Any,
    input_ids: torch.Tensor,
    references: torch.Tensor,
    reference_lengths: torch.Tensor,
    tf_logits: torch.Tensor,
    outputs: Sequence[Sequence[int]],
    *,
    eos_id: int,
    pad_id: int,
) -> StateJudgement:
    """Judge one batch: ``tf_logits`` [B, M + 1, V] are the policy's scores on the reference
    prefixes ([start] + reference as decoder input), ``outputs`` its free-running outputs
    (EOS stripped); ``actions`` the task's constraint (``TaskActions``)."""
    input_ids, references = input_ids.cpu(), references.cpu()
    reference_lengths = reference_lengths.cpu()
    tf_actions = masked_argmax(actions, input_ids, references, tf_logits.float().cpu())
    tf_labels = oracle.label(
        references, reference_lengths, references, reference_lengths, sources=input_ids
    )
    tf_ok = tf_labels.is_optimal(fit_actions(tf_actions, tf_labels.num_states, pad_id))
    content = torch.tensor([len(o) for o in outputs], dtype=torch.long)
    tokens = pad_batch([[*o, eos_id] for o in outputs], pad_id)
    fr_labels = oracle.label(tokens, content, references, reference_lengths, sources=input_ids)
    fr_actions = fit_actions(tokens, fr_labels.num_states, pad_id)
    return StateJudgement(
        tf_ok=tf_ok,
        tf_valid=tf_labels.valid,
        fr_ok=fr_labels.is_optimal(fr_actions),
        fr_valid=fr_labels.valid,
        fr_labels=fr_labels,
        fr_actions=fr_actions,
        content=content,
    )


@torch.no_grad()
def token_errors(
    model: torch.nn.Module,
    actions: Any,
    oracle: Any,
    dataset: Any,
    outputs: Sequence[Sequence[int]],
    *,
    eos_id: int,
    pad_id: int,
    batch_size: int,
) -> dict[str, float]:
    """``tf_error``, ``fr_error`` and ``error_gap`` of ``model`` over an encoded split whose
    free-running ``outputs`` (EOS stripped, dataset order) are already decoded."""
    device = next(model.parameters()).device
    start = model.config.decoder_start_token_id
    start = pad_id if start is None else int(start)
    totals = {"tf_errors": 0.0, "tf_states": 0.0, "fr_errors": 0.0, "fr_states": 0.0}
    was_training = model.training
    model.eval()
    try:
        for begin in range(0, len(dataset), batch_size):
            rows = dataset[begin : begin + batch_size]
            input_ids = pad_batch(rows["input_ids"], pad_id)
            references, lengths = references_tensor(rows["labels"], eos_id, pad_id)
            decoder = torch.cat([torch.full((len(lengths), 1), start), references], dim=1)
            logits = model(
                input_ids=input_ids.to(device),
                attention_mask=(input_ids != pad_id).long().to(device),
                decoder_input_ids=decoder.to(device),
            ).logits
            judged = judge_states(
                oracle, actions, input_ids, references, lengths, logits,
                outputs[begin : begin + len(lengths)], eos_id=eos_id, pad_id=pad_id,
            )  # fmt: skip
            for key, value in judged.counts().items():
                totals[key] += value
    finally:
        if was_training:
            model.train()
    tf = totals["tf_errors"] / max(totals["tf_states"], 1.0)
    fr = totals["fr_errors"] / max(totals["fr_states"], 1.0)
    return {"tf_error": tf, "fr_error": fr, "error_gap": fr - tf}
