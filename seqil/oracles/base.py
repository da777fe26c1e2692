"""The oracle interface shared by every expert (docs/design.md §3.1, §3.2, §3.3).

An oracle answers, for an arbitrary prefix ŷ_<t (the state s_t, possibly a wrong one) and a
reference y* = (y*_1 … y*_m):

- ``cost_to_go``: Q*(s, a), the smallest final loss reachable after appending ``a``
  (``a == eos_id`` stops now, so Q*(s, EOS) = loss(ŷ_<t, y*));
- ``optimal_actions``: every token whose Q* equals min_a Q*(s, a).

Every loss used here is invariant under renaming tokens that do not occur in the reference
(such a token never matches anything), so Q*(s, ·) takes one value per distinct reference
token, one value ``other`` shared by every token that is neither EOS nor in the reference,
and one value for EOS. :class:`StateCosts` (one state, pure Python) and
:class:`OracleLabels` (all T + 1 states of a batch of roll-ins, torch) store exactly that.

Two paths compute the same numbers:

- the per-example path (``loss``, ``cost_to_go``, ``optimal_actions``, ``state_costs``,
  ``label_python``) is plain Python and serves as the readable reference implementation;
- ``label`` is the batched hot path used by the learners: vectorised over the batch and over
  reference positions, with at most a Python loop over time steps.
"""

from __future__ import annotations

import math
import operator
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import torch

from seqil.errors import SeqilError

#: Tolerance under which two costs count as a tie. Costs are computed in float64 from small
#: integers, so distinct values differ by far more than this while equal ones differ by
#: rounding only.
DEFAULT_ATOL = 1e-9
#: Costs are float64: a float32 tie test would need a tolerance (~1e-7) close to the gap
#: between genuinely different ROUGE / BLEU values of long sequences.
COST_DTYPE = torch.float64
#: Padding value of :attr:`OracleLabels.ref_tokens`.
REF_PAD = -1
# Prefix positions that belong to no valid state (padding, EOS and anything after it) are
# replaced by this before the dynamic programs run; it differs from REF_PAD so padding in
# the prefix never "matches" padding in the reference.
_PREFIX_PAD = -2


# --------------------------------------------------------------------------- per example


@dataclass(frozen=True)
class StateCosts:
    """Q*(s, ·) of one state, as computed by the per-example path.

    Attributes:
        ref: Q* of each distinct reference token (EOS is never a reference token).
        other: Q* of any token that is neither EOS nor in the reference.
        eos: Q* of EOS, i.e. the loss of stopping now.
        eos_id: the EOS token id.
    """

    ref: Mapping[int, float]
    other: float
    eos: float
    eos_id: int

    def cost(self, token: int) -> float:
        """Q*(s, token) for any token id."""
        if token == self.eos_id:
            return self.eos
        return self.ref.get(token, self.other)

    def min_cost(self) -> float:
        """min_a Q*(s, a) over a vocabulary that has at least one token outside the reference."""
        return min([self.other, self.eos, *self.ref.values()])

    def optimal_actions(self, atol: float = DEFAULT_ATOL) -> set[int]:
        """Reference tokens and EOS whose Q* is within ``atol`` of the minimum."""
        best = self.min_cost()
        actions = {token for token, cost in self.ref.items() if cost <= best + atol}
        if self.eos <= best + atol:
            actions.add(self.eos_id)
        return actions

    def other_is_optimal(self, atol: float = DEFAULT_ATOL) -> bool:
        """Whether every token outside reference ∪ {EOS} is optimal too (degenerate states)."""
        return self.other <= self.min_cost() + atol


# --------------------------------------------------------------------------- batched


@dataclass(frozen=True)
class OracleLabels:
    """Q* for the T + 1 states of every row of a batch of roll-ins, stored compactly.

    State t of row b is the prefix ``prefixes[b, :t]``, t = 0..T.

    Attributes:
        ref_tokens: LongTensor[B, M], the references with padding set to -1 (the span oracle
            lists every tag instead, see ``Oracle._cost_tokens``).
        ref_costs: FloatTensor[B, T+1, M], Q*(s_t, y*_k). It is a function of the token only,
            so repeated reference tokens hold equal values; padding positions hold +inf.
        other_cost: FloatTensor[B, T+1], Q* of any token neither EOS nor in the reference.
        eos_cost: FloatTensor[B, T+1], Q* of EOS (the loss of stopping at state t).
        valid: BoolTensor[B, T+1], t ≤ prefix_lengths[b] and no EOS in prefix[b, :t].
            Invalid states hold cost 0 (finite, so masked losses stay finite).
        eos_id: the EOS token id.
        stop_on_tie: whether :meth:`targets` picks EOS when stopping ties the best
            continuation. :meth:`Oracle.label` sets it to the oracle's ``exact``: for an exact
            oracle a tie means continuing cannot do better, so stopping is the shorter of
            equally good outputs; an approximate oracle's Q̃(s, a) only bounds Q* from above
            while Q̃(s, EOS) is exact, so on a tie continuing is at least as good.

    Costs are float64 (see :data:`COST_DTYPE`); convert for training as needed.
    """

    ref_tokens: torch.Tensor
    ref_costs: torch.Tensor
    other_cost: torch.Tensor
    eos_cost: torch.Tensor
    valid: torch.Tensor
    eos_id: int
    stop_on_tie: bool = True

    def __post_init__(self) -> None:
        if self.ref_tokens.dim() != 2 or self.ref_tokens.dtype != torch.long:
            raise SeqilError(
                f"ref_tokens must be a 2-D LongTensor [B, M], got {self.ref_tokens.dtype} "
                f"of shape {tuple(self.ref_tokens.shape)}"
            )
        batch, width = self.ref_tokens.shape
        if self.ref_costs.dim() != 3 or not self.ref_costs.is_floating_point():
            raise SeqilError(
                f"ref_costs must be a 3-D float tensor [B, T+1, M], got {self.ref_costs.dtype} "
                f"of shape {tuple(self.ref_costs.shape)}"
            )
        states = self.ref_costs.shape[1]
        if states < 1 or tuple(self.ref_costs.shape) != (batch, states, width):
            raise SeqilError(
                f"ref_costs has shape {tuple(self.ref_costs.shape)}, expected "
                f"[B={batch}, T+1>=1, M={width}]"
            )
        for field_name in ("other_cost", "eos_cost", "valid"):
            value = getattr(self, field_name)
            if tuple(value.shape) != (batch, states):
                raise SeqilError(
                    f"{field_name} has shape {tuple(value.shape)}, expected [{batch}, {states}]"
                )
        if not (self.other_cost.is_floating_point() and self.eos_cost.is_floating_point()):
            raise SeqilError("other_cost and eos_cost must be float tensors")
        if self.valid.dtype != torch.bool:
            raise SeqilError(f"valid must be a BoolTensor, got {self.valid.dtype}")
        _check_token_id(self.eos_id, "eos_id")
        if not isinstance(self.stop_on_tie, bool):
            raise SeqilError(f"stop_on_tie must be a bool, got {self.stop_on_tie!r}")

    @property
    def batch_size(self) -> int:
        return int(self.ref_tokens.shape[0])

    @property
    def num_states(self) -> int:
        """T + 1."""
        return int(self.ref_costs.shape[1])

    def min_cost(self) -> torch.Tensor:
        """min_a Q*(s_t, a): FloatTensor[B, T+1].

        Assumes the vocabulary has a token outside reference ∪ {EOS} (so ``other_cost`` is
        available); :meth:`optimal_mask` takes the minimum over the given vocabulary instead.
        """
        best = torch.minimum(self.other_cost, self.eos_cost)
        if self.ref_costs.shape[-1] > 0:
            best = torch.minimum(best, self.ref_costs.amin(-1))
        return best

    def dense(self, vocab_size: int, dtype: torch.dtype | None = None) -> torch.Tensor:
        """Q* over the whole vocabulary: FloatTensor[B, T+1, V].

        ``other_cost`` everywhere, reference costs scattered over their tokens, EOS column set
        to ``eos_cost``. Memory is B·(T+1)·V; prefer the compact fields for large vocabularies.
        """
        self._check_vocab(vocab_size)
        batch, states = self.other_cost.shape
        out = self.other_cost.unsqueeze(-1).expand(batch, states, vocab_size + 1).clone()
        # Padding goes to a spare column V that is dropped; repeated tokens carry equal
        # values, so the order in which scatter writes them does not matter.
        index = self.ref_tokens.masked_fill(self.ref_tokens < 0, vocab_size)
        index = index.unsqueeze(1).expand(batch, states, index.shape[-1])
        out.scatter_(2, index, self.ref_costs)
        out = out[..., :vocab_size]
        out[..., self.eos_id] = self.eos_cost
        return out if dtype is None else out.to(dtype)

    def optimal_mask(self, vocab_size: int, atol: float = DEFAULT_ATOL) -> torch.Tensor:
        """BoolTensor[B, T+1, V]: Q*(s_t, a) within ``atol`` of the minimum over this vocabulary.

        All False at invalid states.
        """
        costs = self.dense(vocab_size)
        best = costs.amin(-1, keepdim=True)
        return (costs <= best + atol) & self.valid.unsqueeze(-1)

    def targets(self, ignore_index: int = -100, atol: float = DEFAULT_ATOL) -> torch.Tensor:
        """A deterministic hard label per state: LongTensor[B, T+1].

        With ``stop_on_tie`` (exact oracles): EOS if EOS is optimal; else the optimal
        reference token with the earliest reference position. Without it (approximate
        oracles) the optimal reference token comes first and EOS second. Else
        ``ignore_index`` (only a token outside the reference is optimal), and ``ignore_index``
        at invalid states.

        Ties towards stopping matter for ROUGE-L: e.g. prefix [5, 2, 3] against y* = [1, 2, 3]
        scores F = 2/3 stopping now and 2/3 after appending all of y*, and a label that
        always continues on such ties biases DAgger's outputs to be long (issue 10).
        Hamming and Kendall-τ never tie EOS with a token (their optimum is unique).
        """
        best = self.min_cost()
        ref_optimal = self.ref_costs <= best.unsqueeze(-1) + atol
        if self.ref_tokens.shape[-1] > 0:
            first = ref_optimal.to(torch.uint8).argmax(-1, keepdim=True)  # first True
            batch, states = best.shape
            ref_choice = self.ref_tokens.unsqueeze(1).expand(batch, states, -1).gather(2, first)
            ref_choice = ref_choice.squeeze(-1)
        else:
            ref_choice = torch.full_like(best, ignore_index, dtype=torch.long)
        fallback = torch.where(
            self.eos_cost <= best + atol,
            torch.full_like(ref_choice, self.eos_id),
            torch.full_like(ref_choice, ignore_index),
        )
        out = torch.where(ref_optimal.any(-1), ref_choice, fallback)
        if self.stop_on_tie:
            out = torch.where(self.eos_cost <= best + atol, self.eos_id, out)
        return out.masked_fill(~self.valid, ignore_index)

    def cost_of(self, actions: torch.Tensor) -> torch.Tensor:
        """Q*(s_t, actions[b, t]): FloatTensor[B, T+1] for a LongTensor[B, T+1] of token ids."""
        if tuple(actions.shape) != tuple(self.other_cost.shape):
            raise SeqilError(
                f"actions has shape {tuple(actions.shape)}, expected {tuple(self.other_cost.shape)}"
            )
        hits = actions.unsqueeze(-1) == self.ref_tokens.unsqueeze(1)  # [B, T+1, M]
        ref_cost = self.ref_costs.masked_fill(~hits, math.inf)
        ref_cost = ref_cost.amin(-1) if ref_cost.shape[-1] > 0 else self.other_cost
        cost = torch.where(hits.any(-1), ref_cost, self.other_cost)
        return torch.where(actions == self.eos_id, self.eos_cost, cost)

    def is_optimal(self, actions: torch.Tensor, atol: float = DEFAULT_ATOL) -> torch.Tensor:
        """BoolTensor[B, T+1]: whether ``actions[b, t]`` is optimal (False at invalid states)."""
        return (self.cost_of(actions) <= self.min_cost() + atol) & self.valid

    def _check_vocab(self, vocab_size: int) -> None:
        vocab_size = operator.index(vocab_size)
        if vocab_size <= self.eos_id:
            raise SeqilError(f"vocab_size {vocab_size} does not contain eos_id {self.eos_id}")
        if self.ref_tokens.numel() and int(self.ref_tokens.max()) >= vocab_size:
            raise SeqilError(
                f"reference token {int(self.ref_tokens.max())} is outside vocab_size {vocab_size}"
            )


class LabelBatch:
    """Validated, sanitised inputs of one :meth:`Oracle.label` call (internal).

    Attributes:
        tokens: LongTensor[B, T], the prefixes with every position that belongs to no valid
            state (padding, a finishing EOS and anything after it) set to -2.
        refs: LongTensor[B, M], references with padding -1 (a trailing EOS removed).
        ref_lengths: LongTensor[B].
        ref_mask: BoolTensor[B, M], k < ref_lengths[b].
        valid: BoolTensor[B, T+1].
    """

    def __init__(
        self,
        tokens: torch.Tensor,
        refs: torch.Tensor,
        ref_lengths: torch.Tensor,
        valid: torch.Tensor,
        eos_id: int,
    ) -> None:
        self.tokens = tokens
        self.refs = refs
        self.ref_lengths = ref_lengths
        self.valid = valid
        self.eos_id = eos_id
        self.batch_size, self.steps = tokens.shape
        self.width = refs.shape[1]
        self.device = tokens.device
        self.ref_mask = refs >= 0

    @cached_property
    def state_index(self) -> torch.Tensor:
        """t = 0..T as LongTensor[T+1]."""
        return torch.arange(self.steps + 1, device=self.device)

    @cached_property
    def _sort(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(values, order) of a stable sort of each reference row (padding -1 first)."""
        values, order = torch.sort(self.refs, dim=1, stable=True)
        return values, order

    @cached_property
    def _sorted(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(order, group start, group end) of the sorted references: LongTensor[B, M] each.

        The sort puts the occurrences of a token next to each other in position order, so the
        per-token statistics below are [B, M] scans instead of passes over a [B, M, M]
        same-token matrix. Start / end are indices into the sorted order.
        """
        index = self._index
        values, order = self._sort
        starts = torch.ones_like(values, dtype=torch.bool)
        starts[:, 1:] = values[:, 1:] != values[:, :-1]
        ends = torch.ones_like(starts)
        ends[:, :-1] = starts[:, 1:]
        first = torch.where(starts, index, 0).cummax(1).values
        last = torch.where(ends, index, self.width).flip(1).cummin(1).values.flip(1)
        return order, first, last

    def _unsort(self, sorted_values: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
        """Put per-sorted-slot values back at their positions; ``padding`` where k ≥ m."""
        order = self._sorted[0]
        out = torch.empty_like(sorted_values).scatter_(1, order, sorted_values)
        return torch.where(self.ref_mask, out, padding)

    @cached_property
    def _index(self) -> torch.Tensor:
        return torch.arange(self.width, device=self.device).expand(self.batch_size, -1)

    @cached_property
    def group(self) -> torch.Tensor:
        """LongTensor[B, M]: the first position holding the same token (own index at padding).

        Padding keeps its own index so it never joins a real group (real groups start < m).
        """
        order, first, _ = self._sorted
        return self._unsort(order.gather(1, first), self._index)

    @cached_property
    def occurrence_rank(self) -> torch.Tensor:
        """LongTensor[B, M]: #{j < k : y*_j == y*_k} (0 for the first occurrence; 0 at padding)."""
        _, first, _ = self._sorted
        return self._unsort(self._index - first, torch.zeros_like(first))

    @cached_property
    def last_occurrence(self) -> torch.Tensor:
        """LongTensor[B, M]: the last position holding the same token (own index at padding)."""
        order, _, last = self._sorted
        return self._unsort(order.gather(1, last), self._index)

    @cached_property
    def has_repeats(self) -> bool:
        """Whether some reference repeats a token (else per-position = per-token values)."""
        if self.width < 2:
            return False
        values = self._sort[0]
        # Padding (-1) sorts first; a repeat is an equal neighbour pair of real tokens.
        return bool(((values[:, 1:] == values[:, :-1]) & (values[:, 1:] >= 0)).any())

    @cached_property
    def hits(self) -> torch.Tensor:
        """BoolTensor[B, T, M]: prefix token s equals y*_k.

        Padding never matches: reference padding is -1, prefix padding -2, tokens ≥ 0.
        """
        return self.tokens.unsqueeze(2) == self.refs.unsqueeze(1)

    @cached_property
    def match_time(self) -> torch.Tensor:
        """LongTensor[B, M]: τ(k), the prefix step whose token matches reference position k.

        Matching is per token type, k-th occurrence to k-th occurrence: τ(k) is the position
        of the (rank(k) + 1)-th occurrence of y*_k in the prefix, or T when there is none (and
        at padding). Position k is matched in state t iff τ(k) < t, which turns every
        "matched in state t" question into one comparison instead of a [B, T+1, M] count.
        """
        size, steps = self.batch_size, self.steps
        if steps == 0 or self.width == 0:
            return torch.full((size, self.width), steps, dtype=torch.long, device=self.device)
        # A stable sort of each prefix lists every token's occurrences in time order; the
        # (rank + 1)-th occurrence of y*_k then sits rank(k) slots after the first one.
        values, order = torch.sort(self.tokens, dim=1, stable=True)
        slot = torch.searchsorted(values, self.refs) + self.occurrence_rank
        inside = slot < steps
        slot = slot.clamp(max=steps - 1)
        found = inside & (values.gather(1, slot) == self.refs)  # padding -1 never occurs
        return torch.where(found, order.gather(1, slot), steps)

    def per_state_sum(self, values: torch.Tensor) -> torch.Tensor:
        """Σ_{k : τ(k) < t} values[b, k] for every state: [B, T+1] from [B, M].

        A scatter into the step after τ(k) followed by a cumulative sum over t, so no
        [B, T+1, M] tensor is formed.
        """
        out = torch.zeros(self.batch_size, self.steps + 2, dtype=values.dtype, device=self.device)
        out.scatter_add_(1, self.match_time + 1, values)  # τ = T lands in the spare column
        return out[:, : self.steps + 1].cumsum(1)


def group_min(values: torch.Tensor, batch: LabelBatch) -> torch.Tensor:
    """Replace each entry by the minimum over the reference positions of the same token.

    Args:
        values: Tensor[B, S, M], a per-position quantity: an integer dtype, or non-negative
            floats (a cost).
        batch: the batch whose references define the groups (:attr:`LabelBatch.group`).

    Returns:
        Tensor[B, S, M]; turns a per-position cost into a per-token one (positions of the
        same token then hold equal values, as :class:`OracleLabels` requires).
    """
    if values.shape[-1] == 0 or not batch.has_repeats:
        return values
    index = batch.group.unsqueeze(1).expand_as(values)
    as_bits = values.dtype == torch.float64
    if as_bits:
        # The bit patterns of non-negative float64 values sort like the values, and an int64
        # scatter-min is ~2.5× faster on CPU than a float one (no NaN handling). Costs are
        # ≥ 0 (+inf included), so the min is exact.
        values = values.contiguous().view(torch.int64)
    fill = math.inf if values.is_floating_point() else torch.iinfo(values.dtype).max
    reduced = torch.full_like(values, fill).scatter_reduce_(
        2, index, values, reduce="amin", include_self=True
    )
    reduced = reduced.gather(2, index)
    return reduced.view(torch.float64) if as_bits else reduced


def group_any(mask: torch.Tensor, batch: LabelBatch) -> torch.Tensor:
    """BoolTensor[B, S, M]: whether ANY reference position of the same token is set in ``mask``."""
    if mask.shape[-1] == 0 or not batch.has_repeats:
        return mask
    # uint8 scatter-max: several times cheaper on CPU than a float one.
    index = batch.group.unsqueeze(1).expand(mask.shape)
    flags = mask.contiguous().view(torch.uint8)  # same bytes, no copy
    reduced = torch.zeros_like(flags).scatter_reduce_(2, index, flags, reduce="amax")
    return reduced.gather(2, index).view(torch.bool)


def safe_divide(numerator: torch.Tensor, denominator: torch.Tensor) -> torch.Tensor:
    """numerator / denominator, 0 where the denominator is 0 (callers handle those cases)."""
    zero = denominator == 0
    return torch.where(
        zero, torch.zeros_like(numerator), numerator / denominator.masked_fill(zero, 1)
    )


# --------------------------------------------------------------------------- the interface


def _check_token_id(value: object, what: str) -> int:
    try:
        token = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise SeqilError(f"{what} must be an integer token id, got {value!r}") from None
    if token < 0:
        raise SeqilError(f"{what} must be a non-negative token id, got {token}")
    return token


class Oracle(ABC):
    """An expert for one loss: per-example reference implementation plus batched ``label``.

    Subclasses set ``name`` and ``exact`` and implement ``_loss``, ``_label`` and at least one
    of ``_state_costs`` (one state) / ``_python_states`` (all states of one roll-in).
    """

    name: ClassVar[str]
    #: True when Q* is proved equal to brute force over all completions (property tests).
    exact: ClassVar[bool]

    def __init__(self, eos_id: int) -> None:
        self.eos_id = _check_token_id(eos_id, "eos_id")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(eos_id={self.eos_id})"

    # ------------------------------------------------------------------ per-example API

    def loss(self, hypothesis: Sequence[int], reference: Sequence[int]) -> float:
        """Loss ≥ 0 of a finished output (a single trailing EOS is stripped)."""
        hyp = self._tokens(hypothesis, "hypothesis", strip_eos=True)
        return self._loss(hyp, self._reference(reference))

    def state_costs(self, prefix: Sequence[int], reference: Sequence[int]) -> StateCosts:
        """Q*(s, ·) of the state ``prefix`` (which must not contain EOS)."""
        return self._state_costs(self._prefix(prefix), self._reference(reference))

    def cost_to_go(
        self, prefix: Sequence[int], reference: Sequence[int], candidates: Sequence[int]
    ) -> list[float]:
        """Q*(s, a) for each candidate token a (``eos_id``: the loss of stopping now)."""
        tokens = [_check_token_id(token, "candidate") for token in candidates]
        costs = self.state_costs(prefix, reference)
        return [costs.cost(token) for token in tokens]

    def optimal_actions(self, prefix: Sequence[int], reference: Sequence[int]) -> set[int]:
        """The reference tokens and EOS whose best completion reaches the minimum loss.

        A token outside the reference can be optimal too only in degenerate states (every
        such token then ties); :meth:`other_is_optimal` says when.
        """
        return self.state_costs(prefix, reference).optimal_actions()

    def other_is_optimal(self, prefix: Sequence[int], reference: Sequence[int]) -> bool:
        """Whether tokens outside reference ∪ {EOS} are optimal in this state as well."""
        return self.state_costs(prefix, reference).other_is_optimal()

    def label_python(self, prefix: Sequence[int], reference: Sequence[int]) -> list[StateCosts]:
        """Q* of the states prefix[:t], t = 0..len(prefix): the plain-Python dynamic program."""
        return self._python_states(self._prefix(prefix), self._reference(reference))

    # ------------------------------------------------------------------ batched API

    def label(
        self,
        prefixes: torch.Tensor,
        prefix_lengths: torch.Tensor,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> OracleLabels:
        """Label every state of a batch of roll-ins at once.

        Args:
            prefixes: LongTensor[B, T], roll-ins padded with any value. A roll-in may end in
                EOS; states after an EOS are marked invalid.
            prefix_lengths: LongTensor[B], 0 ≤ length ≤ T.
            references: LongTensor[B, M], padded with any value; a trailing EOS is removed.
            reference_lengths: LongTensor[B], 0 ≤ length ≤ M.
            sources: LongTensor[B, S], the rows' encoded sources. A single task's oracle
                ignores them; a task family's routed oracle (``seqil.oracles.routed``)
                reads each row's task from them. Callers that have them pass them.

        Returns:
            :class:`OracleLabels` for the states t = 0..T.
        """
        batch = self._label_batch(prefixes, prefix_lengths, references, reference_lengths)
        if batch.batch_size == 0:  # nothing to label; spares every _label the corner case
            shape = (0, batch.steps + 1)
            width = self._cost_tokens(batch).shape[1]
            ref_costs = torch.zeros(*shape, width, dtype=COST_DTYPE, device=batch.device)
            other_cost = eos_cost = torch.zeros(shape, dtype=COST_DTYPE, device=batch.device)
        else:
            ref_costs, other_cost, eos_cost = self._label(batch)
        cost_tokens = self._cost_tokens(batch)
        invalid = ~batch.valid
        # Fill in place and only where needed: each fill is a pass over [B, T+1, M] on the
        # hot path (every _label returns a fresh tensor, so in place is safe).
        ref_costs = ref_costs.to(COST_DTYPE)
        if not bool(batch.valid.all()):
            ref_costs.masked_fill_(invalid.unsqueeze(-1), 0.0)
        listed = cost_tokens >= 0
        if not bool(listed.all()):
            ref_costs.masked_fill_(~listed.unsqueeze(1), math.inf)
        return OracleLabels(
            ref_tokens=cost_tokens,
            ref_costs=ref_costs,
            other_cost=other_cost.to(COST_DTYPE).masked_fill(invalid, 0.0),
            eos_cost=eos_cost.to(COST_DTYPE).masked_fill(invalid, 0.0),
            valid=batch.valid,
            eos_id=self.eos_id,
            stop_on_tie=self.exact,
        )

    def expert_cursor(
        self,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> ExpertCursor:
        """An incremental expert π* for roll-ins over ``references`` [B, M] (see ExpertCursor;
        ``sources`` as in :meth:`label`)."""
        return LabelCursor(self, references, reference_lengths)

    def state_costs_batch(
        self, prefixes: Sequence[Sequence[int]], references: Sequence[Sequence[int]]
    ) -> list[StateCosts]:
        """:meth:`state_costs` for many examples, computed through :meth:`label`."""
        if len(prefixes) != len(references):
            raise SeqilError(f"got {len(prefixes)} prefixes but {len(references)} references")
        prefix_rows = [self._prefix(prefix) for prefix in prefixes]
        ref_rows = [self._reference(reference) for reference in references]
        if not prefix_rows:
            return []
        prefix_tensor, prefix_lengths = _pad(prefix_rows)
        ref_tensor, ref_lengths = _pad(ref_rows)
        labels = self.label(prefix_tensor, prefix_lengths, ref_tensor, ref_lengths)
        rows = torch.arange(len(prefix_rows))
        ref_costs = labels.ref_costs[rows, prefix_lengths].tolist()
        other = labels.other_cost[rows, prefix_lengths].tolist()
        eos = labels.eos_cost[rows, prefix_lengths].tolist()
        listed = labels.ref_tokens.tolist()
        return [
            StateCosts(
                ref={tok: c for tok, c in zip(tokens, costs, strict=True) if tok >= 0},
                other=other[b],
                eos=eos[b],
                eos_id=self.eos_id,
            )
            for b, (tokens, costs) in enumerate(zip(listed, ref_costs, strict=True))
        ]

    def optimal_actions_batch(
        self, prefixes: Sequence[Sequence[int]], references: Sequence[Sequence[int]]
    ) -> list[set[int]]:
        """:meth:`optimal_actions` for many examples, computed through :meth:`label`."""
        return [costs.optimal_actions() for costs in self.state_costs_batch(prefixes, references)]

    def cost_to_go_batch(
        self,
        prefixes: Sequence[Sequence[int]],
        references: Sequence[Sequence[int]],
        candidates: Sequence[Sequence[int]],
    ) -> list[list[float]]:
        """:meth:`cost_to_go` for many examples, one candidate list each, via :meth:`label`."""
        if len(candidates) != len(prefixes):
            raise SeqilError(f"got {len(prefixes)} prefixes but {len(candidates)} candidate lists")
        token_rows = [[_check_token_id(t, "candidate") for t in row] for row in candidates]
        states = self.state_costs_batch(prefixes, references)
        return [
            [costs.cost(token) for token in row]
            for costs, row in zip(states, token_rows, strict=True)
        ]

    # ------------------------------------------------------------------ hooks

    @abstractmethod
    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        """Loss of a validated hypothesis (no EOS) against a validated reference."""

    def _state_costs(self, prefix: list[int], reference: list[int]) -> StateCosts:
        return self._python_states(prefix, reference)[-1]

    def _python_states(self, prefix: list[int], reference: list[int]) -> list[StateCosts]:
        return [self._state_costs(prefix[:t], reference) for t in range(len(prefix) + 1)]

    def _cost_tokens(self, batch: LabelBatch) -> torch.Tensor:
        """LongTensor[B, M]: the tokens whose Q* ``_label`` returns one by one (-1 padding).

        The reference's tokens for every oracle whose loss is invariant under renaming the
        tokens outside the reference; an oracle for which it is not (the span oracle: two
        tags outside the reference can differ in cost) lists the tokens it distinguishes.
        """
        return batch.refs

    @abstractmethod
    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Batched Q*: (ref_costs [B, T+1, M], other_cost [B, T+1], eos_cost [B, T+1]).

        Values at padding positions and invalid states are overwritten by :meth:`label`.
        """

    # ------------------------------------------------------------------ validation

    def _tokens(self, sequence: Sequence[int], what: str, strip_eos: bool) -> list[int]:
        if isinstance(sequence, torch.Tensor):
            sequence = sequence.tolist()
        if isinstance(sequence, (str, bytes)):
            raise SeqilError(f"{what} must be a sequence of token ids, got a string")
        try:
            tokens = [_check_token_id(token, f"{what} token") for token in sequence]
        except TypeError:
            raise SeqilError(f"{what} must be a sequence of token ids, got {sequence!r}") from None
        if strip_eos and tokens and tokens[-1] == self.eos_id:
            tokens.pop()
        if self.eos_id in tokens:
            where = tokens.index(self.eos_id)
            raise SeqilError(
                f"{what} contains EOS ({self.eos_id}) at position {where}"
                + (" (only a single trailing EOS is allowed)" if strip_eos else "")
            )
        return tokens

    def _prefix(self, prefix: Sequence[int]) -> list[int]:
        return self._tokens(prefix, "prefix", strip_eos=False)

    def _reference(self, reference: Sequence[int]) -> list[int]:
        return self._tokens(reference, "reference", strip_eos=True)

    def _label_batch(
        self,
        prefixes: torch.Tensor,
        prefix_lengths: torch.Tensor,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
    ) -> LabelBatch:
        named = {
            "prefixes": prefixes,
            "prefix_lengths": prefix_lengths,
            "references": references,
            "reference_lengths": reference_lengths,
        }
        for what, value in named.items():
            if not isinstance(value, torch.Tensor):
                raise SeqilError(f"{what} must be a torch tensor, got {type(value).__name__}")
            if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
                raise SeqilError(f"{what} must be an integer tensor, got {value.dtype}")
        if prefixes.dim() != 2 or references.dim() != 2:
            raise SeqilError(
                f"prefixes and references must be 2-D [B, T] / [B, M], got shapes "
                f"{tuple(prefixes.shape)} and {tuple(references.shape)}"
            )
        batch = prefixes.shape[0]
        for what, value in (
            ("prefix_lengths", prefix_lengths),
            ("reference_lengths", reference_lengths),
        ):
            if tuple(value.shape) != (batch,):
                raise SeqilError(f"{what} must have shape [{batch}], got {tuple(value.shape)}")
        if references.shape[0] != batch:
            raise SeqilError(f"references has {references.shape[0]} rows, prefixes {batch}")
        device = prefixes.device
        prefixes, references = prefixes.long(), references.long().to(device)
        prefix_lengths = prefix_lengths.long().to(device)
        reference_lengths = reference_lengths.long().to(device)
        steps, width = prefixes.shape[1], references.shape[1]
        if batch and (int(prefix_lengths.min()) < 0 or int(prefix_lengths.max()) > steps):
            raise SeqilError(f"prefix_lengths must lie in [0, {steps}]")
        if batch and (int(reference_lengths.min()) < 0 or int(reference_lengths.max()) > width):
            raise SeqilError(f"reference_lengths must lie in [0, {width}]")

        in_prefix = torch.arange(steps, device=device) < prefix_lengths.unsqueeze(1)
        if bool((prefixes.lt(0) & in_prefix).any()):
            raise SeqilError("prefixes contain negative token ids inside prefix_lengths")
        in_ref = torch.arange(width, device=device) < reference_lengths.unsqueeze(1)
        if bool((references.lt(0) & in_ref).any()):
            raise SeqilError("references contain negative token ids inside reference_lengths")
        # A reference may carry the tokenizer's trailing EOS; anywhere else it is a bug.
        last = (reference_lengths - 1).clamp(min=0)
        if width:
            ends_in_eos = references.gather(1, last.unsqueeze(1)).squeeze(1) == self.eos_id
            ends_in_eos &= reference_lengths > 0
            reference_lengths = reference_lengths - ends_in_eos.long()
            in_ref = torch.arange(width, device=device) < reference_lengths.unsqueeze(1)
        if bool((references.eq(self.eos_id) & in_ref).any()):
            row = int((references.eq(self.eos_id) & in_ref).any(1).nonzero()[0])
            raise SeqilError(
                f"reference {row} contains EOS ({self.eos_id}) before its last position"
            )
        refs = references.masked_fill(~in_ref, REF_PAD)

        is_eos = prefixes.eq(self.eos_id) & in_prefix
        # State t is valid when t ≤ length and prefix[:t] holds no EOS.
        eos_seen = torch.cat(
            [torch.zeros(batch, 1, dtype=torch.long, device=device), is_eos.long().cumsum(1)], 1
        )
        states = torch.arange(steps + 1, device=device)
        valid = (states <= prefix_lengths.unsqueeze(1)) & (eos_seen == 0)
        tokens = prefixes.masked_fill(~in_prefix | (eos_seen[:, 1:] > 0), _PREFIX_PAD)
        return LabelBatch(tokens, refs, reference_lengths, valid, self.eos_id)


def _pad(rows: Sequence[list[int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad token lists with 0 into LongTensor[B, max_len] plus lengths LongTensor[B]."""
    lengths = torch.tensor([len(row) for row in rows], dtype=torch.long)
    width = int(lengths.max()) if rows else 0
    out = torch.zeros(len(rows), width, dtype=torch.long)
    for b, row in enumerate(rows):
        out[b, : len(row)] = torch.tensor(row, dtype=torch.long)
    return out, lengths


# --------------------------------------------------------------------------- roll-in expert


class ExpertCursor(ABC):
    """π* during a batched roll-in: the oracle's deterministic action for each row's prefix.

    ``advance(tokens)`` appends one token to every row (``active`` False rows are finished
    and ignore theirs); ``actions()`` is, per row, :meth:`OracleLabels.targets` of the
    current state, with ``eos_id`` where the oracle names no token. Oracles whose expert
    has a cheap incremental form override :meth:`Oracle.expert_cursor`.
    """

    @abstractmethod
    def advance(self, tokens: torch.Tensor, active: torch.Tensor | None = None) -> None:
        """Append ``tokens`` [B] to the rows where ``active`` [B] (default: every row)."""

    @abstractmethod
    def actions(self) -> torch.Tensor:
        """LongTensor[B]: the expert's action at every row's current state."""


class LabelCursor(ExpertCursor):
    """The generic cursor: one :meth:`Oracle.label` call over the prefix at each query."""

    def __init__(
        self, oracle: Oracle, references: torch.Tensor, reference_lengths: torch.Tensor
    ) -> None:
        self.oracle = oracle
        self.references = references
        self.reference_lengths = reference_lengths
        batch = references.shape[0]
        self.prefix = torch.zeros(batch, 0, dtype=torch.long, device=references.device)
        self.lengths = torch.zeros(batch, dtype=torch.long, device=references.device)

    def advance(self, tokens: torch.Tensor, active: torch.Tensor | None = None) -> None:
        active = torch.ones_like(tokens, dtype=torch.bool) if active is None else active
        self.prefix = torch.cat([self.prefix, tokens[:, None]], dim=1)
        self.lengths = self.lengths + active.long()

    def actions(self) -> torch.Tensor:
        labels = self.oracle.label(
            self.prefix, self.lengths, self.references, self.reference_lengths
        )
        rows = torch.arange(self.prefix.shape[0], device=self.prefix.device)
        targets = labels.targets(ignore_index=-1)[rows, self.lengths]
        return torch.where(targets < 0, torch.full_like(targets, self.oracle.eos_id), targets)
