"""Exact ROUGE-L and ROUGE-1 oracles on token ids (docs/design.md §3.7, §3.8).

Both use one reference, sentence level, no stemming: the metric is computed on token ids.
Empty sequences: score 1 when hypothesis and reference are both empty, 0 when only one is.
Loss = 1 − score.

ROUGE-L F_β (Lin 2004). With L = LCS(ŷ, y*), n = |ŷ|, m = |y*|, R = L/m, P = L/n,

    F_β = (1 + β²) P R / (R + β² P) = (1 + β²) L / (n + β² m)     (0 when L = 0).

β = 1 is the usual F1 (what ``rouge_score`` reports). Oracle: keep L_k = LCS(ŷ_<t, y*_≤k)
and p = t. Any common subsequence of ŷ_<t·c and y* splits at some k, so
LCS ≤ L_k + min(|c|, m − k); for fixed k the ratio grows with |c| up to m − k (L_k ≤ p <
p + β²m), hence the best completion is y*_>k for the best k and

    V*(s) = max_k F(k),   F(k) = (1 + β²)(L_k + m − k) / (p + m − k + β² m)   (docs/design.md §3.7).

The rule "next token y*_{k*+1}" alone does not give every token's Q*; it follows from the LCS
row after appending a: L'_k = max(L_k, max_{j ≤ k, y*_j = a} L_{j−1} + 1). Completing the
second branch with y*_>j dominates every k ≥ j, so

    Q*(s, a) = 1 − max(F_other, max_{j : y*_j = a} F(j − 1)),
    F_other = max_k (1 + β²)(L_k + m − k) / (p + 1 + m − k + β² m)   (a wasted token),
    Q*(s, EOS) = 1 − F(m).

So the optimal set is {y*_{k+1} : k ∈ argmax F, k < m} ∪ {EOS if F(m) is maximal}: the
rule of docs/design.md §3.7, with every tie included. F_other < max_k F(k) whenever m > 0,
so a token outside the reference is optimal only for an empty reference and a non-empty
prefix (all completions then score 0).

ROUGE-1 (clipped unigram overlap O = Σ_v min(count_ŷ(v), count_y*(v))):

- variant "f": F_β = (1 + β²) O / (n + β² m). From a prefix with overlap O_p and U = m − O_p
  reference unigrams still unmatched, emitting all of them is best (each raises the ratio), so
  V* = (1 + β²) m / (p + U + β² m). A still-unmatched reference token keeps V*; any other
  token ("wasted") gives (1 + β²) m / (p + 1 + U + β² m) < V*; EOS gives
  (1 + β²) O_p / (p + β² m), which equals V* iff U = 0. This is the rule of
  docs/design.md §3.8, exactly.
- variant "recall": R = O / m ignores length, so after ANY token the remaining unigrams can
  still be emitted: Q*(s, a) = 0 for every a ≠ EOS (m > 0), and EOS is optimal iff U = 0.
  Brute force confirms that every token (reference or not) is optimal here, not only the
  still-unmatched unigrams of the "f" rule (docs/design.md §3.8), so the recall variant
  gives learners no signal beyond "do not stop early"; ``other_is_optimal`` is True in every
  state with m > 0.
"""

from __future__ import annotations

import math
from collections import Counter

import torch

from seqil.errors import SeqilError
from seqil.oracles.base import LabelBatch, Oracle, StateCosts, group_min


def lcs_length(hypothesis: list[int], reference: list[int]) -> int:
    """Length of the longest common subsequence."""
    row = [0] * (len(reference) + 1)
    for token in hypothesis:
        row = lcs_row(row, token, reference)
    return row[-1]


def lcs_row(row: list[int], token: int, reference: list[int]) -> list[int]:
    """One LCS step: LCS(ŷ·token, y*_≤k) for k = 0..m from LCS(ŷ, y*_≤k)."""
    new = [0]
    for k, gold in enumerate(reference, start=1):
        new.append(max(new[k - 1], row[k], row[k - 1] + (token == gold)))
    return new


def _check_beta(beta: float) -> float:
    try:
        value = float(beta)
    except (TypeError, ValueError):
        raise SeqilError(f"beta must be a positive number, got {beta!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise SeqilError(f"beta must be a positive finite number, got {beta!r}")
    return value


class RougeLOracle(Oracle):
    """Exact oracle for 1 − ROUGE-L F_β on token ids (one reference)."""

    name = "rouge_l"
    exact = True

    def __init__(self, eos_id: int, beta: float = 1.0) -> None:
        super().__init__(eos_id)
        self.beta = _check_beta(beta)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(eos_id={self.eos_id}, beta={self.beta})"

    def _f(self, lcs: int, n: int, m: int) -> float:
        if m == 0:
            return 1.0 if n == 0 else 0.0
        b2 = self.beta**2
        return (1 + b2) * lcs / (n + b2 * m)

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        m = len(reference)
        return 1.0 - self._f(lcs_length(hypothesis, reference), len(hypothesis), m)

    def _python_states(self, prefix: list[int], reference: list[int]) -> list[StateCosts]:
        m = len(reference)
        b2 = self.beta**2
        row = [0] * (m + 1)
        states = []
        for t in range(len(prefix) + 1):
            if m == 0:
                states.append(StateCosts({}, 1.0, 0.0 if t == 0 else 1.0, self.eos_id))
            else:
                reach = [(1 + b2) * (row[k] + m - k) / (t + m - k + b2 * m) for k in range(m + 1)]
                wasted = max(
                    (1 + b2) * (row[k] + m - k) / (t + 1 + m - k + b2 * m) for k in range(m + 1)
                )
                value: dict[int, float] = {}
                for j, token in enumerate(reference):  # token y*_{j+1} continues from k = j
                    value[token] = max(value.get(token, wasted), reach[j])
                ref = {token: 1.0 - v for token, v in value.items()}
                states.append(StateCosts(ref, 1.0 - wasted, 1.0 - reach[m], self.eos_id))
            if t < len(prefix):
                row = lcs_row(row, prefix[t], reference)
        return states

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """LCS rows vectorised over B and k (cummax), one step per token; ref_costs [B, T+1, M]."""
        size, steps, width = batch.batch_size, batch.steps, batch.width
        device = batch.device
        hits = batch.hits.to(torch.int32)
        row = torch.zeros(size, width + 1, dtype=torch.int32, device=device)
        # L'_0 = 0 always, so column 0 of the scratch row never needs writing.
        scratch = torch.zeros_like(row)
        tail = scratch[:, 1:]
        rows = [row]
        for step_hits in hits.unbind(1):  # views made once: the loop is overhead-bound
            torch.maximum(row[:, 1:], row[:, :-1] + step_hits, out=tail)
            # L'_k = max(L'_{k-1}, L_k, L_{k-1} + hit_k) is a running maximum over k.
            row = torch.cummax(scratch, dim=1).values
            rows.append(row)
        table = torch.stack(rows, 1)  # L_k for every state: [B, T+1, M+1]

        b2 = self.beta**2
        m = batch.ref_lengths.view(size, 1, 1)
        k = torch.arange(width + 1, device=device)
        t = batch.state_index.view(1, -1, 1)
        rest = (m - k).double()  # m − k (negative past a short reference): [B, 1, M+1]
        # An empty reference leaves only column 0 with numerator 0; + 1 keeps 0/0 away.
        # (m is made float64 first: float × int64 tensor would give float32.)
        offset = rest + b2 * m.double() + (m == 0)
        numerator = (table + rest).mul_(1 + b2)  # (1 + β²)(L_k + m − k)
        reach = numerator / (t + offset)  # F(k) in state t
        wasted = numerator.div_(t + 1 + offset)  # after one wasted token
        if not bool(batch.ref_mask.all()):
            beyond = rest < 0
            reach.masked_fill_(beyond, -math.inf)
            wasted.masked_fill_(beyond, -math.inf)
        wasted = wasted.amax(-1)  # [B, T+1]
        # Token y*_{j+1} continues from k = j; it can also be wasted.
        # (clamp: F ≤ 1 up to rounding, and group_min needs costs ≥ 0)
        per_position = torch.maximum(reach[..., :width], wasted.unsqueeze(-1))
        per_position = per_position.clamp_(max=1.0).neg_().add_(1.0)
        ref_costs = group_min(per_position, batch)
        eos = 1.0 - reach.gather(2, m.expand(-1, steps + 1, 1)).squeeze(-1)
        # Empty reference: only the empty hypothesis scores (1); the formula gave 0 elsewhere.
        empty_and_start = (batch.ref_lengths.view(size, 1) == 0) & (t.view(1, -1) == 0)
        eos = eos.masked_fill(empty_and_start, 0.0)
        return ref_costs, 1.0 - wasted, eos


class Rouge1Oracle(Oracle):
    """Exact oracle for 1 − ROUGE-1 (clipped unigram overlap) on token ids.

    Args:
        eos_id: EOS token id.
        variant: "f" (F_β, default) or "recall" (degenerate: see the module docstring).
        beta: the F_β weight, variant "f" only.
    """

    name = "rouge_1"
    exact = True
    variants = ("f", "recall")

    def __init__(self, eos_id: int, variant: str = "f", beta: float = 1.0) -> None:
        super().__init__(eos_id)
        if variant not in self.variants:
            raise SeqilError(
                f"rouge_1 variant must be one of {', '.join(self.variants)}, got {variant!r}"
            )
        self.variant = variant
        self.beta = _check_beta(beta)
        if variant == "recall" and self.beta != 1.0:
            raise SeqilError("beta applies to the 'f' variant of rouge_1 only")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(eos_id={self.eos_id}, variant={self.variant!r}, "
            f"beta={self.beta})"
        )

    def _score(self, overlap: int, n: int, m: int) -> float:
        if m == 0:
            return 1.0 if n == 0 else 0.0
        if self.variant == "recall":
            return overlap / m
        b2 = self.beta**2
        return (1 + b2) * overlap / (n + b2 * m)

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        overlap = sum((Counter(hypothesis) & Counter(reference)).values())
        return 1.0 - self._score(overlap, len(hypothesis), len(reference))

    def _python_states(self, prefix: list[int], reference: list[int]) -> list[StateCosts]:
        m = len(reference)
        b2 = self.beta**2
        need = Counter(reference)
        seen: Counter[int] = Counter()
        overlap = 0
        states = []
        for t in range(len(prefix) + 1):
            eos = 1.0 - self._score(overlap, t, m)
            if m == 0:
                states.append(StateCosts({}, 1.0, eos, self.eos_id))
            elif self.variant == "recall":
                states.append(StateCosts(dict.fromkeys(need, 0.0), 0.0, eos, self.eos_id))
            else:
                missing = m - overlap
                best = 1.0 - (1 + b2) * m / (t + missing + b2 * m)
                wasted = 1.0 - (1 + b2) * m / (t + 1 + missing + b2 * m)
                ref = {
                    token: best if seen[token] < count else wasted for token, count in need.items()
                }
                states.append(StateCosts(ref, wasted, eos, self.eos_id))
            if t < len(prefix):
                token = prefix[t]
                overlap += seen[token] < need[token]
                seen[token] += 1
        return states

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Closed form from the match times τ; ref_costs [B, T+1, M].

        O_t = #{k : τ(k) < t}; token y*_k still has an unmatched occurrence in state t iff its
        LAST occurrence is unmatched, τ(last) ≥ t.
        """
        overlap = batch.per_state_sum(torch.ones_like(batch.match_time)).double()  # [B, T+1]
        m = batch.ref_lengths.double().unsqueeze(1)
        t = batch.state_index.double().unsqueeze(0)
        empty = m == 0
        if self.variant == "recall":
            eos = 1.0 - overlap / m.clamp(min=1)
            ref_costs = torch.zeros(
                batch.batch_size,
                batch.steps + 1,
                batch.width,
                dtype=torch.float64,
                device=batch.device,
            )
            other = empty.double().expand_as(overlap)  # 1 only when the reference is empty
        else:
            b2 = self.beta**2
            missing = m - overlap
            # m = 0 rows: numerators are 0; + empty keeps the denominators non-zero.
            best = 1.0 - (1 + b2) * m / (t + missing + b2 * m + empty)
            wasted = 1.0 - (1 + b2) * m / (t + 1 + missing + b2 * m)
            tau = batch.match_time
            if batch.has_repeats:  # occurrences match in order: the last one is matched last
                tau = tau.gather(1, batch.last_occurrence)
            remaining = tau.unsqueeze(1) >= batch.state_index.view(1, -1, 1)  # [B, T+1, M]
            ref_costs = torch.where(remaining, best.unsqueeze(-1), wasted.unsqueeze(-1))
            other = wasted
            eos = 1.0 - (1 + b2) * overlap / (t + b2 * m + empty)
        eos = torch.where(empty, (t > 0).double(), eos)
        # Token-level already (remaining is per token), so no group_min is needed.
        return ref_costs, other, eos


__all__ = ["Rouge1Oracle", "RougeLOracle", "lcs_length", "lcs_row"]
