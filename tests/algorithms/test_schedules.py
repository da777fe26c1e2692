"""β / ε schedules against hand-computed values."""

from __future__ import annotations

import math

import pytest

from seqil.algorithms.schedules import schedule_value
from seqil.errors import SeqilError


def test_schedules_by_hand() -> None:
    assert schedule_value("constant", 7, start=0.3) == 0.3
    assert schedule_value("linear", 2, start=1.0, end=0.2, horizon=4) == pytest.approx(0.6)
    assert schedule_value("linear", 9, start=1.0, end=0.2, horizon=4) == pytest.approx(0.2)
    assert schedule_value("exponential", 3, p=0.5) == 0.125
    k = 2.0
    expected = (k / (k + math.exp(3 / k))) * (k + 1) / k
    assert schedule_value("inverse_sigmoid", 3, k=k) == pytest.approx(expected)
    assert schedule_value("inverse_sigmoid", 0, k=k) == pytest.approx(1.0)


def test_schedule_errors() -> None:
    with pytest.raises(SeqilError, match="unknown schedule"):
        schedule_value("cosine", 1)
    with pytest.raises(SeqilError, match="p <= 1"):
        schedule_value("exponential", 1, p=1.5)
