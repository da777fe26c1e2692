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


# ---------------------------------------------------------------------- dynamics only


def test_dynamics_only_episode_has_no_rewards() -> None:
    """Without references (a roll-in's use) the MDP steps the state and computes nothing
    else: no reward, and the expert queries say why they cannot answer."""
    mdp = TokenMDP(eos_id=EOS, pad_id=PAD, max_length=4, vocab_size=V)
    state = mdp.reset(SOURCE)
    assert not mdp.has_rewards and state.prefix.shape == (2, 0)
    first = mdp.step(torch.tensor([3, EOS]), check=False)
    assert first.reward is None
    assert first.terminated.tolist() == [False, True] and first.truncated.tolist() == [False] * 2
    second = mdp.step(torch.tensor([4, 5]), check=False)  # row 1 ignores its action
    assert second.state.prefix.tolist() == [[3, 4], [EOS, PAD]]
    assert second.state.lengths.tolist() == [2, 1]
    assert second.state.done.tolist() == [False, True]
    assert second.state.terminated.tolist() == [False, True]
    assert second.state.content_lengths().tolist() == [2, 0]
    for query in (mdp.expert_actions, mdp.optimal_actions, mdp.losses, mdp.episode_rewards):
        with pytest.raises(SeqilError, match="no references"):
            query()
    with pytest.raises(SeqilError, match="need an oracle"):
        mdp.reset(SOURCE, REFS)


def test_truncation_is_not_termination() -> None:
    mdp = TokenMDP(eos_id=EOS, pad_id=PAD, max_length=2, vocab_size=V)
    mdp.reset(SOURCE)
    mdp.step(torch.tensor([3, 4]), check=False)
    last = mdp.step(torch.tensor([EOS, 5]), check=False)
    assert last.terminated.tolist() == [True, False] and last.truncated.tolist() == [False, True]
    assert last.state.done.all() and last.state.terminated.tolist() == [True, False]
    assert last.state.content_lengths().tolist() == [1, 2]
    with pytest.raises(SeqilError, match="max_length"):
        mdp.step(torch.tensor([3, 3]), check=False)


def test_prefix_buffer_is_preallocated_and_snapshots_stay_valid() -> None:
    mdp = TokenMDP(eos_id=EOS, pad_id=PAD, max_length=5, vocab_size=V)
    states = [mdp.reset(SOURCE)]
    for column in ([3, 6], [EOS, 7], [5, 2]):
        states.append(mdp.step(torch.tensor(column), check=False).state)
    # Every prefix is a view of one [B, max_length] buffer: no copy per step.
    storage = states[0].prefix.untyped_storage().data_ptr()
    assert all(s.prefix.untyped_storage().data_ptr() == storage for s in states)
    assert states[0].prefix.untyped_storage().nbytes() == 2 * 5 * 8
    assert states[1].prefix.tolist() == [[3], [6]]  # earlier snapshots are untouched
    assert states[3].prefix.tolist() == [[3, EOS, PAD], [6, 7, 2]]


def test_step_without_check_skips_only_the_bound_check() -> None:
    mdp = TokenMDP(eos_id=EOS, pad_id=PAD, max_length=3, vocab_size=V)
    mdp.reset(SOURCE)
    with pytest.raises(SeqilError, match="lie in"):
        mdp.step(torch.tensor([V, 1]))
    assert mdp.step(torch.tensor([V, 1]), check=False).state.prefix.tolist() == [[V], [1]]
    with pytest.raises(SeqilError, match=r"\[B=2\]"):
        mdp.step(torch.tensor([1]), check=False)  # shapes are checked for free


def test_state_lives_on_the_source_device() -> None:
    """On the meta device (no data) any tensor made elsewhere would fail to combine."""
    mdp = TokenMDP(eos_id=EOS, pad_id=PAD, max_length=3, vocab_size=V)
    state = mdp.reset(SOURCE.to("meta"))
    state = mdp.step(torch.tensor([3, EOS], device="meta"), check=False).state
    tensors = (state.prefix, state.lengths, state.done, state.terminated)
    assert all(t.device.type == "meta" for t in tensors)
    assert mdp.allowed_actions().device.type == "meta"


@pytest.mark.parametrize("name", ["hamming", "kendall_tau", "rouge_l"])
def test_queries_agree_with_the_per_example_oracle(name: str) -> None:
    """optimal_actions(other=False), losses and the shaped rewards equal the oracle's
    per-example API (what the gymnasium environments used to compute themselves)."""
    oracle = get_oracle(name, eos_id=EOS)
    g = torch.Generator().manual_seed(0)
    batch, width = 16, 5
    refs = torch.randint(3, 7, (batch, width), generator=g)
    ref_lengths = torch.randint(0, width + 1, (batch,), generator=g)
    refs = torch.where(torch.arange(width) < ref_lengths[:, None], refs, PAD)
    mdp = TokenMDP(oracle, eos_id=EOS, pad_id=PAD, max_length=7, vocab_size=V, shaping=True)
    mdp.reset(torch.ones(batch, 1, dtype=torch.long), refs, ref_lengths)
    total = torch.zeros(batch, dtype=torch.float64)
    outputs: list[list[int]] = [[] for _ in range(batch)]
    for _ in range(7):
        optimal = mdp.optimal_actions(other=False)
        for b in range(batch):
            reference = refs[b, : int(ref_lengths[b])].tolist()
            expected = oracle.optimal_actions(outputs[b], reference)
            assert set(optimal[b].nonzero().flatten().tolist()) == expected, (b, outputs[b])
            assert mdp.optimal_actions()[b].logical_and(optimal[b]).equal(optimal[b])
        actions = torch.randint(3, 8, (batch,), generator=g)
        actions = torch.where(torch.rand(batch, generator=g) < 0.15, EOS, actions)
        done = mdp.state.done.clone()
        result = mdp.step(actions)
        total += result.reward
        for b in range(batch):
            if not done[b] and int(actions[b]) != EOS:
                outputs[b].append(int(actions[b]))
    losses = mdp.losses()
    for b in range(batch):
        reference = refs[b, : int(ref_lengths[b])].tolist()
        assert float(losses[b]) == pytest.approx(oracle.loss(outputs[b], reference), abs=1e-12)
        empty = oracle.loss([], reference)
        assert float(total[b]) == pytest.approx(empty - oracle.loss(outputs[b], reference))
