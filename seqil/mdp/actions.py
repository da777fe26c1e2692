"""The task's action constraint bound to a policy: allowed actions per state, on its device.

Everything that decodes — roll-ins, the learners' losses, the evaluation — asks the same
object, :class:`TaskActions`, which actions a state allows. The task's masks are tensor
arithmetic on whatever device the source ids are on, so masks are built where the model
runs: no per-step copy to the host.

Two forms of "the allowed actions of every state of a batch":

- ``state_masks`` / ``StateActions.mask``: [B, T, V] bool, for any task;
- ``StateActions`` with candidates: [B, W] ids and [B, T, W] bool, for tasks with a small
  fixed set per source (NER's tags, a descrambling bag): no V-sized tensor at all.

See docs/design.md §2.2.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

ActionMaskFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(source ids [B, S], prefix [B, t]) -> allowed actions [B, V] (bool)."""


@runtime_checkable
class CandidateActions(Protocol):
    """An action mask that also knows, per source, a small fixed set of candidate actions
    (:class:`TaskActions`): the decoder then scores only those."""

    def __call__(self, source: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor: ...

    def candidates(self, source: torch.Tensor) -> torch.Tensor | None: ...

    def candidate_mask(
        self, source: torch.Tensor, prefix: torch.Tensor, candidates: torch.Tensor
    ) -> torch.Tensor: ...


class TaskActions:
    """A task's action constraint for a policy: called as ``(source, prefix) -> [B, V]``
    bool on the source's device (V is the model's output size, which may exceed the
    tokenizer's: the extra columns are False), plus the candidate form the decoder prefers —
    ``candidates(source)`` -> ``[B, W]`` or ``None`` and ``candidate_mask(source, prefix,
    candidates)`` -> ``[B, W]``."""

    def __init__(self, task: Any, tokenizer: Any, vocab_size: int) -> None:
        self.task, self.tokenizer, self.vocab_size = task, tokenizer, int(vocab_size)
        self._mask_vocab = max(self.vocab_size, len(tokenizer))

    def __call__(self, source: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        prefix = prefix.to(source.device)
        allowed = self.task.action_mask(source, prefix, self.tokenizer, self._mask_vocab)
        return allowed[:, : self.vocab_size]

    def candidates(self, source: torch.Tensor) -> torch.Tensor | None:
        return self.task.action_candidates(source, self.tokenizer)

    def candidate_mask(
        self, source: torch.Tensor, prefix: torch.Tensor, candidates: torch.Tensor
    ) -> torch.Tensor:
        prefix = prefix.to(source.device)
        return self.task.candidate_mask(source, prefix, candidates, self.tokenizer)


def state_masks(
    actions: Any, input_ids: torch.Tensor, prefixes: torch.Tensor, steps: int, vocab: int
) -> torch.Tensor:
    """[B, steps, vocab] bool on ``input_ids``' device: the task's allowed actions at every
    state t = prefixes[:, :t].

    The one per-state mask of teacher-forced passes (evaluation, RL log-probabilities):
    from the task's fixed candidate set when it has one, else from its full mask.
    """
    prefixes = prefixes.to(input_ids.device)
    candidates = actions.candidates(input_ids) if isinstance(actions, CandidateActions) else None
    rows = []
    for t in range(steps):
        if candidates is not None:
            ok = actions.candidate_mask(input_ids, prefixes[:, :t], candidates)
            full = torch.zeros(input_ids.shape[0], vocab, dtype=torch.bool, device=ok.device)
            full.scatter_(1, candidates, ok)  # repeats are pad, never allowed
            rows.append(full)
        else:
            rows.append(actions(input_ids, prefixes[:, :t])[:, :vocab])
    return torch.stack(rows, dim=1)


def masked_argmax(
    actions: Any, input_ids: torch.Tensor, prefixes: torch.Tensor, logits: torch.Tensor
) -> torch.Tensor:
    """[B, T] the allowed action with the highest score at each state t = prefixes[:, :t],
    on ``logits``' device.

    With a fixed candidate set only the [B, W] candidate scores are compared (no [B, V]
    mask per state: a third of an evaluation's time otherwise); else via ``state_masks``.
    """
    batch, steps, vocab = logits.shape
    device = logits.device
    input_ids, prefixes = input_ids.to(device), prefixes.to(device)
    candidates = actions.candidates(input_ids) if isinstance(actions, CandidateActions) else None
    if candidates is None:
        allowed = state_masks(actions, input_ids, prefixes, steps, vocab)
        return logits.masked_fill(~allowed, float("-inf")).argmax(-1)
    out = torch.empty(batch, steps, dtype=torch.long, device=device)
    for t in range(steps):
        ok = actions.candidate_mask(input_ids, prefixes[:, :t], candidates)
        scores = logits[:, t].gather(1, candidates).masked_fill(~ok, float("-inf"))
        out[:, t] = candidates.gather(1, scores.argmax(-1, keepdim=True))[:, 0]
    return out


@dataclass(frozen=True)
class StateActions:
    """The allowed actions of every state of a training batch [B, T], in one of two forms.

    - candidates (the task has a small fixed set per source, ``Task.action_candidates``:
      NER's tags, a descrambling bag): ``ids`` [B, W], each id at most once per row (padding
      is never allowed), and ``ok`` [B, T, W] bool — no V-sized tensor at all;
    - dense (any other task): ``mask`` [B, T, V] bool.
    """

    mask: torch.Tensor | None = None
    ids: torch.Tensor | None = None
    ok: torch.Tensor | None = None

    def dense(self, vocab: int) -> torch.Tensor:
        """[B, T, vocab] bool."""
        if self.mask is not None:
            return self.mask[..., :vocab]
        assert self.ids is not None and self.ok is not None
        batch, steps, _ = self.ok.shape
        # A spare column takes ids past ``vocab`` (never the case for a task's candidates).
        out = torch.zeros(batch, steps, vocab + 1, dtype=torch.bool, device=self.ok.device)
        index = self.ids.clamp(max=vocab)[:, None, :].expand(batch, steps, -1)
        out.scatter_(2, index, self.ok)  # repeats (padding) are never allowed
        return out[..., :vocab]


def rollin_state_actions(
    actions: Any,
    input_ids: torch.Tensor,
    decoder_input_ids: torch.Tensor,
    steps: int,
    vocab: int,
) -> StateActions:
    """The task's allowed actions at every state of a training batch (``StateActions``), on
    ``input_ids``' device.

    A collected trajectory's decoder inputs are [start] + roll-in (``collect``, LOLS), so
    state t is the prefix ``decoder_input_ids[:, 1 : t + 1]``: the start token is dropped (it
    is EOS for BART, which a task's mask would read as a finished output). Padding in the
    prefix is ignored by the masks, so rows shorter than the batch are fine. The candidate
    form where the task has one (as ``masked_argmax``), else ``state_masks``.
    """
    prefixes = decoder_input_ids[:, 1:].to(input_ids.device)
    candidates = actions.candidates(input_ids) if isinstance(actions, CandidateActions) else None
    if candidates is None:
        return StateActions(mask=state_masks(actions, input_ids, prefixes, steps, vocab))
    ok = [actions.candidate_mask(input_ids, prefixes[:, :t], candidates) for t in range(steps)]
    return StateActions(ids=candidates, ok=torch.stack(ok, dim=1))
