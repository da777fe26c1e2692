"""Hard labels break ties towards stopping (issue 10: ROUGE-L summaries grew too long).

``OracleLabels.targets`` is the hard target of DAgger / AggreVaTe / scheduled sampling and,
through ``expert_cursor``, the roll-in expert π*. When stopping is exactly as good as the best
continuation, an exact oracle's label must be EOS: continuing cannot do better, and a label
that never stops on a tie teaches the learner to run on.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from seqil.oracles import OracleLabels, get_oracle
from seqil.oracles.base import LabelCursor

EOS = 0


def _state_target(name: str, prefix: list[int], reference: list[int]) -> int:
    oracle = get_oracle(name, EOS)
    labels = oracle.label(
        torch.tensor([prefix], dtype=torch.long),
        torch.tensor([len(prefix)]),
        torch.tensor([reference], dtype=torch.long),
        torch.tensor([len(reference)]),
    )
    return int(labels.targets(ignore_index=-1)[0, len(prefix)])


def test_rouge_l_stops_when_stopping_ties_the_best_continuation() -> None:
    """Prefix [5, 2, 3] against y* = [1, 2, 3] (β = 1, F = 2·LCS / (n + m)).

    Stop now: LCS([5, 2, 3], y*) = 2, n = 3, m = 3 → F = 4/6 = 2/3.
    Best continuation: append all of y* (k = 0): [5, 2, 3, 1, 2, 3] has LCS 3, n = 6
    → F = 6/9 = 2/3, so Q*(EOS) = Q*(1) = 1/3 and the hard label must be EOS.
    Any other token is at best wasted before the whole of y*: LCS 3, n = 7 → F = 6/10, Q* = 0.4.
    """
    oracle = get_oracle("rouge_l", EOS)
    prefix, reference = [5, 2, 3], [1, 2, 3]
    assert oracle.cost_to_go(prefix, reference, [EOS, 1, 2, 3, 9]) == pytest.approx(
        [1 / 3, 1 / 3, 0.4, 0.4, 0.4]
    )
    assert oracle.optimal_actions(prefix, reference) == {EOS, 1}
    assert _state_target("rouge_l", prefix, reference) == EOS
    # The roll-in expert π* (LabelCursor is rouge_l's cursor) stops there too.
    cursor = oracle.expert_cursor(torch.tensor([reference]), torch.tensor([3]))
    for token in prefix:
        cursor.advance(torch.tensor([token]))
    assert cursor.actions().tolist() == [EOS]


def test_rouge_l_still_continues_when_continuing_is_strictly_better() -> None:
    # [2] vs [1, 2, 3]: stop F = 2/4; 3 (k = 2) reaches [2, 3]: F = 4/5; 1 (k = 0) reaches
    # [2, 1, 2, 3]: F = 6/7, the unique best.
    assert _state_target("rouge_l", [2], [1, 2, 3]) == 1
    assert _state_target("rouge_l", [], [1, 2, 3]) == 1


def test_edit_distance_three_way_tie_stops() -> None:
    # [1, 3] vs [1, 2, 3]: {2, 3, EOS} all cost 1 (test_hand_values); stopping is shortest.
    assert _state_target("edit_distance", [1, 3], [1, 2, 3]) == EOS


@pytest.mark.parametrize("name", ["rouge_l", "rouge_1", "edit_distance"])
def test_exact_oracles_label_eos_whenever_eos_is_optimal(name: str) -> None:
    """Every state of every prefix over {1, 2, 3, 4} of length ≤ 3, references ≤ 3 tokens."""
    oracle = get_oracle(name, EOS)
    refs = [list(r) for m in range(4) for r in itertools.product([1, 2, 3], repeat=m)]
    prefixes = [list(p) for p in itertools.product([1, 2, 3, 4], repeat=3)]
    rows = [(p, r) for p in prefixes for r in refs]
    prefix_t = torch.tensor([p for p, _ in rows])
    ref_t = torch.full((len(rows), 3), 7)
    for b, (_, r) in enumerate(rows):
        ref_t[b, : len(r)] = torch.tensor(r, dtype=torch.long)
    labels = oracle.label(
        prefix_t, torch.full((len(rows),), 3), ref_t, torch.tensor([len(r) for _, r in rows])
    )
    mask = labels.optimal_mask(8)
    targets = labels.targets(ignore_index=-1)
    eos_optimal = mask[..., EOS]
    assert bool((targets[eos_optimal] == EOS).all())
    # Elsewhere the label is an optimal token (or -1 when only outsiders are optimal).
    chosen = targets[~eos_optimal & labels.valid]
    picked = mask[~eos_optimal & labels.valid].gather(1, chosen.clamp(min=0)[:, None])
    assert bool((picked.squeeze(1) | (chosen < 0)).all())
    assert int(eos_optimal.sum()) > 0 and int((~eos_optimal & labels.valid).sum()) > 0


@pytest.mark.parametrize("name", ["hamming", "kendall_tau"])
def test_hamming_and_kendall_never_tie_eos_with_a_token(name: str) -> None:
    """Their optimal action is unique (module docstrings), so the tie rule cannot change them."""
    oracle = get_oracle(name, EOS)
    for m in range(4):
        for ref in itertools.product([1, 2, 3], repeat=m):
            for p in range(4):
                for prefix in itertools.product([1, 2, 3, 4], repeat=p):
                    best = oracle.optimal_actions(list(prefix), list(ref))
                    assert len(best) == 1, (prefix, ref, best)


def test_approximate_oracles_prefer_the_continuation_on_a_tie() -> None:
    """Q̃ ≥ Q* for best-suffix oracles while Q̃(EOS) is exact: a tie means continuing is at
    least as good, possibly better, so their labels keep continuing."""
    assert (
        get_oracle("bleu", EOS)
        .label(torch.tensor([[1]]), torch.tensor([1]), torch.tensor([[1]]), torch.tensor([1]))
        .stop_on_tie
        is False
    )
    assert (
        get_oracle("rouge_l", EOS)
        .label(torch.tensor([[1]]), torch.tensor([1]), torch.tensor([[1]]), torch.tensor([1]))
        .stop_on_tie
        is True
    )
    inf = math.inf
    fields = {
        "ref_tokens": torch.tensor([[4, 5]]),
        "ref_costs": torch.tensor([[[1.0, 0.5], [2.0, inf]]], dtype=torch.float64),
        "other_cost": torch.tensor([[2.0, 3.0]], dtype=torch.float64),
        "eos_cost": torch.tensor([[0.5, 2.5]], dtype=torch.float64),
        "valid": torch.tensor([[True, True]]),
        "eos_id": EOS,
    }
    assert OracleLabels(**fields).targets(ignore_index=-1).tolist() == [[EOS, 4]]
    assert OracleLabels(**fields, stop_on_tie=False).targets(ignore_index=-1).tolist() == [[5, 4]]


def test_label_cursor_agrees_with_targets_on_ties() -> None:
    oracle = get_oracle("edit_distance", EOS)
    cursor = LabelCursor(oracle, torch.tensor([[1, 2, 3]]), torch.tensor([3]))
    cursor.advance(torch.tensor([1]))
    cursor.advance(torch.tensor([3]))
    assert cursor.actions().tolist() == [EOS]
