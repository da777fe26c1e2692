"""GEM's continual-learning summaries against hand-computed values."""

from __future__ import annotations

import math

import pytest

from seqil.errors import SeqilError
from seqil.metrics.transfer import average_after, backward_transfer, forward_transfer

# R[i][j]: task j after tasks 0 … i. Row 0 sees task 1 before its demonstrations (FWT).
R = [
    [0.5, 0.1, None],
    [0.4, 0.6, 0.2],
    [0.3, 0.5, 0.9],
]


def test_average_after_each_task():
    assert average_after(R, 1) == pytest.approx(0.5)
    assert average_after(R, 2) == pytest.approx((0.4 + 0.6) / 2)
    assert average_after(R, 3) == pytest.approx((0.3 + 0.5 + 0.9) / 3)


def test_backward_and_forward_transfer():
    # BWT: ((0.3 − 0.5) + (0.5 − 0.6)) / 2; FWT: ((0.1 − 0.0) + (0.2 − 0.05)) / 2.
    assert backward_transfer(R) == pytest.approx(-0.15)
    assert forward_transfer(R, [0.0, 0.0, 0.05]) == pytest.approx(0.125)


def test_one_task_has_no_transfer_and_missing_entries_are_named():
    assert math.isnan(backward_transfer([[0.7]])) and math.isnan(forward_transfer([[0.7]], [0]))
    with pytest.raises(SeqilError, match=r"results\[0\]\[1\]"):
        forward_transfer([[0.5, None], [0.4, 0.6]], [0, 0])
    with pytest.raises(SeqilError, match="square"):
        backward_transfer([[0.1, 0.2]])
