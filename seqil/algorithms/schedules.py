"""Mixing schedules β_i (DAgger) and ε_i (scheduled sampling), docs/design.md §4.5.

β_i is the expert's share in round i (or ε_i the probability of feeding the gold token at
training step i). All schedules start at ``start`` for i = 0:

- ``constant``: β_i = start;
- ``linear``: β_i = max(end, start − i · (start − end) / horizon);
- ``exponential``: β_i = start · p^i (Ross et al. 2011 use p^i with start = 1);
- ``inverse_sigmoid``: β_i = k / (k + exp(i / k)) (Bengio et al. 2015), rescaled so that
  β_0 = start.
"""

from __future__ import annotations

import math

from seqil.errors import SeqilError

SCHEDULES = ("constant", "linear", "exponential", "inverse_sigmoid")


def schedule_value(
    kind: str,
    i: float,
    *,
    start: float = 1.0,
    end: float = 0.0,
    horizon: float = 1.0,
    p: float = 0.5,
    k: float = 1.0,
) -> float:
    """The schedule ``kind`` at step / round ``i`` (≥ 0), in [0, 1]."""
    if kind not in SCHEDULES:
        raise SeqilError(f"unknown schedule {kind!r}; expected one of {', '.join(SCHEDULES)}")
    if i < 0:
        raise SeqilError(f"schedule step must be >= 0, got {i}")
    if kind == "constant":
        value = start
    elif kind == "linear":
        if horizon <= 0:
            raise SeqilError(f"linear schedule needs horizon > 0, got {horizon}")
        value = max(end, start - i * (start - end) / horizon)
    elif kind == "exponential":
        if not 0.0 <= p <= 1.0:
            raise SeqilError(f"exponential schedule needs 0 <= p <= 1, got {p}")
        value = start * p**i
    else:
        if k < 1.0:
            raise SeqilError(f"inverse_sigmoid schedule needs k >= 1, got {k}")
        value = start * (k / (k + math.exp(i / k))) * ((k + 1.0) / k)
    return float(min(1.0, max(0.0, value)))
