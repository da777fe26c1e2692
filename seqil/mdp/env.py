"""Gymnasium environments over a task's data: one example per episode.

``gymnasium.make("seqil/Descramble-v0")`` (or ``seqil/NER-v0``, ``seqil/Summarize-v0``)
builds the task, loads its data (the embedded default unless ``data=`` names a path or a hub
data set), trains a word-level tokenizer on the training split unless one is given, and
serves episodes of the token-level MDP (docs/design.md §2):

- observation: ``Dict(source, prefix, lengths)`` of int64 arrays — the source ids padded to
  ``max_source_length``, the actions so far padded to ``max_target_length``, and
  ``[source length, prefix length]``;
- action: ``Discrete(vocabulary size)``; EOS terminates, reaching ``max_target_length``
  truncates;
- reward: −ℓ(ŷ, y*) (the task oracle's loss) at the end, or potential-based shaping with
  ``shaping=True``;
- ``info``: ``optimal_actions`` (the oracle's optimal next tokens, sorted int64 array),
  ``action_mask`` (int8 [V], the task's allowed actions) and ``index`` (the example); at the
  end also ``loss`` and ``prediction`` (the decoded output).

The action mask is advisory by default, as in most gymnasium environments with an
``action_mask``: an action outside it is applied and charged by the loss (a policy that
ignores the mask runs to truncation with a large loss). ``enforce_mask=True`` refuses such
an action instead, with a ``SeqilError`` naming it. A step after the episode ended raises
(gymnasium's contract): call ``reset()``.

The environment's tokenizer (ids ↔ tokens) and task are attributes of the environment
itself: ``gymnasium.make`` wraps it, and gymnasium's wrappers do not forward attributes, so
read them as ``env.unwrapped.tokenizer`` / ``env.unwrapped.task`` (or
``env.get_wrapper_attr("tokenizer")``).

These environments are for inspection and for RL libraries that want a gymnasium API. Each
holds a ``TokenMDP`` (``seqil.mdp.batched``) of batch one for its state, rewards, optimal
actions and allowed actions (the task's constraint as ``TaskActions``), so it runs the same
dynamics as the learners' batched roll-ins (``seqil.mdp.rollin.roll_in``), which step a
reward-free ``TokenMDP`` themselves; the learners never step an environment, and label the
states they visit with the oracle in one batched call afterwards (``seqil.algorithms.collect``).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from seqil.errors import SeqilError


class SeqilEnv(gym.Env):
    """One task, one split, one example per episode.

    Args:
        task: ``ner``, ``descramble`` or ``summarize``.
        data: a local path or hub name; None for the task's embedded default.
        split: which split episodes are drawn from.
        tokenizer: a ``PreTrainedTokenizerFast``; trained on the training split if None.
        max_source_length / max_target_length: observation sizes (default: the task's).
        shaping: per-token potential-based rewards instead of a terminal reward.
        task_options: passed to ``get_task``.
        enforce_mask: refuse an action outside ``info["action_mask"]`` (default: apply it
            and let the loss charge it).
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        task: str,
        data: str | os.PathLike[str] | None = None,
        split: str = "train",
        tokenizer: Any = None,
        max_source_length: int | None = None,
        max_target_length: int | None = None,
        shaping: bool = False,
        render_mode: str | None = None,
        task_options: dict[str, Any] | None = None,
        enforce_mask: bool = False,
    ) -> None:
        import torch

        from seqil.tasks import get_task

        if render_mode not in (None, "ansi"):
            raise SeqilError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.render_mode = render_mode
        self.enforce_mask = bool(enforce_mask)
        self.task = get_task(task, **(task_options or {}))
        dataset = self.task.load(data, split=split)
        self.dataset = dataset
        if len(dataset) == 0:
            raise SeqilError(f"split {split!r} of {data or 'the default data'} is empty")
        if tokenizer is None:
            train = dataset if split == "train" else self.task.load(data, split="train")
            tokenizer = self.task.build_tokenizer(train)
        self.tokenizer = tokenizer
        self.vocab_size = len(tokenizer)
        self.eos_id = int(tokenizer.eos_token_id)
        self.pad_id = int(tokenizer.pad_token_id)
        self.max_source_length = max_source_length or self.task.max_source_length
        self.max_target_length = max_target_length or self.task.max_target_length
        encoded = self.task.encode(dataset, tokenizer)
        self._sources = [self._strip(ids)[: self.max_source_length] for ids in encoded["input_ids"]]
        # The reference is the target without its EOS; the oracle wants content tokens.
        self._references = [self._strip(ids, drop_eos=True) for ids in encoded["labels"]]
        self._oracle = self.task.oracle(tokenizer)
        self._torch = torch
        self.shaping = shaping
        from seqil.mdp.actions import TaskActions
        from seqil.mdp.batched import TokenMDP

        self._mdp = TokenMDP(
            self._oracle,
            eos_id=self.eos_id,
            pad_id=self.pad_id,
            max_length=self.max_target_length,
            vocab_size=self.vocab_size,
            action_mask=TaskActions(self.task, tokenizer, self.vocab_size),
            shaping=shaping,
        )

        high = self.vocab_size - 1
        self.observation_space = spaces.Dict(
            {
                "source": spaces.Box(0, high, (self.max_source_length,), dtype=np.int64),
                "prefix": spaces.Box(0, high, (self.max_target_length,), dtype=np.int64),
                "lengths": spaces.Box(
                    0, max(self.max_source_length, self.max_target_length), (2,), dtype=np.int64
                ),
            }
        )
        self.action_space = spaces.Discrete(self.vocab_size)
        self._index = 0
        self._start_episode()

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode on a random example (``options={"index": i}`` picks one)."""
        super().reset(seed=seed)
        if options and "index" in options:
            index = int(options["index"])
            if not 0 <= index < len(self._sources):
                raise SeqilError(f"index {index} out of range [0, {len(self._sources)})")
            self._index = index
        else:
            self._index = int(self.np_random.integers(len(self._sources)))
        self._start_episode()
        return self._observation(), self._info()

    def step(
        self, action: int | np.integer
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._ended:
            # gymnasium's contract: a finished episode takes no more steps.
            raise SeqilError(
                "step() after the episode ended (terminated or truncated): call reset()"
            )
        action = int(action)
        if not self.action_space.contains(action):
            raise SeqilError(f"action {action} is outside Discrete({self.vocab_size})")
        if self.enforce_mask and not bool(self._mdp.allowed_actions()[0, action]):
            raise SeqilError(
                f"action {action} ({self.tokenizer.convert_ids_to_tokens(action)!r}) is not "
                "allowed here (info['action_mask'] is 0 for it; enforce_mask=True refuses it)"
            )
        result = self._mdp.step(self._torch.tensor([action]))
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        assert result.reward is not None  # the episode has its reference
        info = self._info()
        if terminated or truncated:
            self._ended = True
            info["loss"] = float(self._mdp.losses()[0])
            # The metrics' rule (seqil.metrics.text.UNK_TEXT): <unk> stays one word.
            info["prediction"] = self.task.decode(self._output(), self.tokenizer)
        return self._observation(), float(result.reward[0]), terminated, truncated, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        decode = self.tokenizer.decode
        return (
            f"source:    {decode(self._sources[self._index], skip_special_tokens=True)}\n"
            f"reference: {decode(self._references[self._index], skip_special_tokens=True)}\n"
            f"prefix:    {decode(self._output(), skip_special_tokens=True)}\n"
        )

    # ------------------------------------------------------------------ helpers
    @property
    def reference(self) -> list[int]:
        """The current episode's reference token ids (without EOS)."""
        return list(self._references[self._index])

    def _strip(self, ids: list[int], drop_eos: bool = False) -> list[int]:
        out = [int(i) for i in ids if i != self.pad_id]
        if drop_eos and out and out[-1] == self.eos_id:
            out = out[:-1]
        return out

    def _start_episode(self) -> None:
        """Reset the batch-of-one MDP to the current example."""
        self._ended = False
        torch = self._torch
        reference = self._references[self._index]
        self._mdp.reset(
            torch.tensor([self._sources[self._index]], dtype=torch.long),
            torch.tensor([reference], dtype=torch.long).reshape(1, -1),
            torch.tensor([len(reference)], dtype=torch.long),
        )

    def _output(self) -> list[int]:
        """The actions so far without a final EOS: the output the episode stands for."""
        state = self._mdp.state
        return state.prefix[0, : int(state.content_lengths()[0])].tolist()

    def _observation(self) -> dict[str, np.ndarray]:
        source = np.full(self.max_source_length, self.pad_id, dtype=np.int64)
        src = self._sources[self._index]
        source[: len(src)] = src
        output = self._output()
        prefix = np.full(self.max_target_length, self.pad_id, dtype=np.int64)
        prefix[: len(output)] = output
        # Fresh arrays every call: check_env rejects observations that alias internal state.
        lengths = np.array([len(src), len(output)], dtype=np.int64)
        return {"source": source, "prefix": prefix, "lengths": lengths}

    def _info(self) -> dict[str, Any]:
        # Both at the current state (for a finished episode: its output, EOS stripped).
        optimal = self._mdp.optimal_actions(other=False)[0].nonzero().flatten()
        mask = self._mdp.allowed_actions()[0]
        return {
            "optimal_actions": optimal.numpy().astype(np.int64),
            "action_mask": mask.numpy().astype(np.int8),
            "index": self._index,
        }
