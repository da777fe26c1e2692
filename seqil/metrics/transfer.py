"""Continual-learning summaries of a results matrix (Lopez-Paz & Ranzato 2017, "Gradient
Episodic Memory for Continual Learning", §4; docs/design.md §4.17).

``results[i][j]`` is the test metric of task j (tasks in arrival order, 0-based) after the
learner has seen tasks 0 … i; ``baseline[j]`` the metric of task j before any training (the
untrained learner). With T tasks:

- average after i tasks: (1/(i+1)) Σ_{j ≤ i} R[i][j];
- backward transfer BWT = 1/(T−1) Σ_{j < T−1} (R[T−1][j] − R[j][j]) — how much learning
  later tasks changed the earlier ones (negative: forgetting);
- forward transfer FWT = 1/(T−1) Σ_{j ≥ 1} (R[j−1][j] − b_j) — what the tasks seen before
  task j gave it before its own demonstrations.

Entries the formulas do not read may be None or NaN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from seqil.errors import SeqilError

Matrix = Sequence[Sequence[float | None]]


def _entry(results: Matrix, i: int, j: int) -> float:
    value = results[i][j]
    if value is None or not math.isfinite(float(value)):
        raise SeqilError(f"results[{i}][{j}] is needed but missing")
    return float(value)


def _tasks(results: Matrix) -> int:
    tasks = len(results)
    if tasks < 1 or any(len(row) != tasks for row in results):
        raise SeqilError(f"results must be a square T × T matrix, got {len(results)} rows of "
                         f"lengths {[len(r) for r in results]}")  # fmt: skip
    return tasks


def average_after(results: Matrix, seen: int) -> float:
    """(1/seen) Σ_{j < seen} R[seen−1][j]: the mean metric over the tasks seen so far."""
    tasks = _tasks(results)
    if not 1 <= seen <= tasks:
        raise SeqilError(f"seen must be in [1, {tasks}], got {seen}")
    return sum(_entry(results, seen - 1, j) for j in range(seen)) / seen


def backward_transfer(results: Matrix) -> float:
    """BWT = 1/(T−1) Σ_{j < T−1} (R[T−1][j] − R[j][j]) (NaN for one task)."""
    tasks = _tasks(results)
    if tasks < 2:
        return float("nan")
    last = tasks - 1
    return sum(_entry(results, last, j) - _entry(results, j, j) for j in range(last)) / last


def forward_transfer(results: Matrix, baseline: Sequence[float]) -> float:
    """FWT = 1/(T−1) Σ_{j ≥ 1} (R[j−1][j] − b_j) (NaN for one task)."""
    tasks = _tasks(results)
    if len(baseline) != tasks:
        raise SeqilError(f"one baseline per task expected ({tasks}), got {len(baseline)}")
    if tasks < 2:
        return float("nan")
    gains = [_entry(results, j - 1, j) - float(baseline[j]) for j in range(1, tasks)]
    return sum(gains) / (tasks - 1)


__all__ = ["average_after", "backward_transfer", "forward_transfer"]
