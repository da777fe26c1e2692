"""The gymnasium environments: registration, env_checker, vector envs, expert roll-outs."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import seqil  # noqa: F401  (registers the environments)
from seqil.errors import SeqilError
from seqil.mdp import ENVIRONMENTS

ENV_IDS = sorted(ENVIRONMENTS)


@pytest.fixture(scope="module", params=ENV_IDS)
def env(request: pytest.FixtureRequest) -> gymnasium.Env:
    env = gymnasium.make(request.param, split="validation")
    yield env
    env.close()


def test_registered_on_import() -> None:
    for env_id in ENV_IDS:
        assert env_id in gymnasium.registry


def test_passes_env_checker(env: gymnasium.Env) -> None:
    check_env(env.unwrapped, skip_render_check=True)


def test_expert_rollout_reaches_zero_loss(env: gymnasium.Env) -> None:
    for index in range(3):
        obs, info = env.reset(options={"index": index})
        done, total, steps = False, 0.0, 0
        while not done:
            assert obs["prefix"].dtype == np.int64 and obs["lengths"][1] == steps
            assert info["action_mask"].shape == (env.action_space.n,)
            assert info["optimal_actions"].size >= 1
            obs, reward, terminated, truncated, info = env.step(info["optimal_actions"][0])
            total += reward
            done = terminated or truncated
            steps += 1
        assert terminated and info["loss"] == 0.0 and total == 0.0
        base = env.unwrapped
        assert info["prediction"] == base.task.decode(base.reference, base.tokenizer)


def test_the_prediction_keeps_unknown_words_as_one_word() -> None:
    """The metrics' rule for <unk> (seqil.metrics.text.UNK_TEXT) holds in roll-outs too: the
    expert's prediction has one word per reference token; `seqil rollout` used to drop them."""
    env = gymnasium.make("seqil/Descramble-v0", split="validation")
    base = env.unwrapped
    unk = base.tokenizer.unk_token_id
    index = next(i for i in range(len(base.dataset)) if unk in base._references[i])
    _, info = env.reset(options={"index": index})
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(info["optimal_actions"][0])
        done = terminated or truncated
    assert "<unk>" in info["prediction"].split()
    assert len(info["prediction"].split()) == len(base.reference)
    env.close()


def test_wrong_action_costs(env: gymnasium.Env) -> None:
    _, info = env.reset(options={"index": 0})
    wrong = next(
        a for a in range(3, env.action_space.n) if a not in set(info["optimal_actions"].tolist())
    )
    _, reward, terminated, truncated, info = env.step(wrong)
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(info["optimal_actions"][0])
    assert info["loss"] > 0 and reward == -info["loss"]


def test_sync_vector_env() -> None:
    vec = gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make("seqil/NER-v0", split="validation") for _ in range(2)]
    )
    obs, _ = vec.reset(seed=0)
    assert obs["source"].shape[0] == 2
    for _ in range(3):
        obs, rewards, terminated, truncated, _ = vec.step(vec.action_space.sample())
        assert rewards.shape == (2,)
    vec.close()


@pytest.mark.parametrize("shaping", [False, True])
def test_random_episodes_agree_with_the_task_and_oracle(env: gymnasium.Env, shaping: bool) -> None:
    """The environment's TokenMDP gives, at every step, what the task and the oracle say
    per example: the allowed actions, the optimal next tokens, the reward (−loss at the end,
    or shaped: Φ differences that sum to ℓ(∅) − ℓ(ŷ)) and the final loss."""
    import torch

    base = env.unwrapped
    shaped = type(base)(
        base.task.name, split="validation", tokenizer=base.tokenizer, shaping=shaping,
        max_target_length=8,
    )  # fmt: skip
    oracle = base.task.oracle(base.tokenizer)
    rng = np.random.default_rng(0)
    for index in range(4):
        obs, info = shaped.reset(options={"index": index})
        source = torch.tensor([base._sources[index]])  # noqa: SLF001
        reference, output, total, done = shaped.reference, [], 0.0, False
        while not done:
            expected_mask = base.task.action_mask(source, torch.tensor([output]).reshape(1, -1))
            assert np.array_equal(info["action_mask"], expected_mask[0].numpy().astype(np.int8))
            expected = sorted(oracle.optimal_actions(output, reference))
            assert info["optimal_actions"].tolist() == expected
            if rng.random() < 0.5:
                action = int(info["optimal_actions"][0])
            else:
                action = int(rng.choice(np.flatnonzero(info["action_mask"])))
            obs, reward, terminated, truncated, info = shaped.step(action)
            done = terminated or truncated
            if action != base.eos_id:
                output.append(action)
            assert obs["prefix"][: len(output)].tolist() == output
            assert obs["lengths"][1] == len(output)
            total += reward
            if not shaping and not done:
                assert reward == 0.0
        loss = oracle.loss(output, reference)
        assert info["loss"] == pytest.approx(loss, abs=1e-12)
        if shaping:
            assert total == pytest.approx(oracle.loss([], reference) - loss)
        else:
            assert reward == pytest.approx(-loss, abs=1e-12)
        assert terminated == (action == base.eos_id) and truncated == (not terminated)


def test_the_mask_is_advisory_unless_enforced() -> None:
    """By default a forbidden action is applied and charged; enforce_mask refuses it."""
    from seqil.errors import SeqilError

    for enforce in (False, True):
        env = gymnasium.make("seqil/NER-v0", split="validation", enforce_mask=enforce)
        _, info = env.reset(options={"index": 0})
        forbidden = int(np.flatnonzero(info["action_mask"] == 0)[-1])
        if enforce:
            with pytest.raises(SeqilError, match=rf"action {forbidden} .* is not allowed here"):
                env.step(forbidden)
            env.step(int(info["optimal_actions"][0]))  # an allowed one still steps
        else:
            _, _, terminated, truncated, info = env.step(forbidden)
            while not (terminated or truncated):
                _, _, terminated, truncated, info = env.step(info["optimal_actions"][0])
            assert info["loss"] > 0
        env.close()


def test_a_step_after_the_end_raises(env: gymnasium.Env) -> None:
    """It used to return terminated=False and go on (gymnasium: raise, or keep terminated)."""
    obs, info = env.reset(seed=3)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(int(info["optimal_actions"][0]))
        done = terminated or truncated
    with pytest.raises(SeqilError, match=r"after the episode ended.*reset\(\)"):
        env.step(0)
    obs, info = env.reset(seed=3)
    env.step(int(info["optimal_actions"][0]))  # a new episode steps again
    assert env.get_wrapper_attr("tokenizer") is env.unwrapped.tokenizer
