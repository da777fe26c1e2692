"""The exposure-bias figures as pure functions, against values computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from seqil.errors import SeqilError
from seqil.evaluation import exposure as ex

# Two examples: 3 states and 2 states.
ERRORS = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
VALID = np.array([[True, True, True], [True, True, False]])


def test_per_token_error_and_curve() -> None:
    assert ex.per_token_error(ERRORS, VALID) == pytest.approx(3 / 5)
    curve, counts = ex.position_curve(ERRORS, VALID)
    assert counts.tolist() == [2, 2, 1]
    assert curve.tolist() == [0.5, 0.5, 1.0]
    assert ex.per_token_error(np.zeros((1, 2)), np.zeros((1, 2), bool)) is None
    with pytest.raises(SeqilError, match="one shape"):
        ex.per_token_error(ERRORS, VALID[:, :2])


def test_usable_length() -> None:
    counts = np.array([5, 4, 2, 1])
    assert ex.usable_length(counts, min_count=2) == 3
    assert ex.usable_length(counts, np.array([5, 1, 5, 5]), min_count=2) == 1
    assert ex.usable_length(counts, min_count=1) == 4


def test_cumulative_fit_recovers_a_quadratic() -> None:
    # C(l) = 0.5 l + 0.25 l² exactly  =>  e(t) = C(t + 1) − C(t) = 0.75 + 0.5 t.
    curve = np.array(
        [0.5 * n + 0.25 * n * n - (0.5 * (n - 1) + 0.25 * (n - 1) ** 2) for n in range(1, 9)]
    )
    fit = ex.cumulative_fit(curve)
    assert fit is not None
    assert (
        fit.a == pytest.approx(0.5) and fit.b == pytest.approx(0.25) and fit.r2 == pytest.approx(1)
    )
    flat = ex.cumulative_fit(np.full(6, 0.2))  # constant error: linear, no compounding
    assert flat.a == pytest.approx(0.2) and flat.b == pytest.approx(0.0, abs=1e-12)
    assert ex.cumulative_fit(np.array([0.3])) is None
    with pytest.raises(SeqilError, match="NaN"):
        ex.cumulative_fit(np.array([0.1, np.nan]))


def test_accumulated_error_by_hand() -> None:
    tf = np.array([0.1, 0.1, 0.2, 0.2])
    fr = np.array([0.1, 0.3, 0.5, 0.7])
    out = ex.accumulated_error(tf, fr, [1, 2, 4, 9])
    assert sorted(out) == [1, 2, 4]  # 9 is beyond the curves
    # l = 2: ε = 0.1, R = 0.4, AccErr = 4, ExAccErr = (0.4 − 0.2) / 0.2 = 100 %.
    assert out[2]["epsilon"] == pytest.approx(0.1)
    assert out[2]["accumulated"] == pytest.approx(0.4)
    assert out[2]["acc_err"] == pytest.approx(4.0)
    assert out[2]["ex_acc_err"] == pytest.approx(100.0)
    # l = 4: ε = 0.15, R = 1.6, ExAccErr = (1.6 − 0.6) / 0.6.
    assert out[4]["ex_acc_err"] == pytest.approx((1.6 - 0.6) / 0.6 * 100)
    assert out[1]["ex_acc_err"] == pytest.approx(0.0)  # the first state is the same prefix
    zero = ex.accumulated_error(np.zeros(3), np.zeros(3), [3])[3]
    assert zero["acc_err"] == 0.0 and zero["ex_acc_err"] == 0.0
    undefined = ex.accumulated_error(np.zeros(3), np.array([0.0, 1.0, 1.0]), [3])[3]
    assert undefined["acc_err"] is None and undefined["ex_acc_err"] is None


def test_default_lengths() -> None:
    assert ex.default_lengths(10) == [1, 2, 4, 8, 10]
    assert ex.default_lengths(8) == [1, 2, 4, 8]
    assert ex.default_lengths(0) == []


def test_recovery_rate_and_first_errors() -> None:
    errors = np.array([[0, 1, 0, 1, 0], [0, 0, 0, 0, 0], [1, 1, 1, 0, 0]], dtype=float)
    valid = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0], [1, 1, 1, 1, 0]], dtype=bool)
    # After an error: row 0 states 2, 3, 4 (optimal: 2, 4); row 2 states 1, 2, 3 (optimal: 3).
    rate, states = ex.recovery_rate(errors, valid)
    assert states == 6 and rate == pytest.approx(3 / 6)
    assert ex.first_errors(errors, valid).tolist() == [1, -1, 0]
    assert ex.recovery_rate(np.zeros((2, 3)), np.ones((2, 3), bool)) == (None, 0)


def test_degeneration_by_hand() -> None:
    outputs = [[5, 5, 6, 5, 6, 5], [7]]
    references = [[5, 6, 7], [7, 8]]
    stats = ex.degeneration(outputs, references, sources=[[5, 6, 7], [7, 8]])
    assert stats["repeat_rate"] == pytest.approx(4 / 7)  # 5, 5·, 6, 5·, 6·, 5·, 7
    assert stats["reference_repeat_rate"] == pytest.approx(0.0)
    assert stats["consecutive_repeat_rate"] == pytest.approx(1 / 7)
    # Trigrams of row 0: 556, 565, 656, 565· → 1 of 4 repeated.
    assert stats["repeated_trigram_rate"] == pytest.approx(1 / 4)
    assert stats["length_ratio"] == pytest.approx(7 / 5)
    assert stats["out_of_bag_rate"] == pytest.approx(4 / 7)  # 5 once, 6 once allowed
    assert "out_of_bag_rate" not in ex.degeneration(outputs, references)


def test_decode_order() -> None:
    from seqil.evaluation.report import decode_order

    assert decode_order(["beam_10", "beam_5", "greedy", "beam_1"]) == [
        "greedy",
        "beam_5",
        "beam_10",
    ]
