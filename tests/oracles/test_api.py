"""Registry, input validation and the OracleLabels helpers."""

from __future__ import annotations

import math

import pytest
import torch

from seqil.errors import SeqilError, UnknownNameError
from seqil.oracles import Oracle, OracleLabels, get_oracle, list_oracles

ALL = ["bleu", "edit_distance", "gleu", "hamming", "kendall_tau", "rouge_1", "rouge_2", "rouge_l"]
# Oracles that need options to exist (their tests are in their own files).
WITH_OPTIONS = {"span": {"tags": {2: "O", 3: "B-x", 4: "I-x"}}}
REGISTERED = sorted([*ALL, *WITH_OPTIONS])


def test_registry() -> None:
    assert list_oracles() == REGISTERED
    for name in REGISTERED:
        oracle = get_oracle(name, 1, **WITH_OPTIONS.get(name, {}))
        assert isinstance(oracle, Oracle)
        assert oracle.name == name
        assert oracle.eos_id == 1
        assert oracle.exact is (name not in {"bleu", "gleu", "rouge_2"})


def test_unknown_name_lists_known_names() -> None:
    with pytest.raises(UnknownNameError) as info:
        get_oracle("nope", 1)
    assert info.value.kind == "oracle"
    assert info.value.known == REGISTERED
    message = str(info.value)
    assert "nope" in message and all(name in message for name in REGISTERED)


@pytest.mark.parametrize(
    ("name", "options", "match"),
    [
        ("hamming", {"beta": 2.0}, "does not take option"),
        ("rouge_l", {"variant": "f"}, "takes: beta"),
        ("rouge_l", {"beta": 0}, "beta"),
        ("rouge_l", {"beta": float("nan")}, "beta"),
        ("rouge_1", {"variant": "precision"}, "variant"),
        ("rouge_1", {"variant": "recall", "beta": 2.0}, "beta"),
    ],
)
def test_bad_options(name: str, options: dict, match: str) -> None:
    with pytest.raises(SeqilError, match=match):
        get_oracle(name, 1, **options)


@pytest.mark.parametrize("eos_id", [-1, 1.5, "1", None])
def test_bad_eos_id(eos_id: object) -> None:
    with pytest.raises(SeqilError, match="eos_id"):
        get_oracle("hamming", eos_id)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", REGISTERED)
def test_per_example_input_errors(name: str) -> None:
    oracle = get_oracle(name, 1, **WITH_OPTIONS.get(name, {}))
    with pytest.raises(SeqilError, match="prefix contains EOS"):
        oracle.cost_to_go([2, 1], [2, 3], [2])
    with pytest.raises(SeqilError, match="prefix contains EOS"):
        oracle.optimal_actions([1], [2, 3])
    with pytest.raises(SeqilError, match="reference contains EOS"):
        oracle.optimal_actions([2], [2, 1, 3])
    with pytest.raises(SeqilError, match="hypothesis contains EOS"):
        oracle.loss([2, 1, 3], [2, 3])
    with pytest.raises(SeqilError, match="non-negative"):
        oracle.loss([-3], [2])
    with pytest.raises(SeqilError, match="candidate"):
        oracle.cost_to_go([2], [2], [-1])
    with pytest.raises(SeqilError, match="string"):
        oracle.loss("ab", [2])  # type: ignore[arg-type]
    with pytest.raises(SeqilError, match="prefixes"):
        oracle.optimal_actions_batch([[2]], [])
    # A single trailing EOS is stripped from hypotheses and references.
    assert oracle.loss([2, 3, 1], [2, 3, 1]) == oracle.loss([2, 3], [2, 3])
    assert oracle.optimal_actions([2], [2, 3, 1]) == oracle.optimal_actions([2], [2, 3])
    # Tensors are accepted as sequences.
    assert oracle.loss(torch.tensor([2, 3]), torch.tensor([2, 3])) == 0.0


def _label(
    oracle: Oracle, prefixes: list[list[int]], refs: list[list[int]], pad: int = 0
) -> OracleLabels:
    steps = max(map(len, prefixes))
    width = max(map(len, refs))
    p = torch.full((len(prefixes), steps), pad)
    r = torch.full((len(refs), width), pad)
    for b, row in enumerate(prefixes):
        p[b, : len(row)] = torch.tensor(row)
    for b, row in enumerate(refs):
        r[b, : len(row)] = torch.tensor(row)
    lengths = torch.tensor(list(map(len, prefixes)))
    return oracle.label(p, lengths, r, torch.tensor(list(map(len, refs))))


def test_label_input_errors() -> None:
    oracle = get_oracle("edit_distance", 1)
    p, lengths = torch.tensor([[2, 3]]), torch.tensor([2])
    with pytest.raises(SeqilError, match="torch tensor"):
        oracle.label([[2, 3]], lengths, p, lengths)  # type: ignore[arg-type]
    with pytest.raises(SeqilError, match="integer tensor"):
        oracle.label(p.float(), lengths, p, lengths)
    with pytest.raises(SeqilError, match="2-D"):
        oracle.label(p[0], lengths, p, lengths)
    with pytest.raises(SeqilError, match="prefix_lengths must have shape"):
        oracle.label(p, torch.tensor([2, 2]), p, lengths)
    with pytest.raises(SeqilError, match="prefix_lengths must lie"):
        oracle.label(p, torch.tensor([3]), p, lengths)
    with pytest.raises(SeqilError, match="reference_lengths must lie"):
        oracle.label(p, lengths, p, torch.tensor([-1]))
    with pytest.raises(SeqilError, match="negative token"):
        oracle.label(torch.tensor([[-5, 2]]), lengths, p, lengths)
    with pytest.raises(SeqilError, match="reference 0 contains EOS"):
        oracle.label(p, lengths, torch.tensor([[1, 2]]), lengths)
    # Negative padding outside the lengths is fine.
    labels = oracle.label(torch.tensor([[2, -100]]), torch.tensor([1]), p, lengths)
    assert labels.valid.tolist() == [[True, True, False]]


def test_finished_rollin_and_eos_inside() -> None:
    """States after an EOS are invalid; a trailing EOS of the reference is dropped."""
    oracle = get_oracle("hamming", 1)
    labels = _label(oracle, [[2, 3, 1, 4], [2, 1, 2, 2]], [[2, 3, 1], [2, 3]], pad=1)
    # Row 0: [2, 3, EOS, 4] — state 3 (= [2, 3, EOS]) and later come after the EOS.
    assert labels.valid.tolist() == [
        [True, True, True, False, False],
        [True, True, False, False, False],
    ]
    assert labels.ref_tokens.tolist() == [[2, 3, -1], [2, 3, -1]]
    assert labels.targets().tolist() == [[2, 3, 1, -100, -100], [2, 3, -100, -100, -100]]
    # Invalid states hold finite zeros; padding positions +inf.
    assert labels.eos_cost[0, 4] == 0 and labels.ref_costs[0, 4, 0] == 0
    assert math.isinf(labels.ref_costs[0, 0, 2])


def test_dense_optimal_mask_targets_cost_of() -> None:
    oracle = get_oracle("edit_distance", 0)
    labels = _label(oracle, [[1, 3]], [[1, 2, 3]])
    # State 2 is the three-way tie of test_hand_values: {2, 3, EOS} cost 1, the rest 2.
    dense = labels.dense(6)
    assert dense.shape == (1, 3, 6)
    assert dense[0, 2].tolist() == [1.0, 2.0, 1.0, 1.0, 2.0, 2.0]
    assert labels.optimal_mask(6)[0, 2].tolist() == [True, False, True, True, False, False]
    # State 1: earliest optimal reference position; state 2: the tie includes EOS, so stop.
    assert labels.targets().tolist() == [[1, 2, 0]]
    assert labels.min_cost().tolist() == [[0.0, 0.0, 1.0]]
    actions = torch.tensor([[1, 5, 0]])
    # State 1 = [1]: D = [1, 0, 1, 2], m_t = 0, so the outsider 5 costs m_t + 1 = 1.
    assert labels.cost_of(actions).tolist() == [[0.0, 1.0, 1.0]]
    assert labels.is_optimal(actions).tolist() == [[True, False, True]]
    assert labels.dense(6, dtype=torch.float32).dtype == torch.float32
    with pytest.raises(SeqilError, match="outside vocab_size"):
        labels.dense(3)
    with pytest.raises(SeqilError, match="eos_id"):
        get_oracle("edit_distance", 7).label(
            torch.tensor([[1]]), torch.tensor([1]), torch.tensor([[1]]), torch.tensor([1])
        ).dense(5)
    with pytest.raises(SeqilError, match="actions has shape"):
        labels.cost_of(torch.tensor([1, 2, 3]))


def test_targets_fall_back_to_eos_then_ignore_index() -> None:
    inf = math.inf
    labels = OracleLabels(
        ref_tokens=torch.tensor([[4, 5, -1]]),
        ref_costs=torch.tensor([[[0.0, 0.0, inf], [2.0, 2.0, inf], [2.0, 1.0, inf], [3, 3, inf]]]),
        other_cost=torch.tensor([[1.0, 2.0, 1.0, 0.0]]),
        eos_cost=torch.tensor([[1.0, 0.5, 3.0, 3.0]]),
        valid=torch.tensor([[True, True, True, True]]),
        eos_id=0,
    )
    # t=0 tie → earliest position (4); t=1 EOS; t=2 token 5 ties with "other" → 5; t=3 only
    # an outside token is optimal → ignore_index.
    assert labels.targets(ignore_index=-1).tolist() == [[4, 0, 5, -1]]
    assert labels.optimal_mask(7)[0, 3].tolist() == [False, True, True, True, False, False, True]


def test_oracle_labels_validates_shapes() -> None:
    good = {
        "ref_tokens": torch.zeros(2, 3, dtype=torch.long),
        "ref_costs": torch.zeros(2, 4, 3),
        "other_cost": torch.zeros(2, 4),
        "eos_cost": torch.zeros(2, 4),
        "valid": torch.ones(2, 4, dtype=torch.bool),
        "eos_id": 1,
    }
    OracleLabels(**good)
    for field, value, match in [
        ("ref_tokens", torch.zeros(2, 3), "LongTensor"),
        ("ref_costs", torch.zeros(2, 4, 2), "ref_costs has shape"),
        ("ref_costs", torch.zeros(2, 4, 3, dtype=torch.long), "float"),
        ("other_cost", torch.zeros(2, 5), "other_cost has shape"),
        ("eos_cost", torch.zeros(2, 4, dtype=torch.long), "float"),
        ("valid", torch.ones(2, 4), "BoolTensor"),
        ("eos_id", -1, "eos_id"),
    ]:
        with pytest.raises(SeqilError, match=match):
            OracleLabels(**{**good, field: value})
