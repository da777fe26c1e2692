"""Exact span-level oracle for IOB2 tagging: FP + FN over exact spans (docs/design.md §3.11).

The task scores NER by span F1 (seqeval's default, conlleval-compatible decoding), not by
per-tag agreement, and the Hamming oracle (§3.4) can prefer a tag sequence with more correct
tags but fewer correct entities. This oracle's loss of a hypothesis ŷ (n tags) against y*
(m tags) is

    ℓ(ŷ, y*) = |spans(ŷ_<m) △ spans(y*)| + |n − m|  =  #pred + #gold − 2·TP + |n − m|,

with spans = the (start, end, type) chunks of the lenient IOB2 reading the metric uses (an
``I-X`` continues a chunk only after ``B-X`` / ``I-X``; otherwise it starts one). ŷ is cut
to m tags (the metric drops the rest) and read as padded with ``O`` when shorter; the length
term is 0 on every output the NER task's mask allows (one tag per word) and keeps the expert
from stopping early, which the metric alone would not charge.

Q*(s_t, a). Let the prefix ŷ_<t hold P predicted chunk starts, let G_<t be the gold chunks
starting before t, and M the predicted chunks that match a gold chunk (closed ones) or
still can (the open chunk (s, X), if the gold chunk starting at s has type X and has not
ended before t − 1). Gold chunks never overlap, so every gold chunk starting at t or later
stays reachable whatever the prefix: close the open chunk now (or run it to its gold end
when it can match: no gold chunk starts inside it), then copy the remaining gold chunks. So
the value of a state is

    W(s_t) = P + |G_<t| − 2·M,

and a left-to-right pass over the prefix, whose state is the open chunk, gives every
Q*(s_t, a) = W(s_t · a) in closed form (O(T·K) per row for K tags, no loop over positions):

    O:                    base − 2F
    B-Y, or I-Y starting: base + 1 − 2F − 2·[gold chunk of type Y starts at t]
    I-X continuing (X):   base − 2A′

with base = P + |G_≤t| − 2·M_closed, A′ = [the open chunk can still match and its gold end
is ≥ t], F = [it would match if closed now (gold end = t − 1)]. EOS at t < m: the open chunk
closes, every later gold chunk is missed, plus m − t. From t = m on every tag costs one more.

Ties: a tag that starts a chunk costs the same as ``B-`` of its type, and continuing a chunk
that can no longer match ties with ``O``. The cost table lists the tags ``O`` first, then
the ``B-`` tags, then the ``I-`` tags, so :meth:`OracleLabels.targets` resolves those ties
towards ``O`` and ``B-`` — valid IOB2, and the gold tag on every teacher-forced state.

IOB2 constraints (``I-X`` only after ``B-X`` / ``I-X``) change which actions are allowed,
not the costs: a lenient ``I-Y`` that starts a chunk decodes like ``B-Y``, so the chunkings
reachable from any state, and hence Q* of every allowed tag, are the same with or without
them (tests check both against brute force).

Tokens that are not tags (the mask never allows them) read as ``O``; a reference token that
is not a tag reads as ``O`` too.
"""

from __future__ import annotations

import operator
from collections.abc import Mapping

import torch

from seqil.errors import SeqilError
from seqil.oracles.base import ExpertCursor, LabelBatch, Oracle, StateCosts

OUTSIDE, BEGIN, INSIDE = 0, 1, 2
_KINDS = {"O": OUTSIDE, "B": BEGIN, "I": INSIDE}


def parse_iob2(tag: str) -> tuple[int, str]:
    """``(kind, type)`` of an IOB2 tag name: ``(OUTSIDE, "")`` for ``O``.

    Raises:
        SeqilError: ``tag`` is not ``O``, ``B-x`` or ``I-x``.
    """
    if tag == "O":
        return OUTSIDE, ""
    prefix, dash, kind = str(tag).partition("-")
    if not dash or not kind or prefix not in ("B", "I"):
        raise SeqilError(f"span oracle: tag {tag!r} is not an IOB2 tag (O, B-x or I-x)")
    return _KINDS[prefix], kind


def chunks(kinds: list[int], types: list[int]) -> set[tuple[int, int, int]]:
    """The (start, end, type) chunks of one tag sequence, read leniently (as seqeval does)."""
    out: set[tuple[int, int, int]] = set()
    start, open_type = -1, -1
    for i, (kind, kind_type) in enumerate(zip(kinds, types, strict=True)):
        if kind == INSIDE and start >= 0 and kind_type == open_type:
            continue
        if start >= 0:
            out.add((start, i - 1, open_type))
            start = -1
        if kind != OUTSIDE:
            start, open_type = i, kind_type
    if start >= 0:
        out.add((start, len(kinds) - 1, open_type))
    return out


class SpanOracle(Oracle):
    """Exact oracle for the span loss FP + FN (+ length difference) of IOB2 tagging.

    Args:
        eos_id: the EOS token id.
        tags: token id → IOB2 tag name for every tag of the task (``O`` included); every
            type with an ``I-`` tag needs its ``B-`` tag.
    """

    name = "span"
    exact = True

    def __init__(self, eos_id: int, tags: Mapping[int, str]) -> None:
        super().__init__(eos_id)
        if not isinstance(tags, Mapping) or not tags:
            raise SeqilError(
                "span oracle: option 'tags' must be a non-empty mapping of token id -> IOB2 tag"
            )
        parsed: dict[int, tuple[int, str]] = {}
        for token, tag in tags.items():
            try:
                token = operator.index(token)
            except TypeError:
                raise SeqilError(f"span oracle: tag id {token!r} is not an integer") from None
            if token < 0 or token == self.eos_id:
                raise SeqilError(f"span oracle: tag {tag!r} has id {token}, not a tag token id")
            parsed[token] = parse_iob2(tag)
        names = [f"{'OBI'[k]}-{t}" if k else "O" for k, t in parsed.values()]
        if len(set(names)) != len(names):
            raise SeqilError("span oracle: two token ids carry the same tag")
        if "O" not in names:
            raise SeqilError("span oracle: the tags need an 'O'")
        types = sorted({t for k, t in parsed.values() if k != OUTSIDE})
        begins = {t for k, t in parsed.values() if k == BEGIN}
        missing = sorted({t for k, t in parsed.values() if k == INSIDE} - begins)
        if missing:
            raise SeqilError(f"span oracle: I-{missing[0]} has no B-{missing[0]} among the tags")
        self.type_names = types
        type_index = {t: i for i, t in enumerate(types)}
        self._kind = {token: kind for token, (kind, _) in parsed.items()}
        self._type = {token: type_index.get(t, -1) for token, (_, t) in parsed.items()}
        self._id = {(kind, self._type[token]): token for token, kind in self._kind.items()}
        # O, then B-, then I- (by type): the order targets() breaks ties in (module docstring).
        self.tag_ids = sorted(parsed, key=lambda i: (self._kind[i], self._type[i], i))
        self._tables: dict[str, tuple[torch.Tensor, ...]] = {}

    def __repr__(self) -> str:
        return f"SpanOracle(eos_id={self.eos_id}, tags={len(self.tag_ids)})"

    # ------------------------------------------------------------------ per example
    def _read(self, tokens: list[int]) -> tuple[list[int], list[int]]:
        kinds = [self._kind.get(token, OUTSIDE) for token in tokens]
        types = [
            self._type.get(token, -1) if k != OUTSIDE else -1
            for token, k in zip(tokens, kinds, strict=True)
        ]
        return kinds, types

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        m = len(reference)
        predicted = chunks(*self._read(hypothesis[:m]))
        gold = chunks(*self._read(reference))
        return float(len(predicted ^ gold) + abs(len(hypothesis) - m))

    def best_completion(self, prefix: list[int], reference: list[int]) -> list[int]:
        """An optimal completion of ``prefix`` (the constructive argument of §3.11).

        Runs the open chunk to its gold end if it can still match, then copies the gold
        chunks that start after it and fills the rest with ``O``.
        """
        m, t = len(reference), len(prefix)
        if t >= m:
            return []
        gold = {s: (e, kind_type) for s, e, kind_type in chunks(*self._read(reference))}
        kinds, types = self._read(prefix)
        out: list[int] = []
        position = t
        if t and kinds[-1] != OUTSIDE:
            start = max(s for s, _, _ in chunks(kinds, types))  # the chunk holding t − 1
            end, kind_type = gold.get(start, (-1, -1))
            if kind_type == types[-1] and end >= t - 1:
                out += self._inside(kind_type, end - t + 1)
                position = end + 1
        outside = self._id[(OUTSIDE, -1)]
        while position < m:
            if position in gold:
                end, kind_type = gold[position]
                out += [self._id[(BEGIN, kind_type)], *self._inside(kind_type, end - position)]
                position = end + 1
            else:
                out.append(outside)
                position += 1
        return out

    def _inside(self, kind_type: int, count: int) -> list[int]:
        # A gold chunk longer than one tag holds its I- tag, so the id exists when count > 0.
        return [self._id[(INSIDE, kind_type)]] * count if count > 0 else []

    def _state_costs(self, prefix: list[int], reference: list[int]) -> StateCosts:
        def q(token: int) -> float:
            head = [*prefix, token]
            return self._loss(head + self.best_completion(head, reference), reference)

        outside = self._id[(OUTSIDE, -1)]
        return StateCosts(
            ref={token: q(token) for token in self.tag_ids},
            other=q(outside),
            eos=self._loss(prefix, reference),
            eos_id=self.eos_id,
        )

    # ------------------------------------------------------------------ batched
    def _cost_tokens(self, batch: LabelBatch) -> torch.Tensor:
        ids = self._device_tables(batch.device)[2]
        return ids.expand(batch.batch_size, -1)

    def _device_tables(self, device: torch.device) -> tuple[torch.Tensor, ...]:
        """(kind per id, type per id, tag ids in cost order, their kinds, their types)."""
        key = str(device)
        if key not in self._tables:
            size = max(self._kind) + 1
            kind = torch.zeros(size, dtype=torch.long)
            kind_type = torch.full((size,), -1, dtype=torch.long)
            for token in self._kind:
                kind[token] = self._kind[token]
                kind_type[token] = self._type[token]
            ids = torch.tensor(self.tag_ids, dtype=torch.long)
            tables = (kind, kind_type, ids, kind[ids], kind_type[ids])
            self._tables[key] = tuple(x.to(device) for x in tables)
        return self._tables[key]

    def _lookup(self, tokens: torch.Tensor, inside: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(kind, type) of every token; positions outside ``inside`` and non-tags read as O."""
        kind_table, type_table = self._device_tables(tokens.device)[:2]
        known = inside & (tokens >= 0) & (tokens < kind_table.shape[0])
        index = tokens.clamp(0, kind_table.shape[0] - 1)
        kind = torch.where(known, kind_table[index], OUTSIDE)
        kind_type = torch.where(known & (kind != OUTSIDE), type_table[index], -1)
        return kind, kind_type

    @staticmethod
    def _chunk_marks(kind: torch.Tensor, kind_type: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(continues, starts, end of the chunk started here): [B, L] each.

        ``end`` is the last position before the next non-continuation (a suffix minimum), so
        it is the chunk's end within the sequence for every start position.
        """
        previous_kind = torch.nn.functional.pad(kind[:, :-1], (1, 0), value=OUTSIDE)
        previous_type = torch.nn.functional.pad(kind_type[:, :-1], (1, 0), value=-1)
        continues = (kind == INSIDE) & (previous_kind != OUTSIDE) & (kind_type == previous_type)
        starts = (kind != OUTSIDE) & ~continues
        width = kind.shape[1]
        index = torch.arange(width, device=kind.device).expand_as(kind)
        breaks = torch.where(continues, width, index).flip(1).cummin(1).values.flip(1)
        end = torch.nn.functional.pad(breaks[:, 1:], (0, 1), value=width) - 1
        return continues, starts, end

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Closed form over all states and tags: ref_costs [B, T+1, K] over :attr:`tag_ids`."""
        size, steps, device = batch.batch_size, batch.steps, batch.device
        m = batch.ref_lengths.unsqueeze(1)  # [B, 1]
        t = batch.state_index.unsqueeze(0)  # [1, T+1]
        zeros = torch.zeros(size, 1, dtype=torch.long, device=device)

        # Gold chunks, laid out over positions 0..T (the states' next positions).
        gold_kind, gold_type = self._lookup(batch.refs, batch.ref_mask)
        _, gold_starts, gold_end = self._chunk_marks(gold_kind, gold_type)
        gold_total = gold_starts.sum(1, keepdim=True)
        width = batch.width
        keep = min(width, steps + 1)
        start_type = torch.full((size, steps + 1), -1, dtype=torch.long, device=device)
        start_end = torch.full((size, steps + 1), -1, dtype=torch.long, device=device)
        start_type[:, :keep] = torch.where(gold_starts, gold_type, -1)[:, :keep]
        start_end[:, :keep] = gold_end[:, :keep]
        gold_before = torch.cat([zeros, (start_type[:, :steps] >= 0).long().cumsum(1)], 1)

        # The prefix's chunks, reading only its first m tags (the metric cuts the rest).
        in_sentence = torch.arange(steps, device=device) < m
        kind, kind_type = self._lookup(batch.tokens, in_sentence)
        _, starts, end = self._chunk_marks(kind, kind_type)
        predicted = torch.cat([zeros, starts.long().cumsum(1)], 1)  # P(t)
        # A start that can match: a gold chunk of the same type starts there.
        can_match = starts & (start_type[:, :steps] == kind_type)
        gold_stop = start_end[:, :steps]
        # Counted (matched, or open and still matchable) in states s < t ≤ U, U = min(end,
        # gold end) + 1, for ever once the chunk closes exactly at its gold end.
        until = torch.where(end == gold_stop, steps, torch.minimum(end, gold_stop) + 1)
        delta = torch.zeros(size, steps + 2, dtype=torch.long, device=device)
        position = torch.arange(steps, device=device).expand(size, -1)
        delta.scatter_add_(1, position + 1, can_match.long())
        delta.scatter_add_(1, until + 1, -can_match.long())
        matched = delta.cumsum(1)[:, : steps + 1]  # M(t)

        # The open chunk of state t holds position t − 1.
        last_start = torch.where(starts, position, -1).cummax(1).values
        # Index into the arrays shifted right by one: no start (−1) reads their padding.
        open_start = torch.cat([zeros - 1, last_start], 1)
        is_open = torch.cat([zeros.bool(), kind != OUTSIDE], 1)
        open_type = torch.cat([zeros - 1, kind_type], 1)
        gathered_match = torch.cat([zeros.bool(), can_match], 1).gather(1, open_start + 1)
        open_gold_end = torch.cat([zeros - 1, gold_stop], 1).gather(1, open_start + 1)
        alive = is_open & gathered_match & (open_gold_end >= t - 1)
        closes_now = (alive & (open_gold_end == t - 1)).long()  # F
        continues_on = (alive & (open_gold_end >= t)).long()  # A′
        matched_closed = matched - alive.long()

        base = predicted + gold_before + (start_type >= 0).long() - 2 * matched_closed
        tag_kind, tag_type = self._device_tables(device)[3:]
        starts_gold = (start_type.unsqueeze(2) == tag_type).long()  # [B, T+1, K]
        begin_cost = (base - 2 * closes_now + 1).unsqueeze(2) - 2 * starts_gold
        continue_cost = (base - 2 * continues_on).unsqueeze(2)
        continuing = (
            (tag_kind == INSIDE) & is_open.unsqueeze(2) & (open_type.unsqueeze(2) == tag_type)
        )
        outside_cost = base - 2 * closes_now
        ref_costs = torch.where(continuing, continue_cost, begin_cost)
        ref_costs = torch.where(tag_kind == OUTSIDE, outside_cost.unsqueeze(2), ref_costs)

        # From t = m on the sentence is complete: each further tag costs one more.
        done = predicted + gold_before - 2 * matched
        after = t >= m
        over = done + t + 1 - m
        ref_costs = torch.where(after.unsqueeze(2), over.unsqueeze(2), ref_costs)
        other = torch.where(after, over, outside_cost)
        eos = predicted + gold_total - 2 * (matched_closed + closes_now) + (t - m).abs()
        return ref_costs, other, eos

    def expert_cursor(
        self,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> ExpertCursor:
        return SpanCursor(self, references, reference_lengths)


class SpanCursor(ExpertCursor):
    """Incremental π* of the span oracle: what :meth:`OracleLabels.targets` names, per row.

    Continue the open chunk while it can still match and its gold end lies ahead; else
    ``B-Y`` where a gold chunk of type Y starts; else ``O``; EOS once every word is tagged
    (the closed form of the module docstring, with its tie-breaking).
    """

    def __init__(
        self, oracle: SpanOracle, references: torch.Tensor, reference_lengths: torch.Tensor
    ) -> None:
        self.oracle = oracle
        device = references.device
        lengths = reference_lengths.to(device).long()
        width = references.shape[1]
        if width:
            last = references.gather(1, (lengths - 1).clamp(min=0)[:, None]).squeeze(1)
            lengths = lengths - ((last == oracle.eos_id) & (lengths > 0)).long()
        inside = torch.arange(width, device=device) < lengths[:, None]
        kind, kind_type = oracle._lookup(references.long(), inside)
        _, starts, end = oracle._chunk_marks(kind, kind_type)
        # One spare column: positions at or past the reference hold no gold chunk.
        self.start_type = torch.nn.functional.pad(
            torch.where(starts, kind_type, -1), (0, 1), value=-1
        )
        self.gold_end = torch.nn.functional.pad(end, (0, 1), value=-1)
        self.lengths = lengths
        self.width = width
        batch = references.shape[0]
        self.t = torch.zeros(batch, dtype=torch.long, device=device)
        self.open_type = torch.full((batch,), -1, dtype=torch.long, device=device)
        self.open_end = torch.full((batch,), -1, dtype=torch.long, device=device)
        self.alive = torch.zeros(batch, dtype=torch.bool, device=device)
        ids = oracle._id
        types = len(oracle.type_names)
        # Tag id by type; a type without an I- tag never has a chunk longer than one to run.
        self.begin = torch.tensor(
            [ids.get((BEGIN, k), oracle.eos_id) for k in range(types)] + [oracle.eos_id],
            dtype=torch.long,
            device=device,
        )
        self.inside = torch.tensor(
            [ids.get((INSIDE, k), oracle.eos_id) for k in range(types)] + [oracle.eos_id],
            dtype=torch.long,
            device=device,
        )
        self.outside = ids[(OUTSIDE, -1)]

    def _at(self, table: torch.Tensor) -> torch.Tensor:
        return table.gather(1, self.t.clamp(max=self.width)[:, None]).squeeze(1)

    def advance(self, tokens: torch.Tensor, active: torch.Tensor | None = None) -> None:
        active = torch.ones_like(tokens, dtype=torch.bool) if active is None else active
        in_sentence = active & (self.t < self.lengths)
        kind, kind_type = self.oracle._lookup(tokens.long(), in_sentence)
        is_open = self.open_type >= 0
        continues = (kind == INSIDE) & is_open & (kind_type == self.open_type)
        begins = (kind != OUTSIDE) & ~continues
        here_type, here_end = self._at(self.start_type), self._at(self.gold_end)
        alive = torch.where(
            continues, self.alive & (self.open_end >= self.t), begins & (here_type == kind_type)
        )
        open_end = torch.where(begins, here_end, self.open_end)
        open_type = torch.where(continues | begins, kind_type, -1)
        # Finished rows keep their state.
        self.alive = torch.where(active, alive, self.alive)
        self.open_end = torch.where(active, open_end, self.open_end)
        self.open_type = torch.where(active, open_type, self.open_type)
        self.t = self.t + active.long()

    def actions(self) -> torch.Tensor:
        here_type = self._at(self.start_type)
        run_on = self.alive & (self.open_end >= self.t)
        types = self.begin.shape[0] - 1
        action = torch.where(here_type >= 0, self.begin[here_type.clamp(0, types)], self.outside)
        action = torch.where(run_on, self.inside[self.open_type.clamp(0, types)], action)
        return torch.where(self.t >= self.lengths, self.oracle.eos_id, action)
