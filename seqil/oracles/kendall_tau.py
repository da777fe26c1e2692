"""Kendall-τ oracle over a bag of tokens (word descrambling, docs/design.md §3.5).

The output should be a permutation of the reference's multiset, but brute-force tests and
learners' own roll-ins produce arbitrary sequences, so the loss is defined for any ŷ:

1. Match hypothesis tokens to reference positions per token type: the k-th occurrence of a
   token in ŷ is matched to the k-th occurrence of that token in y* (if it exists). Same-type
   pairs therefore keep their order and are never discordant.
2. ℓ(ŷ, y*) = #discordant matched pairs + w · (#unmatched hypothesis tokens
   + #unmatched reference positions), with w = max(m, 1), m = |y*|.

For a permutation of the reference the penalty vanishes and ℓ is the number of discordant
pairs, i.e. m(m−1)/2 · (1 − τ)/2 for Kendall's τ. The weight w = m (the brief's choice) makes
emitting every remaining token strictly optimal: matching a remaining position r costs at most
the number of already matched positions after it, ≤ m − 1 < w. The only deviation from a pure
"w = m" is the empty reference, where w = m = 0 would give every hypothesis loss 0; w = 1
keeps "stop at once" the unique optimum there.

Oracle. Let R be the unmatched reference positions after the prefix, D the prefix's discordant
pairs, U its unmatched tokens and after(r) = #{matched j > r}. Every optimal completion emits
R in reference order (zero discordance among themselves; each r then adds exactly after(r)), so

    V*(s) = D + w·U + Σ_{r ∈ R} after(r),
    Q*(s, a) = V*(s) + #{r ∈ R : r < r_a}   a has a remaining occurrence, first one at r_a,
    Q*(s, a) = V*(s) + w                   a used up or not in the reference,
    Q*(s, EOS) = D + w·(U + |R|),

so the unique optimal action is the remaining token with the earliest reference position, and
EOS once R is empty. Exact match, 1[ŷ ≠ y*], has the same optimal action while the prefix is
correct but gives no signal once it is wrong, so it is only reported (a metric), not an oracle.
"""

from __future__ import annotations

import torch

from seqil.oracles.base import ExpertCursor, LabelBatch, Oracle, StateCosts, group_min


def kendall_matching(hypothesis: list[int], reference: list[int]) -> tuple[list[int | None], int]:
    """Match the k-th occurrence of each token in ``hypothesis`` to its k-th in ``reference``.

    Returns:
        (the matched reference position of each hypothesis token or None, #matched).
    """
    positions: dict[int, list[int]] = {}
    for k, token in enumerate(reference):
        positions.setdefault(token, []).append(k)
    seen: dict[int, int] = {}
    matched: list[int | None] = []
    for token in hypothesis:
        rank = seen.get(token, 0)
        seen[token] = rank + 1
        slots = positions.get(token, [])
        matched.append(slots[rank] if rank < len(slots) else None)
    return matched, sum(position is not None for position in matched)


class KendallTauOracle(Oracle):
    """Exact oracle for the bag-matching Kendall-τ loss defined in the module docstring."""

    name = "kendall_tau"
    exact = True

    def expert_cursor(
        self,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> ExpertCursor:
        return KendallTauCursor(self.eos_id, references, reference_lengths)

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        matched, count = kendall_matching(hypothesis, reference)
        order = [position for position in matched if position is not None]
        discordant = sum(
            order[i] > order[j] for i in range(len(order)) for j in range(i + 1, len(order))
        )
        weight = max(len(reference), 1)
        unmatched = (len(hypothesis) - count) + (len(reference) - count)
        return float(discordant + weight * unmatched)

    def _python_states(self, prefix: list[int], reference: list[int]) -> list[StateCosts]:
        m = len(reference)
        weight = max(m, 1)
        matched = [False] * m
        discordant = 0
        unmatched_hyp = 0
        states = []
        for t in range(len(prefix) + 1):
            # after[k] = #matched j > k, one right-to-left pass.
            after = [0] * m
            running = 0
            for k in range(m - 1, -1, -1):
                after[k] = running
                running += matched[k]
            remaining = [k for k in range(m) if not matched[k]]
            base = discordant + weight * unmatched_hyp + sum(after[k] for k in remaining)
            ref: dict[int, float] = {}
            for rank, k in enumerate(remaining):  # rank = #{remaining r < k}
                ref.setdefault(reference[k], float(base + rank))
            for token in reference:
                ref.setdefault(token, float(base + weight))
            eos = float(discordant + weight * (unmatched_hyp + len(remaining)))
            states.append(StateCosts(ref, float(base + weight), eos, self.eos_id))
            if t < len(prefix):
                token = prefix[t]
                slot = next((k for k in remaining if reference[k] == token), None)
                if slot is None:
                    unmatched_hyp += 1
                else:
                    discordant += after[slot]
                    matched[slot] = True
        return states

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """No loop over steps: everything follows from the match times τ; ref_costs [B, T+1, M].

        With τ(k) the step that matches position k (:attr:`LabelBatch.match_time`, T if none):

        - D_t = Σ_{τ(k) < t} d_k, d_k = #{j > k : τ(j) < τ(k)} (discordances that matching k
          adds: matched positions after it that were matched earlier);
        - D_t + Σ_{r ∈ R} after(r) = Σ_{τ(k) < t} c_k, c_k = #{i < k : τ(i) > τ(k)}: the
          inversions of "matched positions in time order, then R in reference order", since a
          position still unmatched at t is emitted after every matched one;

        so V*(s_t) and the EOS cost are per-state sums of per-position constants.
        """
        width = batch.width
        m = batch.ref_lengths.unsqueeze(1)  # [B, 1]
        weight = m.clamp(min=1)
        t = batch.state_index.unsqueeze(0)  # [1, T+1]
        tau = batch.match_time  # [B, M]
        later = tau.unsqueeze(2) > tau.unsqueeze(1)  # [B, i, j]: τ(i) > τ(j)
        before = torch.ones(width, width, dtype=torch.bool, device=batch.device).triu(1)  # i < j
        inverted = later & before
        c = inverted.sum(1)  # c_j = #{i < j : τ(i) > τ(j)}
        d = inverted.transpose(1, 2).sum(1)  # d_k = #{j > k : τ(k) > τ(j)}
        n_matched = batch.per_state_sum(torch.ones_like(tau))  # [B, T+1]
        inversions = batch.per_state_sum(c)
        discordant = batch.per_state_sum(d)
        unmatched_hyp = t - n_matched
        base = inversions + weight * unmatched_hyp  # V*(s_t)
        # Per position: base + #{remaining r < k} if k remains, else base + w (used up). Only
        # a token's first remaining occurrence is reachable next, and it is the cheapest of
        # its positions, so the per-token minimum is Q*.
        remaining = (tau.unsqueeze(1) >= t.unsqueeze(-1)) & batch.ref_mask.unsqueeze(1)
        # Inclusive count #{remaining r ≤ k} (an int16 scan is ~3× faster than int32 here);
        # the costs themselves are int32, half the memory traffic of int64.
        scan = torch.int16 if width < 2**15 else torch.int32
        before_k = remaining.cumsum(-1, dtype=scan)
        base32 = base.to(torch.int32).unsqueeze(-1)
        per_position = torch.where(
            remaining, before_k + (base32 - 1), base32 + weight.unsqueeze(-1).to(torch.int32)
        )
        ref_costs = group_min(per_position, batch)
        eos = discordant + weight * (unmatched_hyp + m - n_matched)
        return ref_costs, base + weight, eos


class KendallTauCursor(ExpertCursor):
    """Incremental π* for Kendall-τ: the remaining reference token with the earliest position.

    Keeps, per row, how often each reference token has been emitted; position k is still
    remaining while its occurrence rank is at least that count. O(M) per step.
    """

    def __init__(self, eos_id: int, references: torch.Tensor, reference_lengths: torch.Tensor):
        width = references.shape[1]
        positions = torch.arange(width, device=references.device)
        self.eos_id = eos_id
        self.in_ref = positions[None, :] < reference_lengths[:, None]
        self.refs = torch.where(self.in_ref, references, -1)
        same = (self.refs[:, :, None] == self.refs[:, None, :]) & self.in_ref[:, :, None]
        earlier = torch.ones(width, width, dtype=torch.bool, device=references.device).tril(-1)
        self.rank = (same & earlier).sum(-1)  # occurrences of y*_k before position k
        self.emitted = torch.zeros_like(self.rank)  # emitted[b, k]: count of y*_k so far

    def advance(self, tokens: torch.Tensor, active: torch.Tensor | None = None) -> None:
        hit = self.refs == tokens[:, None]
        if active is not None:
            hit &= active[:, None]
        self.emitted += hit.long()

    def actions(self) -> torch.Tensor:
        remaining = self.in_ref & (self.rank >= self.emitted)
        first = remaining.to(torch.uint8).argmax(1)
        choice = self.refs.gather(1, first[:, None]).squeeze(1)
        return torch.where(remaining.any(1), choice, torch.full_like(choice, self.eos_id))
