"""First-order MAML (Finn et al. 2017, §5.2; Nichol et al. 2018): the query loss's gradient
taken at the adapted weights and applied to θ (docs/design.md §3.3).

g = ∇_θ' L_query(θ') with θ' = θ − α Σ_j ∇ L_support(θ'_j) treated as a constant of θ — the
second-order terms dropped — so no graph is kept through the inner loop: the memory of one
training step. The mean of g over the meta-batch steps θ with Adam (``learning_rate``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from seqil.algorithms.multitask.maml import _optimizer
from seqil.algorithms.multitask.meta import (
    Episodes,
    MetaConfig,
    bc_loss,
    first_order_gradient,
    inner_adapt,
    named_params,
    support_batches,
    train_meta,
)
from seqil.algorithms.setup import Prepared


@dataclass
class FOMAMLConfig(MetaConfig):
    """First-order MAML: the outer gradient at the adapted weights."""

    algo: str = field(default="fomaml", metadata={"help": "the learner"})


def outer_step(prepared: Prepared, config: MetaConfig, episodes: Episodes, step: int) -> float:
    model = prepared.model
    optimizer = _optimizer(model, config)
    loss_fn = bc_loss(model)
    params = named_params(model)
    total = {name: torch.zeros_like(p) for name, p in params.items()}
    tasks = episodes.tasks()
    losses = []
    for i, task in enumerate(tasks):
        support, query = episodes.split(task)
        batches = support_batches(prepared, config, episodes, support, seed=step * 1000 + i)
        start = {n: p.detach().clone().requires_grad_(True) for n, p in params.items()}
        adapted = inner_adapt(start, loss_fn, batches, config.inner_lr, second_order=False)
        query_loss = loss_fn(adapted, episodes.batch(query, next(model.parameters()).device))
        for name, grad in first_order_gradient(adapted, query_loss).items():
            total[name] += grad / len(tasks)
        losses.append(float(query_loss))
    optimizer.zero_grad(set_to_none=True)
    for name, p in params.items():
        p.grad = total[name]
    optimizer.step()
    return sum(losses) / len(losses)


def train(config: FOMAMLConfig) -> dict[str, Any]:
    """Meta-train θ with first-order MAML over the family; return θ's dev metrics."""
    return train_meta(config, outer_step, passes_per_task=config.inner_steps + 1)
