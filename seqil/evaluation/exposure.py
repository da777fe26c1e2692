"""Exposure-bias figures from per-state errors (docs/design.md §5.3), as pure functions.

Every function takes per-state errors of N examples as two arrays of equal shape [N, T]:
``errors`` (0-1 disagreement with the oracle, or a per-step divergence such as KL to a
teacher) and ``valid`` (whether example n has a state t). State t is the prefix of the first
t actions, so t = 0 is the empty prefix; a sequence of m actions (EOS included) has states
0..m − 1. Teacher-forced (TF) states are reference prefixes, free-running (FR) states the
policy's own.

Aggregation across examples of different lengths: a per-position figure at t averages over
the examples that have a state t.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from seqil.errors import SeqilError


def _check(errors: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    errors = np.asarray(errors, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    if errors.ndim != 2 or errors.shape != valid.shape:
        raise SeqilError(
            f"errors and valid must be [N, T] arrays of one shape, got {errors.shape} and "
            f"{valid.shape}"
        )
    if not np.isfinite(errors[valid]).all():
        raise SeqilError("errors must be finite at valid states")
    return np.where(valid, errors, 0.0), valid


def per_token_error(errors: np.ndarray, valid: np.ndarray) -> float | None:
    """Mean error over all valid states (every state weighs the same); None without any."""
    errors, valid = _check(errors, valid)
    states = int(valid.sum())
    return float(errors.sum() / states) if states else None


def position_curve(errors: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e(t) [T], counts [T]): the mean error at position t over the examples with a state
    t, and how many there are (e(t) is NaN where none is)."""
    errors, valid = _check(errors, valid)
    counts = valid.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        curve = errors.sum(axis=0) / counts
    return np.where(counts > 0, curve, np.nan), counts


def usable_length(*counts: np.ndarray, min_count: int = 1) -> int:
    """The longest L such that every curve has ``min_count`` examples at each t < L."""
    length = min(len(c) for c in counts) if counts else 0
    for t in range(length):
        if any(c[t] < min_count for c in counts):
            return t
    return length


@dataclass(frozen=True)
class QuadraticFit:
    """Least-squares fit C(l) ≈ a·l + b·l² of the cumulative error C(l) = Σ_{t<l} e(t),
    l = 1..L (no intercept: C(0) = 0). b > 0 means errors compound with length."""

    a: float
    b: float
    r2: float
    lengths: int

    def as_dict(self) -> dict[str, float | int]:
        return {"a": self.a, "b": self.b, "r2": self.r2, "lengths": self.lengths}


def cumulative_fit(curve: np.ndarray) -> QuadraticFit | None:
    """Fit C(l) = a·l + b·l² to the cumulative sums of a per-position curve (NaN-free).

    Needs at least two lengths; None otherwise.
    """
    curve = np.asarray(curve, dtype=float)
    if curve.ndim != 1 or np.isnan(curve).any():
        raise SeqilError("cumulative_fit needs a 1-D curve without NaN (cut it to usable_length)")
    if len(curve) < 2:
        return None
    lengths = np.arange(1, len(curve) + 1, dtype=float)
    cumulative = np.cumsum(curve)
    design = np.stack([lengths, lengths**2], axis=1)
    (a, b), *_ = np.linalg.lstsq(design, cumulative, rcond=None)
    residual = cumulative - design @ np.array([a, b])
    total = ((cumulative - cumulative.mean()) ** 2).sum()
    r2 = 1.0 - float((residual**2).sum() / total) if total > 0 else 1.0
    return QuadraticFit(a=float(a), b=float(b), r2=r2, lengths=len(curve))


def accumulated_error(
    tf_curve: np.ndarray, fr_curve: np.ndarray, lengths: Sequence[int]
) -> dict[int, dict[str, float | None]]:
    """AccErr_≤l and ExAccErr_≤l (Arora et al., Findings of ACL 2022, §3) at each l.

    ε_≤l = (1/l) Σ_{t<l} e_TF(t) is the mean per-step error on reference prefixes up to l,
    R_≤l = Σ_{t<l} e_FR(t) the error accumulated on the policy's own prefixes; then
    AccErr_≤l = R_≤l / ε_≤l and ExAccErr_≤l = (R_≤l − l·ε_≤l) / (l·ε_≤l) × 100 %: the share of
    the accumulated error beyond what per-step errors alone explain. Both are 0 when
    R_≤l = ε_≤l = 0 (nothing to accumulate) and None (undefined) when only ε_≤l is 0.
    Lengths beyond either curve (or hitting a NaN) are skipped.
    """
    tf_curve = np.asarray(tf_curve, dtype=float)
    fr_curve = np.asarray(fr_curve, dtype=float)
    out: dict[int, dict[str, float | None]] = {}
    for length in lengths:
        if length < 1 or length > min(len(tf_curve), len(fr_curve)):
            continue
        tf, fr = tf_curve[:length], fr_curve[:length]
        if np.isnan(tf).any() or np.isnan(fr).any():
            continue
        epsilon = float(tf.mean())
        regret = float(fr.sum())
        if epsilon > 0:
            acc: float | None = regret / epsilon
            ex: float | None = (regret - length * epsilon) / (length * epsilon) * 100.0
        elif regret == 0:
            acc, ex = 0.0, 0.0
        else:
            acc, ex = None, None
        out[int(length)] = {
            "epsilon": epsilon,
            "accumulated": regret,
            "acc_err": acc,
            "ex_acc_err": ex,
        }
    return out


def default_lengths(max_length: int) -> list[int]:
    """1, 2, 4, 8, … up to ``max_length``, plus ``max_length`` itself."""
    out, length = [], 1
    while length < max_length:
        out.append(length)
        length *= 2
    if max_length >= 1:
        out.append(max_length)
    return out


def recovery_rate(errors: np.ndarray, valid: np.ndarray) -> tuple[float | None, int]:
    """P(action optimal | an earlier error in the prefix) over free-running states, and the
    number of such states (0-1 errors: an error is ``errors > 0``). None when no state
    follows an error."""
    errors, valid = _check(errors, valid)
    wrong = (errors > 0) & valid
    earlier = np.cumsum(wrong, axis=1) - wrong  # errors strictly before t
    after = valid & (earlier > 0)
    states = int(after.sum())
    if not states:
        return None, 0
    return float((after & ~wrong).sum() / states), states


def first_errors(errors: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[N] the position of each example's first error, −1 for none."""
    errors, valid = _check(errors, valid)
    wrong = (errors > 0) & valid
    first = wrong.argmax(axis=1)
    return np.where(wrong.any(axis=1), first, -1)


def degeneration(
    outputs: Sequence[Sequence[int]],
    references: Sequence[Sequence[int]],
    sources: Sequence[Sequence[int]] | None = None,
) -> dict[str, float | None]:
    """Degenerate output statistics on token ids (EOS stripped).

    - ``repeat_rate``: share of output tokens equal to an earlier token of the same output,
      next to ``reference_repeat_rate``, the same share in the references;
    - ``consecutive_repeat_rate``: share of tokens equal to the one just before;
    - ``repeated_trigram_rate``: share of an output's trigrams that occurred earlier in it;
    - ``length_ratio``: Σ|output| / Σ|reference|;
    - ``out_of_bag_rate`` (with ``sources``, for descrambling): share of output tokens beyond
      the source's count of that token.
    """
    if len(outputs) != len(references):
        raise SeqilError(f"{len(outputs)} outputs but {len(references)} references")

    def repeats(rows: Sequence[Sequence[int]]) -> tuple[int, int, int, int, int]:
        repeated = consecutive = tri_repeated = tri_total = tokens = 0
        for row in rows:
            seen: set[int] = set()
            grams: set[tuple[int, ...]] = set()
            for i, token in enumerate(row):
                repeated += token in seen
                seen.add(token)
                consecutive += i > 0 and row[i - 1] == token
                if i >= 2:
                    gram = tuple(row[i - 2 : i + 1])
                    tri_repeated += gram in grams
                    grams.add(gram)
                    tri_total += 1
            tokens += len(row)
        return repeated, consecutive, tri_repeated, tri_total, tokens

    out_rep, out_cons, out_tri, out_tri_total, out_tokens = repeats(outputs)
    ref_rep, _, _, _, ref_tokens = repeats(references)
    stats: dict[str, float | None] = {
        "repeat_rate": _ratio(out_rep, out_tokens),
        "reference_repeat_rate": _ratio(ref_rep, ref_tokens),
        "consecutive_repeat_rate": _ratio(out_cons, out_tokens),
        "repeated_trigram_rate": _ratio(out_tri, out_tri_total),
        "length_ratio": _ratio(out_tokens, ref_tokens),
    }
    if sources is not None:
        beyond = 0
        for row, source in zip(outputs, sources, strict=True):
            budget: dict[int, int] = {}
            for token in source:
                budget[token] = budget.get(token, 0) + 1
            for token in row:
                if budget.get(token, 0) > 0:
                    budget[token] -= 1
                else:
                    beyond += 1
        stats["out_of_bag_rate"] = _ratio(beyond, out_tokens)
    return stats


def _ratio(numerator: float, denominator: float) -> float | None:
    return float(numerator / denominator) if denominator else None


def clean(value: float | None) -> float | None:
    """JSON-safe: NaN and ±inf become None."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return None
    return float(value)
