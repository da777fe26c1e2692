"""Joint multitask imitation: one policy for every task of a family (docs/design.md §4.15).

The family (``--family tasks/multitask/configs/<family>.yaml``, ``seqil.tasks.family``)
becomes one MDP: every source starts with its task's token, every row is scored by its own
task's action mask and oracle. The learner is behaviour cloning (``--learner bc``, the
default) or DAgger (``--learner dagger``, its rounds and β schedule as ``seqil train --algo
dagger`` has them), trained over the rows of every task:

- ``task_batching``: ``per_task`` draws each batch's task, then its rows from that task;
  ``mixed`` draws every row's task, so one batch mixes tasks (per-example routing);
- ``task_sampling``: task i is drawn with p_i ∝ w_i n_i (``proportional``: each row as often
  as in one shuffled pass) or ∝ (w_i n_i)^(1/T) (``temperature``, T =
  ``sampling_temperature``: towards uniform over tasks as T grows), w_i the family file's
  weights, n_i the task's training rows.

The step budget is the learner's (``max_steps``, or epochs over all tasks' rows). The run
folder is an ordinary run: ``seqil evaluate`` reports every task of it and a summary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from seqil.algorithms.data import TASK_BATCHINGS
from seqil.algorithms.imitation.bc import train as train_bc
from seqil.algorithms.imitation.dagger import DAggerConfig
from seqil.algorithms.imitation.dagger import train as train_dagger
from seqil.algorithms.multitask.common import set_family_task
from seqil.errors import SeqilError

LEARNERS = ("bc", "dagger")
SAMPLINGS = ("proportional", "temperature")


@dataclass
class JointConfig(DAggerConfig):
    """Joint multitask imitation: BC or DAgger over a task family (DAgger's options apply
    with ``--learner dagger``)."""

    algo: str = field(default="joint", metadata={"help": "the learner"})
    family: str | None = field(
        default=None,
        metadata={"help": "the family file (YAML: tasks with data, options and weights)"},
    )
    learner: str = field(
        default="bc", metadata={"help": f"the learner over the family: {', '.join(LEARNERS)}"}
    )
    task_batching: str = field(
        default="per_task",
        metadata={"help": "per_task: every batch from one task; mixed: tasks mixed in a batch"},
    )
    task_sampling: str = field(
        default="proportional",
        metadata={
            "help": "how often each task is drawn: proportional (p_i ∝ w_i n_i) or "
            "temperature (p_i ∝ (w_i n_i)^(1/T))"
        },
    )
    sampling_temperature: float = field(
        default=1.0, metadata={"help": "T of temperature sampling (1: proportional)"}
    )

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise SeqilError(f"learner must be one of {', '.join(LEARNERS)}, got {self.learner!r}")
        if self.task_batching not in TASK_BATCHINGS:
            raise SeqilError(
                f"task_batching must be one of {', '.join(TASK_BATCHINGS)}, got "
                f"{self.task_batching!r}"
            )
        if self.task_sampling not in SAMPLINGS:
            raise SeqilError(
                f"task_sampling must be one of {', '.join(SAMPLINGS)}, got {self.task_sampling!r}"
            )
        if not self.sampling_temperature > 0:
            raise SeqilError(f"sampling_temperature must be > 0, got {self.sampling_temperature}")
        set_family_task(self, "tasks/multitask/families/wikiann_descramble.yaml")
        super().__post_init__()


def train(config: JointConfig) -> dict[str, Any]:
    """Train one policy over the family with the chosen learner; return the dev metrics
    (per task and the summary)."""
    if config.learner == "dagger":
        return train_dagger(config)
    return train_bc(config)
