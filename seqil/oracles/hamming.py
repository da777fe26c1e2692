"""Hamming-loss oracle for tagging (docs/design.md §3.4).

Loss of a hypothesis ŷ (length n) against y* (length m):

    ℓ(ŷ, y*) = #{t < min(n, m) : ŷ_t ≠ y*_t} + |n − m|

(0-indexed positions). With e_t errors in the prefix ŷ_<t, the position-t token no longer
interacts with the past, so for a ≠ EOS

    Q*(s_t, a) = e_t + [a ≠ y*_t]        if t < m  (then copy y*_>t),
    Q*(s_t, a) = e_t + (t + 1 − m)       if t ≥ m  (every extra token costs 1; stop next),
    Q*(s_t, EOS) = e_t + |t − m|,

so the optimal action is {y*_t} for t < m and {EOS} for t ≥ m whatever the prefix; this is
where DAgger and AggreVaTe coincide.
"""

from __future__ import annotations

import torch

from seqil.oracles.base import ExpertCursor, LabelBatch, Oracle, StateCosts


class HammingOracle(Oracle):
    """Exact oracle for the Hamming loss (tagging)."""

    name = "hamming"
    exact = True

    def expert_cursor(
        self,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> ExpertCursor:
        return HammingCursor(self.eos_id, references, reference_lengths)

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        errors = sum(h != r for h, r in zip(hypothesis, reference, strict=False))
        return float(errors + abs(len(hypothesis) - len(reference)))

    def _python_states(self, prefix: list[int], reference: list[int]) -> list[StateCosts]:
        m = len(reference)
        distinct = set(reference)
        states = []
        errors = 0
        for t in range(len(prefix) + 1):
            if t < m:
                ref = {token: float(errors + (token != reference[t])) for token in distinct}
                other = float(errors + 1)
            else:
                ref = {token: float(errors + t + 1 - m) for token in distinct}
                other = float(errors + t + 1 - m)
            states.append(StateCosts(ref, other, float(errors + abs(t - m)), self.eos_id))
            if t < len(prefix) and t < m:
                errors += prefix[t] != reference[t]
        return states

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Closed form over all states at once; ref_costs [B, T+1, M]."""
        size, steps, width = batch.batch_size, batch.steps, batch.width
        device = batch.device
        m = batch.ref_lengths.unsqueeze(1)  # [B, 1]
        t = batch.state_index.unsqueeze(0)  # [1, T+1]
        overlap = min(steps, width)
        mismatch = torch.zeros(size, steps + 1, dtype=torch.long, device=device)
        # Only positions s < m count; padding (-1 in refs, -2 in tokens) lies beyond them.
        in_ref = torch.arange(overlap, device=device) < m
        mismatch[:, 1 : overlap + 1] = (
            batch.tokens[:, :overlap] != batch.refs[:, :overlap]
        ) & in_ref
        errors = mismatch.cumsum(1)  # e_t: [B, T+1]

        before_end = t < m  # [B, T+1]
        overrun = errors + t + 1 - m  # any token once the reference is used up
        base = torch.where(before_end, errors, overrun).double()
        if width:
            gold = batch.refs.gather(1, batch.state_index.clamp(max=width - 1).expand(size, -1))
            # [a ≠ y*_t] matters only before the end; a bool adds as 0/1 in one pass.
            wrong = batch.refs.unsqueeze(1) != gold.unsqueeze(2)
            wrong &= before_end.unsqueeze(2)
            ref_costs = base.unsqueeze(2) + wrong
        else:
            ref_costs = base.new_zeros(size, steps + 1, 0)
        other = torch.where(before_end, errors + 1, overrun)
        eos = errors + (t - m).abs()
        return ref_costs, other, eos


class HammingCursor(ExpertCursor):
    """Incremental π* for Hamming loss: y*_t while t < m, then EOS, whatever the prefix."""

    def __init__(self, eos_id: int, references: torch.Tensor, reference_lengths: torch.Tensor):
        self.eos_id = eos_id
        self.refs = references
        self.reference_lengths = reference_lengths
        self.t = torch.zeros_like(reference_lengths)

    def advance(self, tokens: torch.Tensor, active: torch.Tensor | None = None) -> None:
        self.t = self.t + (1 if active is None else active.long())

    def actions(self) -> torch.Tensor:
        before_end = self.t < self.reference_lengths
        if self.refs.shape[1] == 0:
            return torch.full_like(self.t, self.eos_id)
        gold = self.refs.gather(1, self.t.clamp(max=self.refs.shape[1] - 1)[:, None]).squeeze(1)
        return torch.where(before_end, gold, torch.full_like(gold, self.eos_id))
