"""The routed oracle labels every row with its own task's oracle, and nothing else."""

from __future__ import annotations

import math

import pytest
import torch

from seqil.errors import SeqilError
from seqil.oracles import get_oracle
from seqil.oracles.routed import RoutedOracle

EOS = 1


def _route(sources: torch.Tensor) -> torch.Tensor:
    """Task = the first source token minus 100 (the prefix ids 100, 101, 102)."""
    return sources[:, 0] - 100


def _batch(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    batch, width, steps = 24, 7, 9
    references = torch.randint(2, 6, (batch, width), generator=generator)
    ref_lengths = torch.randint(0, width + 1, (batch,), generator=generator)
    prefixes = torch.randint(2, 7, (batch, steps), generator=generator)
    lengths = torch.randint(0, steps + 1, (batch,), generator=generator)
    tasks = torch.randint(0, 3, (batch,), generator=generator)
    sources = torch.cat([100 + tasks[:, None], references], dim=1)
    return prefixes, lengths, references, ref_lengths, tasks, sources


@pytest.fixture
def routed() -> RoutedOracle:
    oracles = [get_oracle("hamming", eos_id=EOS), get_oracle("kendall_tau", eos_id=EOS),
               get_oracle("span", eos_id=EOS, tags={2: "O", 3: "B-X", 4: "I-X"})]  # fmt: skip
    return RoutedOracle(oracles, _route, ["tag", "order", "spans"])


def test_each_row_gets_its_own_tasks_labels(routed: RoutedOracle) -> None:
    prefixes, lengths, references, ref_lengths, tasks, sources = _batch()
    merged = routed.label(prefixes, lengths, references, ref_lengths, sources=sources)
    for task, oracle in enumerate(routed.oracles):
        rows = (tasks == task).nonzero().flatten()
        own = oracle.label(prefixes[rows], lengths[rows], references[rows], ref_lengths[rows])
        m = own.ref_tokens.shape[1]
        assert torch.equal(merged.ref_tokens[rows, :m], own.ref_tokens)
        assert torch.equal(merged.ref_costs[rows, :, :m], own.ref_costs)
        assert torch.equal(merged.other_cost[rows], own.other_cost)
        assert torch.equal(merged.eos_cost[rows], own.eos_cost)
        assert torch.equal(merged.valid[rows], own.valid)
        assert torch.equal(merged.targets()[rows], own.targets())
        # Columns beyond this task's width are padding: never a token, never a cost.
        assert (merged.ref_tokens[rows, m:] == -1).all()
        assert (merged.ref_costs[rows, :, m:] == math.inf).all()
    # The tasks really differ here (else routing could not be told from no routing).
    hamming = routed.oracles[0].label(prefixes, lengths, references, ref_lengths)
    assert not torch.equal(hamming.targets(), merged.targets())


def test_the_expert_cursor_follows_each_rows_task(routed: RoutedOracle) -> None:
    prefixes, lengths, references, ref_lengths, tasks, sources = _batch(1)
    expected = routed.label(prefixes, lengths, references, ref_lengths, sources=sources)
    targets = expected.targets(ignore_index=-1)
    cursor = routed.expert_cursor(references, ref_lengths, sources=sources)
    for t in range(prefixes.shape[1] + 1):
        live = t <= lengths
        want = torch.where(targets[:, t] < 0, EOS, targets[:, t])
        assert torch.equal(cursor.actions()[live], want[live]), t
        if t < prefixes.shape[1]:
            cursor.advance(prefixes[:, t], t < lengths)


def test_without_sources_it_refuses(routed: RoutedOracle) -> None:
    prefixes, lengths, references, ref_lengths, _, _ = _batch()
    with pytest.raises(SeqilError, match="needs the rows' sources"):
        routed.label(prefixes, lengths, references, ref_lengths)
    with pytest.raises(SeqilError, match="cannot score one output without its task"):
        routed.loss([2, 3], [2, 3])


def test_exact_and_approximate_oracles_do_not_mix_in_one_batch() -> None:
    routed = RoutedOracle(
        [get_oracle("hamming", eos_id=EOS), get_oracle("bleu", eos_id=EOS)], _route, ["a", "b"]
    )
    prefixes, lengths, references, ref_lengths, tasks, sources = _batch()
    sources[:, 0] = 100 + (tasks % 2)
    with pytest.raises(SeqilError, match="per task"):
        routed.label(prefixes, lengths, references, ref_lengths, sources=sources)
    sources[:, 0] = 101  # one task alone is fine
    alone = routed.label(prefixes, lengths, references, ref_lengths, sources=sources)
    bleu = routed.oracles[1].label(prefixes, lengths, references, ref_lengths)
    assert torch.equal(alone.targets(), bleu.targets())
