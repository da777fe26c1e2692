"""The random allowed-action policy: the 0 of a study's normalised scores (docs/design.md §11.1)."""

from __future__ import annotations

import torch

from seqil.evaluation.policies import StepwisePolicy


class RandomPolicy(StepwisePolicy):
    """Uniform over the allowed actions at every step.

    The argmax of i.i.d. uniform scores under the task's mask is a uniform draw from the
    allowed set, so the evaluation's masked greedy decode of these scores is the random
    policy. ``next_scores`` draws only the current step's scores (the base class re-scores the
    whole prefix at every step, which a random policy need not do); ``logits`` gives the
    teacher-forced pass its scores.
    """

    def __init__(self, vocab_size: int, *, seed: int = 0, start_id: int = 0) -> None:
        self.vocab_size = int(vocab_size)
        self.start_id = int(start_id)
        self.generator = torch.Generator().manual_seed(int(seed))

    def logits(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, decoder_input_ids: torch.Tensor
    ) -> torch.Tensor:
        batch, steps = decoder_input_ids.shape
        return torch.rand((batch, steps, self.vocab_size), generator=self.generator)

    def next_scores(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, tokens: torch.Tensor
    ) -> torch.Tensor:
        # Only the current step's draws: the base class would score the whole prefix.
        return torch.rand((input_ids.shape[0], self.vocab_size), generator=self.generator)
