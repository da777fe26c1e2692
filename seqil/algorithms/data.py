"""The training collator: pads encoded trajectories (and their cost tables) into a batch.

See docs/design.md §4.1.
"""

from __future__ import annotations

from typing import Any

import torch

from seqil.mdp.batching import IGNORE_INDEX, pad_batch


class Collator:
    """Pads a list of encoded examples into a training batch.

    Recognised fields: ``input_ids`` / ``attention_mask`` (the source), ``labels`` (targets
    per position, IGNORE_INDEX where none), optional ``decoder_input_ids`` (a roll-in shifted
    right; when absent the model shifts ``labels``), and the optional soft-target table
    ``cost_ref_tokens`` [M], ``cost_ref`` [T, M], ``cost_other`` [T], ``cost_eos`` [T].
    """

    def __init__(self, pad_id: int) -> None:
        self.pad_id = pad_id

    def __call__(self, features: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        batch: dict[str, torch.Tensor] = {
            "input_ids": pad_batch([f["input_ids"] for f in features], self.pad_id),
        }
        batch["attention_mask"] = (batch["input_ids"] != self.pad_id).long()
        labels = [f["labels"] for f in features]
        width = max(len(x) for x in labels)
        batch["labels"] = pad_batch(labels, IGNORE_INDEX, width)
        if "decoder_input_ids" in features[0]:
            batch["decoder_input_ids"] = pad_batch(
                [f["decoder_input_ids"] for f in features], self.pad_id, width
            )
        if "cost_ref" in features[0]:
            refs = [f["cost_ref_tokens"] for f in features]
            m = max(1, max(len(r) for r in refs))
            batch["cost_ref_tokens"] = pad_batch(refs, -1, m)
            ref = torch.full((len(features), width, m), float("inf"))
            other = torch.full((len(features), width), float("inf"))
            eos = torch.full((len(features), width), float("inf"))
            for i, f in enumerate(features):
                table = torch.as_tensor(f["cost_ref"], dtype=torch.float).reshape(-1, len(refs[i]))
                t = table.shape[0]
                ref[i, :t, : table.shape[1]] = table
                other[i, :t] = torch.as_tensor(f["cost_other"], dtype=torch.float)
                eos[i, :t] = torch.as_tensor(f["cost_eos"], dtype=torch.float)
            batch["cost_ref"], batch["cost_other"], batch["cost_eos"] = ref, other, eos
        return batch
