"""MAML (Finn, Abbeel and Levine 2017; one-shot imitation, Finn et al. 2017): the outer
gradient through the inner loop (docs/design.md §4.15).

For each task of the meta-batch: adapt θ' = θ − α Σ_j ∇ L_support(θ'_j) keeping the graph,
take the query loss L_query(θ') and its gradient with respect to θ — second order: it
differentiates through every inner step's gradient (Hessian–vector products), which is what
separates MAML from first-order MAML. The mean over tasks is the meta-gradient; Adam
(``learning_rate``) steps θ (``meta.gradient_outer_step``).

Memory: the graph of all ``inner_steps`` forward and backward passes of every task is held
until its query gradient is taken (one task at a time here), about (2·inner_steps + 1) ×
one training step's activations: fine for the tiny default T5, heavy for a large model —
use ``fomaml`` or ``reptile`` there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from seqil.algorithms.multitask.meta import (
    Episodes,
    MetaConfig,
    gradient_outer_step,
    train_meta,
)
from seqil.algorithms.setup import Prepared


@dataclass
class MAMLConfig(MetaConfig):
    """MAML: second-order meta-gradient through the inner SGD steps."""

    algo: str = field(default="maml", metadata={"help": "the learner"})


def outer_step(prepared: Prepared, config: MetaConfig, episodes: Episodes, step: int) -> float:
    return gradient_outer_step(prepared, config, episodes, step, second_order=True)


def train(config: MAMLConfig) -> dict[str, Any]:
    """Meta-train θ with MAML over the family; return the dev metrics of θ itself."""
    # One pass per inner step, then the query pass (its backward runs through them all).
    return train_meta(config, outer_step, passes_per_task=config.inner_steps + 1)
