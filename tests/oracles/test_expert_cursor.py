"""The incremental roll-in experts equal the batched labels' targets at every state."""

from __future__ import annotations

import pytest
import torch

from seqil.oracles import get_oracle
from seqil.oracles.base import LabelCursor

EOS = 1


@pytest.mark.parametrize("name", ["hamming", "kendall_tau", "edit_distance", "rouge_l"])
def test_cursor_matches_label_targets(name: str) -> None:
    oracle = get_oracle(name, eos_id=EOS)
    generator = torch.Generator().manual_seed(0)
    batch, width, steps = 16, 7, 9
    # A small vocabulary so that prefixes hit, miss and repeat reference tokens.
    references = torch.randint(2, 6, (batch, width), generator=generator)
    ref_lengths = torch.randint(0, width + 1, (batch,), generator=generator)
    prefixes = torch.randint(2, 7, (batch, steps), generator=generator)
    lengths = torch.randint(0, steps + 1, (batch,), generator=generator)
    expected = oracle.label(prefixes, lengths, references, ref_lengths).targets(ignore_index=-1)
    for cursor in (
        oracle.expert_cursor(references, ref_lengths),
        LabelCursor(oracle, references, ref_lengths),
    ):
        for t in range(steps + 1):
            live = t <= lengths
            want = torch.where(expected[:, t] < 0, EOS, expected[:, t])
            assert torch.equal(cursor.actions()[live], want[live]), (name, type(cursor), t)
            if t < steps:
                cursor.advance(prefixes[:, t], t < lengths)
