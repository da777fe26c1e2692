"""Multi-process training (``accelerate launch`` / ``torchrun``, DDP): the few collective
steps the learners need beyond what the Trainer does.

Under DDP every rank rolls in on its own contiguous shard of a round's inputs
(:func:`shard`), the labelled trajectories are gathered in rank order (:func:`gather_rows`),
so every rank holds the same aggregate, in dataset order; rank 0 alone writes round data,
models and run folders, the others wait at a barrier. Without a process group every
function is the single-process identity.
"""

from __future__ import annotations

from typing import Any


def _dist() -> Any:
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def world() -> tuple[int, int]:
    """(rank, number of processes); (0, 1) without a process group."""
    dist = _dist()
    return (dist.get_rank(), dist.get_world_size()) if dist else (0, 1)


def is_main() -> bool:
    return world()[0] == 0


def barrier() -> None:
    dist = _dist()
    if dist is not None:
        dist.barrier()


def shard(dataset: Any) -> Any:
    """This rank's contiguous share of a ``datasets.Dataset`` (all of it in one process)."""
    rank, size = world()
    if size == 1:
        return dataset
    return dataset.shard(num_shards=size, index=rank, contiguous=True)


def gather_rows(columns: dict[str, list[Any]]) -> dict[str, list[Any]]:
    """Every rank's columns concatenated in rank order (contiguous shards: dataset order)."""
    dist = _dist()
    if dist is None or dist.get_world_size() == 1:
        return columns
    parts: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(parts, columns)
    return {key: [row for part in parts for row in part[key]] for key in columns}
