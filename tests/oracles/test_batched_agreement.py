"""The batched ``label()`` path agrees with the per-example reference path, for every oracle."""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from seqil.oracles import OracleLabels, StateCosts, get_oracle, list_oracles

ATOL = 1e-9
SETTINGS = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Small alphabets so repeated tokens and repeated n-grams (clipping) are common.
references = st.lists(st.integers(1, 4), max_size=7)
prefixes = st.lists(st.integers(1, 6), max_size=9)


# The span oracle needs its tag set and lists every tag, not the reference, as its cost
# tokens; tests/oracles/test_span.py checks its two paths the same way.
PLAIN = [name for name in list_oracles() if name != "span"]


def _oracles() -> list[tuple[str, dict]]:
    configs: list[tuple[str, dict]] = [(name, {}) for name in PLAIN]
    configs += [("rouge_l", {"beta": 1.7}), ("rouge_1", {"variant": "recall"})]
    return configs


CONFIGS = _oracles()
IDS = [name + "".join(f"-{k}={v}" for k, v in opts.items()) for name, opts in CONFIGS]


def _assert_state(
    labels: OracleLabels, b: int, t: int, expected: StateCosts, reference: list[int]
) -> None:
    for k, token in enumerate(reference):
        assert labels.ref_costs[b, t, k].item() == pytest.approx(expected.ref[token], abs=ATOL)
    assert labels.other_cost[b, t].item() == pytest.approx(expected.other, abs=ATOL)
    assert labels.eos_cost[b, t].item() == pytest.approx(expected.eos, abs=ATOL)


@pytest.mark.parametrize(("name", "options"), CONFIGS, ids=IDS)
@SETTINGS
@given(
    rows=st.lists(st.tuples(prefixes, references), min_size=1, max_size=4),
    pad=st.sampled_from([0, 1, -100, 9]),
    finished=st.lists(st.booleans(), min_size=4, max_size=4),
    ref_eos=st.booleans(),
)
def test_label_matches_label_python(
    name: str, options: dict, rows: list, pad: int, finished: list[bool], ref_eos: bool
) -> None:
    """All T + 1 states; any pad value; roll-ins that end in EOS; references with trailing EOS."""
    eos = 9
    oracle = get_oracle(name, eos, **options)
    rollins = [p + [eos] if done else p for (p, _), done in zip(rows, finished, strict=False)]
    refs = [r + [eos] if ref_eos else r for _, r in rows]
    steps = max(len(p) for p in rollins) + 1
    width = max(len(r) for r in refs) + 1
    prefix_tensor = torch.full((len(rows), steps), pad)
    ref_tensor = torch.full((len(rows), width), pad)
    for b, (p, r) in enumerate(zip(rollins, refs, strict=True)):
        prefix_tensor[b, : len(p)] = torch.tensor(p, dtype=torch.long)
        ref_tensor[b, : len(r)] = torch.tensor(r, dtype=torch.long)
    labels = oracle.label(
        prefix_tensor,
        torch.tensor([len(p) for p in rollins]),
        ref_tensor,
        torch.tensor([len(r) for r in refs]),
    )
    assert labels.ref_costs.dtype == torch.float64
    for b, (prefix, reference) in enumerate(rows):
        # Padding (and the stripped trailing EOS) is -1 with cost +inf.
        assert labels.ref_tokens[b, len(reference) :].eq(-1).all()
        assert labels.ref_tokens[b, : len(reference)].tolist() == reference
        assert torch.isinf(labels.ref_costs[b, :, len(reference) :]).all()
        expected_states = oracle.label_python(prefix, reference)
        for t in range(steps + 1):
            # The state after a finishing EOS (t = len + 1) and padding states are invalid.
            assert bool(labels.valid[b, t]) == (t <= len(prefix))
            if t <= len(prefix):
                _assert_state(labels, b, t, expected_states[t], reference)


@pytest.mark.parametrize(("name", "options"), CONFIGS, ids=IDS)
@SETTINGS
@given(rows=st.lists(st.tuples(prefixes, references), min_size=1, max_size=4))
def test_batch_wrappers_match_per_example(name: str, options: dict, rows: list) -> None:
    oracle = get_oracle(name, 0, **options)
    prefix_rows = [p for p, _ in rows]
    ref_rows = [r for _, r in rows]
    candidates = [[0, 1, 2, 3, 4, 5, 6, 7] for _ in rows]
    batched = oracle.cost_to_go_batch(prefix_rows, ref_rows, candidates)
    optimal = oracle.optimal_actions_batch(prefix_rows, ref_rows)
    for (prefix, reference), costs, actions in zip(rows, batched, optimal, strict=True):
        assert costs == pytest.approx(oracle.cost_to_go(prefix, reference, candidates[0]), abs=ATOL)
        assert actions == oracle.optimal_actions(prefix, reference)
        assert costs[0] == pytest.approx(oracle.loss(prefix, reference), abs=ATOL)  # EOS


@pytest.mark.parametrize("name", PLAIN)
def test_label_on_empty_shapes(name: str) -> None:
    """B = 0, T = 0 and M = 0 all work."""
    oracle = get_oracle(name, 1)
    empty = oracle.label(
        torch.zeros(0, 3, dtype=torch.long),
        torch.zeros(0, dtype=torch.long),
        torch.zeros(0, 2, dtype=torch.long),
        torch.zeros(0, dtype=torch.long),
    )
    assert empty.ref_costs.shape == (0, 4, 2)
    labels = oracle.label(
        torch.zeros(2, 0, dtype=torch.long),
        torch.zeros(2, dtype=torch.long),
        torch.zeros(2, 0, dtype=torch.long),
        torch.zeros(2, dtype=torch.long),
    )
    assert labels.ref_costs.shape == (2, 1, 0)
    # Empty prefix and empty reference: stopping is perfect, anything else is not.
    assert labels.eos_cost.tolist() == [[0.0], [0.0]]
    assert labels.targets().tolist() == [[1], [1]]
    assert oracle.optimal_actions_batch([], []) == []


@pytest.mark.slow
@pytest.mark.parametrize("name", PLAIN)
def test_label_matches_label_python_long(name: str) -> None:
    """A larger random batch (slow tier): lengths up to 40, vocabulary of 12."""
    generator = torch.Generator().manual_seed(0)
    oracle = get_oracle(name, 0)
    size, steps, width = 6, 40, 30
    prefix_tensor = torch.randint(1, 13, (size, steps), generator=generator)
    ref_tensor = torch.randint(1, 10, (size, width), generator=generator)
    prefix_lengths = torch.randint(0, steps + 1, (size,), generator=generator)
    ref_lengths = torch.randint(0, width + 1, (size,), generator=generator)
    labels = oracle.label(prefix_tensor, prefix_lengths, ref_tensor, ref_lengths)
    for b in range(size):
        prefix = prefix_tensor[b, : prefix_lengths[b]].tolist()
        reference = ref_tensor[b, : ref_lengths[b]].tolist()
        for t, expected in enumerate(oracle.label_python(prefix, reference)):
            _assert_state(labels, b, t, expected, reference)
