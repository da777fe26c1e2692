"""A task family's training order: per-task or mixed batches, drawn by task probability."""

from __future__ import annotations

from collections import Counter

import pytest

from seqil.algorithms.data import task_schedule
from seqil.errors import SeqilError

TASKS = [0] * 30 + [1] * 60 + [2] * 10


def test_per_task_batches_hold_one_task_each() -> None:
    order = task_schedule(TASKS, [0.3, 0.6, 0.1], batches=200, batch_size=8, per_task=True, seed=0)
    assert len(order) == 200 * 8
    batches = [order[i : i + 8] for i in range(0, len(order), 8)]
    assert all(len({TASKS[r] for r in batch}) == 1 for batch in batches)
    share = Counter(TASKS[batch[0]] for batch in batches)
    assert share[1] / 200 == pytest.approx(0.6, abs=0.08)
    assert share[2] / 200 == pytest.approx(0.1, abs=0.05)


def test_mixed_batches_mix_tasks_at_the_given_rates() -> None:
    order = task_schedule(TASKS, [0.5, 0.25, 0.25], batches=100, batch_size=16, per_task=False,
                          seed=1)  # fmt: skip
    batches = [order[i : i + 16] for i in range(0, len(order), 16)]
    assert sum(len({TASKS[r] for r in batch}) > 1 for batch in batches) > 90
    share = Counter(TASKS[r] for r in order)
    assert share[0] / len(order) == pytest.approx(0.5, abs=0.04)
    assert share[2] / len(order) == pytest.approx(0.25, abs=0.04)


def test_rows_are_drawn_without_replacement_within_a_pass() -> None:
    order = task_schedule(TASKS, [0.0, 0.0, 1.0], batches=3, batch_size=5, per_task=True, seed=2)
    first, second = order[:10], order[10:]
    assert sorted(first) == list(range(90, 100))  # all ten rows of task 2 once
    assert len(set(second)) == 5 and set(second) <= set(range(90, 100))


def test_the_same_seed_gives_the_same_order() -> None:
    args = dict(batches=20, batch_size=4, per_task=True)
    assert task_schedule(TASKS, [0.2, 0.5, 0.3], seed=3, **args) == task_schedule(
        TASKS, [0.2, 0.5, 0.3], seed=3, **args
    )
    assert task_schedule(TASKS, [0.2, 0.5, 0.3], seed=3, **args) != task_schedule(
        TASKS, [0.2, 0.5, 0.3], seed=4, **args
    )


def test_a_task_with_probability_but_no_rows_is_refused() -> None:
    with pytest.raises(SeqilError, match=r"task\(s\) \[3\] have probability > 0 but no rows"):
        task_schedule(TASKS, [0.25, 0.25, 0.25, 0.25], batches=1, batch_size=1, per_task=True,
                      seed=0)  # fmt: skip
