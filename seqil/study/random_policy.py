"""The random allowed-action policy: the 0 of a study's normalised scores (docs/design.md §11.1)."""

from __future__ import annotations

from typing import Any

import torch

from seqil.evaluation.policies import StepwisePolicy


class RandomPolicy(StepwisePolicy):
    """Uniform over the allowed actions at every step.

    The argmax of i.i.d. uniform scores under the task's mask is a uniform draw from the
    allowed set, so the evaluation's masked greedy decode of these scores is the random
    policy. ``greedy`` draws only the current step's scores (the base class re-scores the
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

    def greedy(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int,
    ) -> list[list[int]]:  # fmt: skip
        batch = input_ids.shape[0]
        tokens = torch.full((batch, 0), pad_id, dtype=torch.long)
        done = torch.zeros(batch, dtype=torch.bool)
        for _ in range(max_length):
            allowed = actions(input_ids, tokens)[:, : self.vocab_size]
            scores = torch.rand((batch, allowed.shape[1]), generator=self.generator)
            action = scores.masked_fill(~allowed, -1.0).argmax(-1)
            action = torch.where(done, torch.full_like(action, pad_id), action)
            tokens = torch.cat([tokens, action[:, None]], dim=1)
            done = done | (action == eos_id)
            if bool(done.all()):
                break
        outputs = []
        for row in tokens.tolist():
            out = []
            for token in row:
                if token in (eos_id, pad_id):
                    break
                out.append(token)
            outputs.append(out)
        return outputs
