"""An output layer that scores only a fixed set of candidate actions per row.

With a constrained action set (NER's tags, descrambling's bag) the projection onto the whole
vocabulary dominates a tiny model's step: at d_model 128 and 8,000 words it is most of a
decoder layer's multiply-adds, per position, for a softmax of which 7 entries matter. Both
the roll-ins (one decoder step at a time) and teacher-forced training (every position at
once) swap the model's ``lm_head`` for a :class:`CandidateHead` for the length of a call.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


class CandidateHead(torch.nn.Module):
    """``lm_head`` restricted to each row's candidates: [B, S, d] -> [B, S, K] logits, equal
    to ``head(hidden).gather(-1, candidates)`` (tested) at K / V of the cost.

    The head's parameters stay the head's (tied embeddings stay tied, gradients reach them);
    this module owns none.
    """

    def __init__(self, head: torch.nn.Linear, candidates: torch.Tensor) -> None:
        super().__init__()
        # Not a submodule: the model's parameter set (optimiser, DDP) must not change.
        object.__setattr__(self, "head", head)
        self.candidates = candidates  # [B, K]

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        # embedding, not indexing: indexing's backward (index_put_ with accumulation) gave
        # bitwise-different weights from run to run on two threads; embedding's does not.
        weight = torch.nn.functional.embedding(self.candidates, self.head.weight)  # [B, K, d]
        logits = torch.einsum("bsd,bkd->bsk", hidden, weight.to(hidden.dtype))
        if self.head.bias is not None:
            logits = logits + self.head.bias[self.candidates][:, None, :]
        return logits


def supports_candidate_head(model: torch.nn.Module) -> bool:
    """Whether ``model``'s logits are its ``lm_head``'s output unchanged (T5, the aligned T5):
    BART adds ``final_logits_bias`` after it, so its head cannot be swapped."""
    head = getattr(model, "lm_head", None)
    return isinstance(head, torch.nn.Linear) and not hasattr(model, "final_logits_bias")


@contextmanager
def candidate_head(model: torch.nn.Module, candidates: torch.Tensor) -> Iterator[None]:
    """Within the block, ``model(...)``'s logits are [B, S, K]: scores of ``candidates``
    [B, K] only. The model must pass ``supports_candidate_head``."""
    head = model.lm_head
    model.lm_head = CandidateHead(head, candidates)
    try:
        yield
    finally:
        model.lm_head = head
