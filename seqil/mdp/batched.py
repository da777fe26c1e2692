"""The token-level MDP of DESIGN.md §1, batched over examples on torch tensors.

State s_t = (x, ŷ_<t); action a_t ∈ V (optionally masked to the task's allowed set);
deterministic transition (append a_t); terminal on EOS or at ``max_length``. The reward is
−ℓ(ŷ, y*) at the end, ℓ being the oracle's loss, or — with ``shaping=True`` — the
potential-based shaping r_t = Φ(ŷ_≤t) − Φ(ŷ_<t) with Φ(ŷ) = −ℓ(ŷ, y*) (Ng, Harada and
Russell 1999), whose sum over an episode is −ℓ(ŷ) + ℓ(∅): the same ranking of outputs as the
terminal reward, with credit given where it is earned.

Everything is computed for the whole batch at once: rewards and the oracle's optimal
actions come from one ``oracle.label`` call per step (the oracle's batched API), masks from
the task's vectorised ``action_mask``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from seqil.errors import SeqilError

if TYPE_CHECKING:
    from seqil.oracles.base import Oracle, OracleLabels

ActionMaskFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(source_ids [B, S], prefix [B, t]) -> allowed actions [B, V] (bool)."""


@dataclass(frozen=True)
class MDPState:
    """A snapshot of the batch.

    Attributes:
        source: [B, S] source token ids (padded with ``pad_id``).
        prefix: [B, t] the actions taken so far; rows that finished earlier are padded.
        lengths: [B] number of actions each row has taken (EOS included).
        done: [B] whether the row has terminated (EOS or ``max_length``).
    """

    source: torch.Tensor
    prefix: torch.Tensor
    lengths: torch.Tensor
    done: torch.Tensor

    def __post_init__(self) -> None:
        batch = self.source.shape[0]
        if self.prefix.dim() != 2 or self.prefix.shape[0] != batch:
            raise SeqilError(f"prefix must be [B={batch}, t], got {tuple(self.prefix.shape)}")
        if self.lengths.shape != (batch,) or self.done.shape != (batch,):
            raise SeqilError("lengths and done must both be [B]")

    @property
    def t(self) -> int:
        return self.prefix.shape[1]


@dataclass(frozen=True)
class StepResult:
    """What ``step`` returns: the new state, the reward [B] and whether each row ended now."""

    state: MDPState
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor


class TokenMDP:
    """A batch of token-level episodes sharing one oracle.

    Args:
        oracle: the expert (``seqil.oracles.get_oracle``); its loss defines the reward.
        eos_id / pad_id: the tokenizer's end and padding ids.
        max_length: the task's maximum output length; an episode that reaches it without
            EOS is truncated (and rewarded as if it had stopped there).
        vocab_size: size of the action space.
        action_mask: optional vectorised mask of allowed actions (a task's ``action_mask``).
        shaping: potential-based per-token rewards instead of a terminal reward only.
    """

    def __init__(
        self,
        oracle: Oracle,
        *,
        eos_id: int,
        pad_id: int,
        max_length: int,
        vocab_size: int,
        action_mask: ActionMaskFn | None = None,
        shaping: bool = False,
    ) -> None:
        if max_length < 1:
            raise SeqilError(f"max_length must be >= 1, got {max_length}")
        self.oracle = oracle
        self.eos_id = eos_id
        self.pad_id = pad_id
        self.max_length = max_length
        self.vocab_size = vocab_size
        self.action_mask_fn = action_mask
        self.shaping = shaping
        self._state: MDPState | None = None
        self._references: torch.Tensor | None = None
        self._reference_lengths: torch.Tensor | None = None
        self._potential: torch.Tensor | None = None

    # ------------------------------------------------------------------ episode control
    def reset(
        self,
        source: torch.Tensor,
        references: torch.Tensor,
        reference_lengths: torch.Tensor | None = None,
    ) -> MDPState:
        """Start one episode per row.

        Args:
            source: [B, S] source ids.
            references: [B, M] reference ids (padded with ``pad_id``; EOS excluded or
                trailing — a trailing EOS is not counted in the reference length).
            reference_lengths: [B]; inferred from padding / EOS when omitted.
        """
        if source.dim() != 2 or references.dim() != 2 or source.shape[0] != references.shape[0]:
            raise SeqilError(
                f"source [B, S] and references [B, M] must share B; got {tuple(source.shape)} "
                f"and {tuple(references.shape)}"
            )
        if reference_lengths is None:
            content = (references != self.pad_id) & (references != self.eos_id)
            reference_lengths = content.long().sum(dim=1)
        batch = source.shape[0]
        self._references = references
        self._reference_lengths = reference_lengths
        self._state = MDPState(
            source=source,
            prefix=source.new_empty((batch, 0)),
            lengths=torch.zeros(batch, dtype=torch.long),
            done=torch.zeros(batch, dtype=torch.bool),
        )
        self._potential = -self._final_losses() if self.shaping else None
        return self._state

    def step(self, actions: torch.Tensor) -> StepResult:
        """Append ``actions`` [B] to every live row; finished rows ignore theirs."""
        state = self._require_state()
        if actions.shape != (state.source.shape[0],):
            raise SeqilError(f"actions must be [B={state.source.shape[0]}], got {actions.shape}")
        if ((actions < 0) | (actions >= self.vocab_size)).any():
            raise SeqilError(f"actions must lie in [0, {self.vocab_size})")
        live = ~state.done
        appended = torch.where(live, actions, torch.full_like(actions, self.pad_id))
        prefix = torch.cat([state.prefix, appended[:, None]], dim=1)
        lengths = state.lengths + live.long()
        terminated = live & (actions == self.eos_id)
        truncated = live & ~terminated & (lengths >= self.max_length)
        done = state.done | terminated | truncated
        self._state = MDPState(source=state.source, prefix=prefix, lengths=lengths, done=done)

        ended = terminated | truncated
        if self.shaping:
            potential = -self._final_losses()
            assert self._potential is not None
            reward = torch.where(live, potential - self._potential, torch.zeros_like(potential))
            self._potential = torch.where(live, potential, self._potential)
        else:
            reward = torch.zeros(prefix.shape[0], dtype=torch.float)
            if ended.any():
                reward = torch.where(ended, -self._final_losses(), reward)
        return StepResult(self._state, reward, terminated, truncated)

    # ------------------------------------------------------------------ expert queries
    def optimal_actions(self) -> torch.Tensor:
        """[B, V] bool: the oracle's optimal next actions for the current prefixes."""
        mask = self._labels_now().optimal_mask(self.vocab_size)
        return self._at_current(mask)

    def allowed_actions(self) -> torch.Tensor:
        """[B, V] bool: the task's allowed actions (everything but padding without a mask)."""
        state = self._require_state()
        if self.action_mask_fn is not None:
            return self.action_mask_fn(state.source, state.prefix)
        mask = torch.ones(state.source.shape[0], self.vocab_size, dtype=torch.bool)
        mask[:, self.pad_id] = False
        return mask

    def expert_actions(self) -> torch.Tensor:
        """[B] one deterministic optimal action per row (the oracle's hard target)."""
        targets = self._at_current(self._labels_now().targets(ignore_index=-1))
        # A state with no nameable optimal token (only possible for approximate oracles)
        # falls back to stopping.
        return torch.where(targets < 0, torch.full_like(targets, self.eos_id), targets)

    def episode_rewards(self) -> torch.Tensor:
        """[B, T] the per-step rewards of the episodes so far, from ONE oracle call.

        Used by learners that roll out first and score afterwards: with shaping, the
        potential differences along each row; otherwise −loss at each row's last step.
        """
        state = self._require_state()
        labels = self._labels_now()
        steps = torch.arange(state.t)[None, :]
        live = steps < state.lengths[:, None]
        if self.shaping:
            # States after the EOS keep the potential of the finished output.
            content = self._content_lengths()
            potential = -labels.eos_cost.float()
            after = torch.arange(potential.shape[1])[None, :] > content[:, None]
            potential = torch.where(
                after, -self._at_current(labels.eos_cost).float()[:, None], potential
            )
            return torch.where(live, potential[:, 1:] - potential[:, :-1], 0.0)
        rewards = torch.zeros(state.prefix.shape, dtype=torch.float)
        last = (state.lengths - 1).clamp(min=0)
        final = -self._at_current(labels.eos_cost).float()
        rows = state.done.nonzero().squeeze(1)
        rewards[rows, last[rows]] = final[rows]
        return rewards

    # ------------------------------------------------------------------ helpers
    def _require_state(self) -> MDPState:
        if self._state is None:
            raise SeqilError("call reset() before step()")
        return self._state

    def _content_lengths(self) -> torch.Tensor:
        """[B] prefix length without the final EOS: the output the reward is about."""
        state = self._require_state()
        if state.t == 0:
            return state.lengths
        last = state.prefix.gather(1, (state.lengths - 1).clamp(min=0)[:, None]).squeeze(1)
        ends_with_eos = (state.lengths > 0) & (last == self.eos_id)
        return state.lengths - ends_with_eos.long()

    def _at_current(self, per_state: torch.Tensor) -> torch.Tensor:
        """Pick each row's current state out of a [B, T+1, ...] tensor of per-state values."""
        index = self._content_lengths()
        rows = torch.arange(per_state.shape[0])
        return per_state[rows, index]

    def _labels_now(self) -> OracleLabels:
        """Oracle labels for the current prefixes with EOS stripped (one batched call)."""
        state = self._require_state()
        assert self._references is not None and self._reference_lengths is not None
        content = self._content_lengths()
        prefix = state.prefix
        if state.t:
            # Blank out everything from the EOS on so the oracle sees finished outputs.
            positions = torch.arange(state.t)[None, :]
            prefix = torch.where(positions < content[:, None], prefix, self.pad_id)
        return self.oracle.label(prefix, content, self._references, self._reference_lengths)

    def _final_losses(self) -> torch.Tensor:
        """[B] the loss of each row's output if it stopped now (its EOS cost)."""
        return self._at_current(self._labels_now().eos_cost).float()
