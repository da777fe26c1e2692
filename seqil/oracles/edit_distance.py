"""Edit-distance oracle: optimal completion distillation (Sabour, Chan, Norouzi, ICLR 2019).

Loss: the Levenshtein distance between ŷ and y* (unit insertion, deletion, substitution).

Keep the row D_k = D(ŷ_<t, y*_≤k), k = 0..m. Any alignment of ŷ_<t·c with y* splits y* into
the part aligned with ŷ_<t (some y*_≤k) and the part aligned with c, so the best completion
costs m_t = min_k D_k, reached by appending y*_>k for any k ∈ argmin_k D_k (OCD §3). Appending
a token a gives the row D'_k = min(D'_{k−1} + 1, D_k + 1, D_{k−1} + [a ≠ y*_k]) with
D'_0 = D_0 + 1 > m_t, and by induction min_k D'_k = m_t exactly when a = y*_{k+1} for some
k < m in the argmin, else m_t + 1 (D'_k ≤ D_k + 1 always). Hence, exactly:

    Q*(s, a) = m_t       a ∈ {y*_{k+1} : k < m, D_k = m_t},
    Q*(s, a) = m_t + 1   any other token,
    Q*(s, EOS) = D_m.

EOS is optimal iff D_m = m_t; a token outside the reference never is.

See docs/design.md §3.6.
"""

from __future__ import annotations

import torch

from seqil.oracles.base import LabelBatch, Oracle, StateCosts, group_any


def levenshtein_row(row: list[int], token: int, reference: list[int]) -> list[int]:
    """One Levenshtein step: D(ŷ·token, y*_≤k) for k = 0..m from D(ŷ, y*_≤k)."""
    new = [row[0] + 1]
    for k, gold in enumerate(reference, start=1):
        new.append(min(new[k - 1] + 1, row[k] + 1, row[k - 1] + (token != gold)))
    return new


class EditDistanceOracle(Oracle):
    """Exact oracle for the Levenshtein distance (OCD)."""

    name = "edit_distance"
    exact = True

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        row = list(range(len(reference) + 1))
        for token in hypothesis:
            row = levenshtein_row(row, token, reference)
        return float(row[-1])

    def _python_states(self, prefix: list[int], reference: list[int]) -> list[StateCosts]:
        m = len(reference)
        row = list(range(m + 1))
        states = []
        for t in range(len(prefix) + 1):
            best = min(row)
            optimal = {reference[k] for k in range(m) if row[k] == best}
            ref = {token: float(best + (token not in optimal)) for token in reference}
            states.append(StateCosts(ref, float(best + 1), float(row[m]), self.eos_id))
            if t < len(prefix):
                row = levenshtein_row(row, prefix[t], reference)
        return states

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rows for all states, vectorised over B and k; ref_costs [B, T+1, M].

        Works on F_k = D_k − k − t (t = prefix length), for which the recurrence becomes
        F'_k = min(F'_{k−1}, F_k, F_{k−1} + [a ≠ y*_k] − 2) with F_0 = 0 in every state: the
        insertion chain D'_k = D'_{k−1} + 1 turns into a running minimum (cummin) and the
        unit costs of the other two moves fold into the constant shift, so a step is three
        [B, M+1] operations. int32 because int64 reductions are several times slower on CPU.
        """
        size, steps, width = batch.batch_size, batch.steps, batch.width
        device = batch.device
        minus_two = torch.tensor(-2, dtype=torch.int32, device=device)
        minus_one = torch.tensor(-1, dtype=torch.int32, device=device)
        shift = torch.where(batch.hits, minus_two, minus_one)  # [a ≠ y*_k] − 2: [B, T, M]
        row = torch.zeros(size, width + 1, dtype=torch.int32, device=device)  # F(ε) = 0
        scratch = torch.zeros_like(row)  # column 0 stays F_0 = 0
        tail = scratch[:, 1:]
        rows = [row]
        for step_shift in shift.unbind(1):  # views made once: the loop is overhead-bound
            torch.minimum(row[:, 1:], row[:, :-1] + step_shift, out=tail)
            row = torch.cummin(scratch, dim=1).values
            rows.append(row)
        offset = batch.state_index.to(torch.int32).view(-1, 1) + torch.arange(
            width + 1, dtype=torch.int32, device=device
        )
        table = torch.stack(rows, 1).add_(offset)  # D_k for every state: [B, T+1, M+1]
        # Columns past a short reference never go below D_m (their padding token matches
        # nothing, so dropping it from an alignment never costs more), so the plain minimum
        # over all columns is m_t.
        best = table.amin(-1)  # [B, T+1]
        # Position k (0-based) holds y*_{k+1}, optimal when D_k = m_t.
        optimal = group_any(table[:, :, :width] == best.unsqueeze(-1), batch)
        best_f = best.to(torch.float64).unsqueeze(-1)
        ref_costs = torch.where(optimal, best_f, best_f + 1)
        m = batch.ref_lengths.view(size, 1, 1).expand(size, steps + 1, 1)
        eos = table.gather(2, m).squeeze(-1)
        return ref_costs, best + 1, eos
