"""benchmarks/descramble_pointer.py: the pointer's allowed positions and target sets, its
reduction to the bag softmax, and greedy decoding that emits a permutation of the bag."""

from __future__ import annotations

import itertools

import pytest
import torch

from tests.conftest import load_script

PAD, EOS = 0, 1


@pytest.fixture(scope="module")
def script():
    return load_script("benchmarks/descramble_pointer.py")


def test_allowed_positions_and_target_sets_follow_the_unused_bag(script) -> None:
    """Bag [5, 7, 5] (a duplicate), target [5, 5, 7]: at each step the allowed positions are
    the unused ones (first-match alignment) and the target set every unused position holding
    the target word; once the bag is empty only the EOS position (3)."""
    batch = script.batch_tensors([([5, 7, 5], [5, 5, 7])], PAD, EOS)
    assert batch["src"].tolist() == [[5, 7, 5, EOS]]
    assert batch["tgt"].tolist() == [[5, 5, 7, EOS]]
    assert batch["pos"].tolist() == [[0, 2, 1, 3]]
    allowed = batch["allowed"][0].int().tolist()
    targets = batch["target_set"][0].int().tolist()
    assert allowed == [[1, 1, 1, 0], [0, 1, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]
    assert targets == [[1, 0, 1, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]


def test_the_pointer_without_its_bilinear_term_is_the_bag_softmax(script) -> None:
    """With W_q = 0 each position scores its word's tied logit, so on bags of distinct
    words the pointer's likelihood equals the bag policy's word softmax over the unused
    words: the two losses agree on the same weights. (With a repeated word the pointer
    weights it by its count, p(v) ∝ c_v·e^{s_v}; the bag softmax counts it once.)"""
    torch.manual_seed(0)
    rows = [([5, 7, 3, 9], [9, 5, 7, 3]), ([4, 6], [6, 4])]
    batch = script.batch_tensors(rows, PAD, EOS)
    bag = script.Policy("bag", 12, PAD, EOS, 16)
    pointer = script.Policy("pointer", 12, PAD, EOS, 16)
    pointer.model.load_state_dict(bag.model.state_dict())
    torch.nn.init.zeros_(pointer.query.weight)
    bag.train(False)
    pointer.train(False)
    assert float(script.loss(pointer, batch).detach()) == pytest.approx(
        float(script.loss(bag, batch).detach()),
        abs=1e-5,
    )


def test_greedy_decoding_emits_a_permutation_of_each_bag(script) -> None:
    torch.manual_seed(0)
    rows = [([5, 7, 5, 9], [9, 5, 7, 5]), ([4, 6], [6, 4]), ([8], [8])]
    batch = script.batch_tensors(rows, PAD, EOS)
    for variant in script.VARIANTS:
        policy = script.Policy(variant, 12, PAD, EOS, 16)
        policy.train(False)
        outputs = script.greedy(policy, batch, EOS)
        assert [sorted(o) for o in outputs] == [sorted(s) for s, _ in rows], variant


def test_the_first_unused_position_aligns_each_target_word(script) -> None:
    for source in itertools.permutations([3, 3, 4]):
        align = script._align(list(source), [3, 4, 3])
        assert sorted(align) == [0, 1, 2]
        assert [source[i] for i in align] == [3, 4, 3]
