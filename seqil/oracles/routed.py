"""One expert for a task family: every row labelled by its own task's oracle (§4.15).

A multitask policy sees batches whose rows may come from different tasks (per-example
routing), each with its own loss: Hamming for a tagging task, Kendall-τ for descrambling.
:class:`RoutedOracle` holds one oracle per task and a ``route`` function from the rows'
encoded sources to a task index (a family prefixes every source with its task's token, so
the route reads the first source token). :meth:`label` splits the batch by task, labels each
part with its own oracle and merges the parts back in row order; a row's Q* never comes from
another task's oracle.

The per-example API (``loss``, ``state_costs`` …) has no sources to route by, so it is
refused: score one task's outputs with that task's oracle (``RoutedOracle.oracles[i]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch

from seqil.errors import SeqilError
from seqil.oracles.base import REF_PAD, ExpertCursor, Oracle, OracleLabels

Route = Callable[[torch.Tensor], torch.Tensor]
"""``route(sources [B, S]) -> LongTensor[B]``: each row's task index."""


class RoutedOracle:
    """Per-row dispatch to the oracle of each row's task.

    Args:
        oracles: one oracle per task, in task-index order.
        route: each row's task index from its sources (raises SeqilError for a row it
            cannot place).
        names: the tasks' names, for error messages.
    """

    name = "routed"

    def __init__(self, oracles: Sequence[Oracle], route: Route, names: Sequence[str]) -> None:
        if not oracles:
            raise SeqilError("a routed oracle needs at least one task's oracle")
        if len(names) != len(oracles):
            raise SeqilError(f"{len(oracles)} oracles but {len(names)} task names")
        eos = {int(o.eos_id) for o in oracles}
        if len(eos) != 1:
            raise SeqilError(f"the tasks' oracles disagree on the EOS id: {sorted(eos)}")
        self.oracles = list(oracles)
        self.route = route
        self.names = list(names)
        self.eos_id = eos.pop()
        # OracleLabels has one tie rule per batch: mixing exact and approximate oracles in a
        # batch would need a per-row one.
        self.exact = all(o.exact for o in self.oracles)
        self._mixed_exactness = len({o.exact for o in self.oracles}) > 1

    def __repr__(self) -> str:
        inner = ", ".join(
            f"{n}: {type(o).__name__}" for n, o in zip(self.names, self.oracles, strict=True)
        )
        return f"RoutedOracle({inner})"

    def _rows(self, sources: torch.Tensor | None, batch: int) -> list[tuple[int, torch.Tensor]]:
        """[(task index, row indices)] for every task present, rows in increasing order."""
        if sources is None:
            raise SeqilError(
                "a task family's oracle labels each row with its own task's oracle and needs "
                "the rows' sources to know which (sources=input_ids); this caller does not "
                "pass them, so it cannot train or score a multitask policy"
            )
        sources = torch.as_tensor(sources)
        if sources.dim() != 2 or sources.shape[0] != batch:
            raise SeqilError(f"sources must be [B={batch}, S], got shape {tuple(sources.shape)}")
        index = torch.as_tensor(self.route(sources)).long().cpu()
        out = []
        for task in range(len(self.oracles)):
            rows = (index == task).nonzero().flatten()
            if rows.numel():
                out.append((task, rows))
        return out

    def label(
        self,
        prefixes: torch.Tensor,
        prefix_lengths: torch.Tensor,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> OracleLabels:
        """:meth:`Oracle.label` with each row labelled by its task's oracle.

        Shapes as there; the merged ``ref_tokens`` / ``ref_costs`` are as wide as the widest
        task's, the extra columns padding (token −1, cost +inf) as ``Oracle.label`` pads.
        """
        batch = int(prefixes.shape[0])
        parts = self._rows(sources, batch)
        if self._mixed_exactness and len({self.oracles[t].exact for t, _ in parts}) > 1:
            raise SeqilError(
                "this batch mixes tasks with exact and approximate oracles, whose ties are "
                "broken differently: build batches per task (task_batching: per_task)"
            )
        if not parts:  # an empty batch
            return self.oracles[0].label(prefixes, prefix_lengths, references, reference_lengths)
        labelled = []
        for task, rows in parts:
            device_rows = rows.to(prefixes.device)
            labels = self.oracles[task].label(
                prefixes[device_rows],
                prefix_lengths[rows.to(prefix_lengths.device)],
                references[rows.to(references.device)],
                reference_lengths[rows.to(reference_lengths.device)],
            )
            labelled.append((rows, labels))
        if len(labelled) == 1 and labelled[0][0].numel() == batch:
            return labelled[0][1]
        return _merge(labelled, batch)

    def expert_cursor(
        self,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        sources: torch.Tensor | None = None,
    ) -> ExpertCursor:
        """One cursor per task over its rows (see :class:`RoutedCursor`)."""
        parts = self._rows(sources, int(references.shape[0]))
        return RoutedCursor(
            [
                (
                    rows.to(references.device),
                    self.oracles[task].expert_cursor(
                        references[rows.to(references.device)],
                        reference_lengths[rows.to(reference_lengths.device)],
                    ),
                )
                for task, rows in parts
            ],
            int(references.shape[0]),
            self.eos_id,
        )

    def loss(self, hypothesis: Sequence[int], reference: Sequence[int]) -> float:
        raise SeqilError(
            "a task family's oracle cannot score one output without its task: use that "
            "task's oracle (RoutedOracle.oracles[i], or the task's own oracle())"
        )


def _merge(labelled: list[tuple[torch.Tensor, OracleLabels]], batch: int) -> OracleLabels:
    """The parts' labels placed back at their rows, widths padded to the widest."""
    first = labelled[0][1]
    width = max(labels.ref_tokens.shape[1] for _, labels in labelled)
    states = first.num_states
    device = first.ref_costs.device
    ref_tokens = torch.full((batch, width), REF_PAD, dtype=torch.long, device=device)
    ref_costs = torch.full(
        (batch, states, width), math.inf, dtype=first.ref_costs.dtype, device=device
    )
    other = torch.zeros(batch, states, dtype=first.other_cost.dtype, device=device)
    eos = torch.zeros_like(other)
    valid = torch.zeros(batch, states, dtype=torch.bool, device=device)
    for rows, labels in labelled:
        if labels.num_states != states:  # every part shares the batch's prefix width
            raise SeqilError(f"parts with {labels.num_states} and {states} states")
        rows = rows.to(device)
        m = labels.ref_tokens.shape[1]
        ref_tokens[rows, :m] = labels.ref_tokens
        ref_costs[rows, :, :m] = labels.ref_costs
        other[rows] = labels.other_cost
        eos[rows] = labels.eos_cost
        valid[rows] = labels.valid
    return OracleLabels(
        ref_tokens=ref_tokens,
        ref_costs=ref_costs,
        other_cost=other,
        eos_cost=eos,
        valid=valid,
        eos_id=first.eos_id,
        stop_on_tie=first.stop_on_tie,
    )


class RoutedCursor(ExpertCursor):
    """Sub-cursors over disjoint row sets, advanced and read as one batch."""

    def __init__(
        self, parts: list[tuple[torch.Tensor, ExpertCursor]], batch: int, eos_id: int
    ) -> None:
        self.parts = parts
        self.batch = batch
        self.eos_id = eos_id

    def advance(self, tokens: torch.Tensor, active: torch.Tensor | None = None) -> None:
        for rows, cursor in self.parts:
            rows = rows.to(tokens.device)
            cursor.advance(tokens[rows], None if active is None else active[rows])

    def actions(self) -> torch.Tensor:
        out: Any = None
        for rows, cursor in self.parts:
            actions = cursor.actions()
            if out is None:
                out = torch.full((self.batch,), self.eos_id, dtype=torch.long,
                                 device=actions.device)  # fmt: skip
            out[rows.to(actions.device)] = actions
        return out if out is not None else torch.zeros(0, dtype=torch.long)
