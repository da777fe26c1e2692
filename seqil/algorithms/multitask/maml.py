"""MAML (Finn, Abbeel and Levine 2017; one-shot imitation, Finn et al. 2017): the outer
gradient through the inner loop (docs/design.md §3.3).

For each task of the meta-batch: adapt θ' = θ − α Σ_j ∇ L_support(θ'_j) keeping the graph,
take the query loss L_query(θ') and its gradient with respect to θ — second order: it
differentiates through every inner step's gradient (Hessian–vector products), which is what
separates MAML from first-order MAML. The mean over tasks is the meta-gradient; Adam
(``learning_rate``) steps θ.

Memory: the graph of all ``inner_steps`` forward and backward passes of every task is held
until its query gradient is taken (one task at a time here), about (2·inner_steps + 1) ×
one training step's activations: fine for the tiny default T5, heavy for a large model —
use ``fomaml`` or ``reptile`` there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from seqil.algorithms.multitask.meta import (
    Episodes,
    MetaConfig,
    bc_loss,
    inner_adapt,
    maml_gradient,
    named_params,
    second_order_context,
    support_batches,
    train_meta,
)
from seqil.algorithms.setup import Prepared


@dataclass
class MAMLConfig(MetaConfig):
    """MAML: second-order meta-gradient through the inner SGD steps."""

    algo: str = field(default="maml", metadata={"help": "the learner"})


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
        with second_order_context():
            adapted = inner_adapt(params, loss_fn, batches, config.inner_lr, second_order=True)
            query_loss = loss_fn(adapted, episodes.batch(query, next(model.parameters()).device))
            for name, grad in maml_gradient(params, adapted, query_loss).items():
                total[name] += grad / len(tasks)
        losses.append(float(query_loss))
    optimizer.zero_grad(set_to_none=True)
    for name, p in params.items():
        p.grad = total[name]
    optimizer.step()
    return sum(losses) / len(losses)


def _optimizer(model: torch.nn.Module, config: MetaConfig) -> torch.optim.Optimizer:
    """The outer Adam, built once per model and kept on it (its moments carry over)."""
    optimizer = getattr(model, "_seqil_meta_optimizer", None)
    if optimizer is None:
        optimizer = torch.optim.Adam(
            [p for p in model.parameters() if p.requires_grad],
            lr=config.learning_rate,
            betas=(config.adam_beta1, config.adam_beta2),
            eps=config.adam_epsilon,
        )
        model._seqil_meta_optimizer = optimizer
    return optimizer


def train(config: MAMLConfig) -> dict[str, Any]:
    """Meta-train θ with MAML over the family; return the dev metrics of θ itself."""
    # One pass per inner step, then the query pass (its backward runs through them all).
    return train_meta(config, outer_step, passes_per_task=config.inner_steps + 1)
