"""Batching a split for the policy: padding, references, length-sorted batches.

Shared by the learners (roll-ins, collection) and the evaluation:
batches of similar target length decode only as many steps as their longest row needs.

See docs/design.md §4.1.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

IGNORE_INDEX = -100
"""The label of a position without a target (the Trainer's and torch's ignore index)."""


def pad_batch(rows: Sequence[Sequence[int]], value: int, width: int | None = None) -> torch.Tensor:
    """[B, max length] LongTensor of ``rows`` right-padded with ``value``."""
    width = max((len(r) for r in rows), default=0) if width is None else width
    out = torch.full((len(rows), width), value, dtype=torch.long)
    for i, row in enumerate(rows):
        out[i, : len(row)] = torch.as_tensor(list(row)[:width], dtype=torch.long)
    return out


def strip_reference(labels: Sequence[int], eos_id: int, pad_id: int) -> list[int]:
    """A target's content tokens: padding and the final EOS removed."""
    out = [int(i) for i in labels if i != pad_id and i != IGNORE_INDEX]
    return out[:-1] if out and out[-1] == eos_id else out


def length_batches(dataset: Any, batch_size: int) -> list[list[int]]:
    """Index batches of similar target length (longest first), covering ``dataset`` once.

    A batched decode runs until its longest row ends; grouping rows of similar length (for
    tagging and bag-constrained descrambling the output length is known exactly) removes the
    steps that would only decode padding. Ties keep dataset order, so this is deterministic.
    """
    lengths = [len(x) for x in dataset["labels"]]
    order = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


def restore_order(batches: Sequence[Sequence[int]], rows: Sequence[Any]) -> list[Any]:
    """``rows`` produced batch by batch over ``batches`` back in dataset order."""
    out: list[Any] = [None] * len(rows)
    flat = [i for batch in batches for i in batch]
    for position, index in enumerate(flat):
        out[index] = rows[position]
    return out


def references_tensor(
    labels: Sequence[Sequence[int]], eos_id: int, pad_id: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """([B, M] references padded with ``pad_id``, [B] lengths) from encoded ``labels``."""
    refs = [strip_reference(x, eos_id, pad_id) for x in labels]
    return pad_batch(refs, pad_id), torch.tensor([len(r) for r in refs])
