"""The token-level MDP of docs/design.md §2, batched over examples on torch tensors.

State s_t = (x, ŷ_<t); action a_t ∈ V (optionally masked to the task's allowed set);
deterministic transition (append a_t); terminal on EOS or at ``max_length``. The reward is
−ℓ(ŷ, y*) at the end, ℓ being the oracle's loss, or — with ``shaping=True`` — the
potential-based shaping r_t = Φ(ŷ_≤t) − Φ(ŷ_<t) with Φ(ŷ) = −ℓ(ŷ, y*) (Ng, Harada and
Russell 1999), whose sum over an episode is −ℓ(ŷ) + ℓ(∅): the same ranking of outputs as the
terminal reward, with credit given where it is earned.

This is the one implementation of the dynamics: the batched roll-ins
(``seqil.mdp.rollin.roll_in``, behind every learner and the evaluation) step it without
rewards, and the gymnasium environments (``seqil.mdp.env``) step a batch of one with them.

Everything is computed for the whole batch at once and on the source's device: the prefix
buffer [B, max_length] is allocated once per episode, a transition is a few tensor
operations (no host round-trip unless the action bound check is asked for), rewards and
the oracle's optimal actions come from one ``oracle.label`` call per step (the oracle's
batched API, cached until the next step), masks from the task's vectorised ``action_mask``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from seqil.errors import SeqilError
from seqil.mdp.actions import ActionMaskFn

if TYPE_CHECKING:
    from seqil.oracles.base import Oracle, OracleLabels


@dataclass(frozen=True)
class MDPState:
    """A snapshot of the batch.

    Attributes:
        source: [B, S] source token ids (padded with ``pad_id``).
        prefix: [B, t] the actions taken so far; rows that finished earlier are padded.
            A view of the episode's buffer: later steps write only columns ≥ t, so a
            snapshot stays valid.
        lengths: [B] number of actions each row has taken (EOS included).
        done: [B] whether the row has ended (EOS or ``max_length``).
        terminated: [B] whether the row ended with EOS (``done & ~terminated``: truncated).
    """

    source: torch.Tensor
    prefix: torch.Tensor
    lengths: torch.Tensor
    done: torch.Tensor
    terminated: torch.Tensor

    def __post_init__(self) -> None:
        batch = self.source.shape[0]
        if self.prefix.dim() != 2 or self.prefix.shape[0] != batch:
            raise SeqilError(f"prefix must be [B={batch}, t], got {tuple(self.prefix.shape)}")
        if self.lengths.shape != (batch,) or self.done.shape != (batch,):
            raise SeqilError("lengths and done must both be [B]")

    @property
    def t(self) -> int:
        return self.prefix.shape[1]

    def content_lengths(self) -> torch.Tensor:
        """[B] the output each row stands for: its actions without a final EOS."""
        return self.lengths - self.terminated.long()


@dataclass(frozen=True)
class StepResult:
    """What ``step`` returns: the new state, the reward [B] (float64, the oracle's cost
    type; None without references: see :meth:`TokenMDP.reset`) and whether each row ended
    at this step."""

    state: MDPState
    reward: torch.Tensor | None
    terminated: torch.Tensor
    truncated: torch.Tensor


class TokenMDP:
    """A batch of token-level episodes sharing one oracle.

    Args:
        oracle: the expert (``seqil.oracles.get_oracle``); its loss defines the reward.
            None for dynamics only (a roll-in): no rewards, no expert queries.
        eos_id / pad_id: the tokenizer's end and padding ids.
        max_length: the most actions an episode takes (EOS included); one that reaches it
            without EOS is truncated (and rewarded as if it had stopped there).
        vocab_size: size of the action space.
        action_mask: optional vectorised mask of allowed actions (a task's constraint, e.g.
            ``seqil.mdp.actions.TaskActions``).
        shaping: potential-based per-token rewards instead of a terminal reward only.
    """

    def __init__(
        self,
        oracle: Oracle | None = None,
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
        self.eos_id = int(eos_id)
        self.pad_id = int(pad_id)
        self.max_length = int(max_length)
        self.vocab_size = int(vocab_size)
        self.action_mask_fn = action_mask
        self.shaping = shaping
        self._state: MDPState | None = None
        self._buffer: torch.Tensor | None = None
        self._references: torch.Tensor | None = None
        self._reference_lengths: torch.Tensor | None = None
        self._potential: torch.Tensor | None = None
        self._labels: OracleLabels | None = None

    # ------------------------------------------------------------------ episode control
    def reset(
        self,
        source: torch.Tensor,
        references: torch.Tensor | None = None,
        reference_lengths: torch.Tensor | None = None,
    ) -> MDPState:
        """Start one episode per row, on ``source``'s device.

        Args:
            source: [B, S] source ids.
            references: [B, M] reference ids (padded with ``pad_id``; EOS excluded or
                trailing — a trailing EOS is not counted in the reference length). None:
                dynamics only — ``step`` computes no reward (``StepResult.reward`` is None)
                and the expert queries raise, so a roll-in pays for neither.
            reference_lengths: [B]; inferred from padding / EOS when omitted.
        """
        if source.dim() != 2:
            raise SeqilError(f"source must be [B, S], got {tuple(source.shape)}")
        batch, device = source.shape[0], source.device
        if references is not None:
            if self.oracle is None:
                raise SeqilError("references need an oracle: TokenMDP(oracle, ...)")
            if references.dim() != 2 or references.shape[0] != batch:
                raise SeqilError(
                    f"source [B, S] and references [B, M] must share B; got "
                    f"{tuple(source.shape)} and {tuple(references.shape)}"
                )
            references = references.to(device)
            if reference_lengths is None:
                content = (references != self.pad_id) & (references != self.eos_id)
                reference_lengths = content.long().sum(dim=1)
            reference_lengths = reference_lengths.to(device)
        self._references = references
        self._reference_lengths = reference_lengths
        self._buffer = torch.full(
            (batch, self.max_length), self.pad_id, dtype=torch.long, device=device
        )
        no = torch.zeros(batch, dtype=torch.bool, device=device)
        self._state = MDPState(
            source=source,
            prefix=self._buffer[:, :0],
            lengths=torch.zeros(batch, dtype=torch.long, device=device),
            done=no,
            terminated=no,
        )
        self._labels = None
        self._potential = -self.losses() if self.shaping and self.has_rewards else None
        return self._state

    @property
    def state(self) -> MDPState:
        """The current state (after ``reset``)."""
        return self._require_state()

    @property
    def has_rewards(self) -> bool:
        """Whether this episode has references, hence rewards and expert queries."""
        return self._references is not None

    def step(self, actions: torch.Tensor, *, check: bool = True) -> StepResult:
        """Append ``actions`` [B] to every live row; finished rows ignore theirs (their
        column gets ``pad_id``).

        ``check=False`` skips the bound check of the actions, the one host round-trip of a
        transition (a roll-in's actions come from the model's own output layer).
        """
        state = self._require_state()
        batch = state.source.shape[0]
        if actions.shape != (batch,):
            raise SeqilError(f"actions must be [B={batch}], got {tuple(actions.shape)}")
        t = state.t
        if t >= self.max_length:
            raise SeqilError(f"every episode ended at max_length={self.max_length}: reset()")
        if check and ((actions < 0) | (actions >= self.vocab_size)).any():
            raise SeqilError(f"actions must lie in [0, {self.vocab_size})")
        assert self._buffer is not None
        live = ~state.done
        appended = actions.to(self._buffer.device).masked_fill(state.done, self.pad_id)
        self._buffer[:, t] = appended
        lengths = state.lengths + live.long()
        terminated = live & (appended == self.eos_id)
        if t + 1 >= self.max_length:  # only the last column can truncate
            truncated = live & ~terminated
        else:
            truncated = torch.zeros_like(terminated)
        done = state.done | terminated | truncated
        self._state = MDPState(
            source=state.source,
            prefix=self._buffer[:, : t + 1],
            lengths=lengths,
            done=done,
            terminated=state.terminated | terminated,
        )
        self._labels = None
        reward = None
        if self.has_rewards:
            ended = terminated | truncated
            if self.shaping:
                potential = -self.losses()
                assert self._potential is not None
                reward = torch.where(live, potential - self._potential, 0.0)
                self._potential = torch.where(live, potential, self._potential)
            else:
                reward = torch.zeros(batch, dtype=torch.float64, device=lengths.device)
                if ended.any():
                    reward = torch.where(ended, -self.losses(), reward)
        return StepResult(self._state, reward, terminated, truncated)

    # ------------------------------------------------------------------ queries
    def allowed_actions(self) -> torch.Tensor:
        """[B, V] bool: the task's allowed actions at each row's current state (everything
        but padding without a mask). A finished row's state is its output, EOS stripped."""
        state = self._require_state()
        if self.action_mask_fn is not None:
            return self.action_mask_fn(state.source, self._content_prefix())
        mask = torch.ones(
            state.source.shape[0], self.vocab_size, dtype=torch.bool, device=state.source.device
        )
        mask[:, self.pad_id] = False
        return mask

    def optimal_actions(self, *, other: bool = True) -> torch.Tensor:
        """[B, V] bool: the oracle's optimal next actions for the current prefixes.

        ``other=False`` keeps only reference tokens and EOS — the set
        ``Oracle.optimal_actions`` names — leaving out the tokens outside the reference,
        which are optimal together only in degenerate states.
        """
        labels = self._labels_now()
        mask = self._at_current(labels.optimal_mask(self.vocab_size))
        if not other:
            batch = mask.shape[0]
            named = torch.zeros(batch, self.vocab_size + 1, dtype=torch.bool, device=mask.device)
            refs = labels.ref_tokens
            named.scatter_(1, torch.where(refs < 0, self.vocab_size, refs), True)
            named[:, self.eos_id] = True
            mask = mask & named[:, : self.vocab_size]
        return mask

    def expert_actions(self) -> torch.Tensor:
        """[B] one deterministic optimal action per row (the oracle's hard target)."""
        targets = self._at_current(self._labels_now().targets(ignore_index=-1))
        # A state with no nameable optimal token (only possible for approximate oracles)
        # falls back to stopping.
        return torch.where(targets < 0, torch.full_like(targets, self.eos_id), targets)

    def losses(self) -> torch.Tensor:
        """[B] float64 (the oracle's cost type): the loss of each row's output if it
        stopped now (its EOS cost; for a finished row the loss of its output)."""
        return self._at_current(self._labels_now().eos_cost)

    def episode_rewards(self) -> torch.Tensor:
        """[B, T] float64: the per-step rewards of the episodes so far, from ONE oracle call.

        Used by learners that roll out first and score afterwards: with shaping, the
        potential differences along each row; otherwise −loss at each row's last step.
        """
        state = self._require_state()
        labels = self._labels_now()
        device = state.lengths.device
        steps = torch.arange(state.t, device=device)[None, :]
        live = steps < state.lengths[:, None]
        if self.shaping:
            # States after the EOS keep the potential of the finished output.
            content = state.content_lengths()
            potential = -labels.eos_cost
            after = torch.arange(potential.shape[1], device=device)[None, :] > content[:, None]
            potential = torch.where(after, -self._at_current(labels.eos_cost)[:, None], potential)
            return torch.where(live, potential[:, 1:] - potential[:, :-1], 0.0)
        rewards = torch.zeros(state.prefix.shape, dtype=torch.float64, device=device)
        if state.t == 0:
            return rewards
        last = (state.lengths - 1).clamp(min=0)
        final = torch.where(state.done, -self._at_current(labels.eos_cost), 0.0)
        return rewards.scatter_(1, last[:, None], final[:, None])

    # ------------------------------------------------------------------ helpers
    def _require_state(self) -> MDPState:
        if self._state is None:
            raise SeqilError("call reset() before step()")
        return self._state

    def _content_prefix(self) -> torch.Tensor:
        """[B, t] the prefix with everything from a row's EOS on blanked to padding."""
        state = self._require_state()
        if not state.t:
            return state.prefix
        positions = torch.arange(state.t, device=state.prefix.device)[None, :]
        return state.prefix.masked_fill(positions >= state.content_lengths()[:, None], self.pad_id)

    def _at_current(self, per_state: torch.Tensor) -> torch.Tensor:
        """Pick each row's current state out of a [B, T+1, ...] tensor of per-state values."""
        index = self._require_state().content_lengths()
        rows = torch.arange(per_state.shape[0], device=per_state.device)
        return per_state[rows, index.to(per_state.device)]

    def _labels_now(self) -> OracleLabels:
        """Oracle labels for the current prefixes with EOS stripped (one batched call per
        state, shared by the reward and the expert queries)."""
        state = self._require_state()
        if self._references is None or self.oracle is None:
            raise SeqilError(
                "this episode has no references: reset(source, references) for rewards "
                "and expert queries"
            )
        if self._labels is None:
            assert self._reference_lengths is not None
            self._labels = self.oracle.label(
                self._content_prefix(),
                state.content_lengths(),
                self._references,
                self._reference_lengths,
            )
        return self._labels
