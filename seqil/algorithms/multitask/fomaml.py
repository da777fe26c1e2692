"""First-order MAML (Finn et al. 2017, §5.2; Nichol et al. 2018): the query loss's gradient
taken at the adapted weights and applied to θ (docs/design.md §4.15).

g = ∇_θ' L_query(θ') with θ' = θ − α Σ_j ∇ L_support(θ'_j) treated as a constant of θ — the
second-order terms dropped — so no graph is kept through the inner loop: the memory of one
training step. The mean of g over the meta-batch steps θ with Adam (``learning_rate``;
``meta.gradient_outer_step``).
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
class FOMAMLConfig(MetaConfig):
    """First-order MAML: the outer gradient at the adapted weights."""

    algo: str = field(default="fomaml", metadata={"help": "the learner"})


def outer_step(prepared: Prepared, config: MetaConfig, episodes: Episodes, step: int) -> float:
    return gradient_outer_step(prepared, config, episodes, step, second_order=False)


def train(config: FOMAMLConfig) -> dict[str, Any]:
    """Meta-train θ with first-order MAML over the family; return θ's dev metrics."""
    return train_meta(config, outer_step, passes_per_task=config.inner_steps + 1)
