"""The batched token MDP, checked against hand-computed Hamming losses."""

from __future__ import annotations

import pytest
import torch

from seqil.errors import SeqilError
from seqil.mdp import TokenMDP
from seqil.oracles import get_oracle

PAD, EOS, V = 0, 1, 8


def _mdp(shaping: bool = False, max_length: int = 6) -> TokenMDP:
    return TokenMDP(
        get_oracle("hamming", eos_id=EOS),
        eos_id=EOS,
        pad_id=PAD,
        max_length=max_length,
        vocab_size=V,
        shaping=shaping,
    )


SOURCE = torch.tensor([[5, 6, 7, EOS], [4, 4, EOS, PAD]])
REFS = torch.tensor([[3, 4, 5], [6, 7, PAD]])


def _run(mdp: TokenMDP, actions: list[list[int]]) -> list[torch.Tensor]:
    mdp.reset(SOURCE, REFS)
    rewards = []
    for column in zip(*actions, strict=True):
        rewards.append(mdp.step(torch.tensor(column)).reward)
    return rewards


def test_expert_reaches_zero_loss_and_stops() -> None:
    mdp = _mdp()
    mdp.reset(SOURCE, REFS)
    total = torch.zeros(2)
    while not mdp._state.done.all():  # noqa: SLF001
        result = mdp.step(mdp.expert_actions())
        total += result.reward
    assert total.tolist() == [0.0, 0.0]
    assert mdp._state.lengths.tolist() == [4, 3]  # noqa: SLF001  (three / two tags + EOS)


def test_terminal_reward_is_minus_hamming_loss() -> None:
    # Row 0 emits 3 2 5 EOS: one substitution -> -1.  Row 1 emits 6 EOS: one missing -> -1;
    # its later actions are ignored.
    rewards = _run(_mdp(), [[3, 2, 5, EOS], [6, EOS, 7, 7]])
    assert [r.tolist() for r in rewards] == [[0, 0], [0, -1], [0, 0], [-1, 0]]


def test_truncation_at_max_length() -> None:
    mdp = _mdp(max_length=2)
    mdp.reset(SOURCE, REFS)
    mdp.step(torch.tensor([3, 6]))
    result = mdp.step(torch.tensor([4, 7]))
    assert result.truncated.tolist() == [True, True]
    assert result.terminated.tolist() == [False, False]
    # Row 0 stopped one tag short (-1); row 1 is exactly right (0).
    assert result.reward.tolist() == [-1.0, 0.0]


def test_shaped_rewards_telescope_to_terminal_reward() -> None:
    actions = [[3, 2, 5, 5, EOS], [2, 7, 7, EOS, 3]]
    shaped = torch.stack(_run(_mdp(shaping=True), actions), dim=1)
    terminal = torch.stack(_run(_mdp(), actions), dim=1)
    empty_loss = torch.tensor([3.0, 2.0])  # loss of stopping at once = reference length
    assert torch.allclose(shaped.sum(1), terminal.sum(1) + empty_loss)


@pytest.mark.parametrize("shaping", [False, True])
def test_episode_rewards_equal_stepwise_rewards(shaping: bool) -> None:
    mdp = _mdp(shaping=shaping)
    stepwise = torch.stack(_run(mdp, [[3, 2, 5, 5, EOS], [2, 7, 7, EOS, 3]]), dim=1)
    assert torch.allclose(mdp.episode_rewards(), stepwise)


def test_optimal_and_allowed_actions() -> None:
    mdp = _mdp()
    mdp.reset(SOURCE, REFS)
    mdp.step(torch.tensor([2, 6]))
    optimal = mdp.optimal_actions()
    assert optimal[0].nonzero().flatten().tolist() == [4]
    assert optimal[1].nonzero().flatten().tolist() == [7]
    allowed = mdp.allowed_actions()
    assert not allowed[:, PAD].any() and allowed[:, EOS].all()


def test_bad_input() -> None:
    mdp = _mdp()
    with pytest.raises(SeqilError, match="reset"):
        mdp.step(torch.tensor([1, 1]))
    mdp.reset(SOURCE, REFS)
    with pytest.raises(SeqilError, match=r"\[B=2\]"):
        mdp.step(torch.tensor([1]))
    with pytest.raises(SeqilError, match="lie in"):
        mdp.step(torch.tensor([V, 1]))
