"""The training collator: pads encoded trajectories (and their cost tables) into a batch.

See docs/design.md §4.1.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from seqil.errors import SeqilError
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


TASK_BATCHINGS = ("per_task", "mixed")
"""How a task family's training batches are drawn: every batch from one task, or mixed."""


def task_schedule(
    tasks: Sequence[int],
    probabilities: Sequence[float],
    *,
    batches: int,
    batch_size: int,
    per_task: bool,
    seed: int,
) -> list[int]:
    """Row indices in training order for ``batches`` batches of ``batch_size`` rows over a
    task family's rows (``tasks[r]`` is row r's task index).

    ``per_task``: each batch's task is drawn with ``probabilities``, then its rows from that
    task; otherwise each row's task is drawn, so a batch mixes tasks. Within a task the rows
    are drawn without replacement, reshuffled after each pass over them, so every row is
    used before any is used twice. Seeded: the same arguments give the same order.
    """
    import numpy as np

    if batches < 0 or batch_size < 1:
        raise SeqilError(f"need batches >= 0 and batch_size >= 1, got {batches}, {batch_size}")
    tasks = np.asarray(tasks, dtype=np.int64)
    probabilities = np.asarray(probabilities, dtype=float)
    if tasks.size and (tasks.min() < 0 or tasks.max() >= len(probabilities)):
        raise SeqilError(f"task indices outside 0..{len(probabilities) - 1}")
    rows = [np.flatnonzero(tasks == i) for i in range(len(probabilities))]
    empty = [i for i, r in enumerate(rows) if not len(r) and probabilities[i] > 0]
    if empty:
        raise SeqilError(f"task(s) {empty} have probability > 0 but no rows")
    rng = np.random.default_rng(seed)
    pools = [rng.permutation(r) for r in rows]
    used = [0] * len(rows)

    def take(task: int, n: int) -> list[int]:
        out: list[int] = []
        while len(out) < n:
            if used[task] == len(pools[task]):
                pools[task], used[task] = rng.permutation(rows[task]), 0
            step = min(n - len(out), len(pools[task]) - used[task])
            out.extend(pools[task][used[task] : used[task] + step].tolist())
            used[task] += step
        return out

    order: list[int] = []
    if per_task:
        for task in rng.choice(len(rows), size=batches, p=probabilities):
            order.extend(take(int(task), batch_size))
    else:
        for task in rng.choice(len(rows), size=batches * batch_size, p=probabilities):
            order.extend(take(int(task), 1))
    return order
