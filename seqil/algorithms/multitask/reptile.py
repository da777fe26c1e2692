"""Reptile (Nichol, Achiam and Schulman 2018, Algorithm 2, batched): move θ towards each
task's adapted weights (docs/design.md §4.15).

For each task of the meta-batch, θ'_i = θ after ``inner_steps`` SGD steps on the task's
support demonstrations; then θ ← θ + ε · mean_i(θ'_i − θ), ε = ``meta_step_size``. No query
set and no outer optimizer: the update is the formula itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from seqil.algorithms.multitask.meta import (
    Episodes,
    MetaConfig,
    bc_loss,
    inner_adapt,
    named_params,
    reptile_update,
    support_batches,
    train_meta,
)
from seqil.algorithms.setup import Prepared
from seqil.errors import SeqilError


@dataclass
class ReptileConfig(MetaConfig):
    """Reptile: θ ← θ + ε (θ̃ − θ), averaged over the meta-batch."""

    algo: str = field(default="reptile", metadata={"help": "the learner"})
    meta_step_size: float = field(default=0.5, metadata={"help": "ε of θ ← θ + ε(θ̃ − θ)"})
    query_size: int = field(default=0, metadata={"help": "unused by Reptile (no query loss)"})

    def __post_init__(self) -> None:
        if not 0.0 < self.meta_step_size <= 1.0:
            raise SeqilError(f"meta_step_size must be in (0, 1], got {self.meta_step_size}")
        super().__post_init__()


def outer_step(prepared: Prepared, config: ReptileConfig, episodes: Episodes, step: int) -> float:
    model = prepared.model
    loss_fn = bc_loss(model)
    params = named_params(model)
    adapted, losses = [], []
    for i, task in enumerate(episodes.tasks()):
        support, _ = episodes.split(task)
        batches = support_batches(prepared, config, episodes, support, seed=step * 1000 + i)
        start = {n: p.detach().clone().requires_grad_(True) for n, p in params.items()}
        losses.append(float(loss_fn(start, batches[0]).detach()))
        adapted.append(inner_adapt(start, loss_fn, batches, config.inner_lr, second_order=False))
    reptile_update(model, adapted, config.meta_step_size)
    return sum(losses) / len(losses)


def train(config: ReptileConfig) -> dict[str, Any]:
    """Meta-train θ with Reptile over the family; return θ's dev metrics."""
    return train_meta(config, outer_step, passes_per_task=config.inner_steps)
