"""The sampled form's policy trained on its task's reward (ELIRL step 4 where no lattice
gives the soft-optimal policy exactly; docs/design.md §4.17).

A copy of the frozen policy is fine-tuned by REINFORCE on the entropy-regularised reward

    r(s_t, a_t) = θᵀ[φ(s_t, a_t); 1] − α log π(a_t | s_t),

θ the task's final reward (ELIRL: L s^(t)) on the frozen pair features, whose expected
return E[R_θ] + α H(π) has the soft-optimal policy p_θ ∝ exp R_θ as its optimum at α = 1
(the objective of ``maxent_irl``'s policy, design §4.13). Each step: ``samples`` masked
samples per source of the current policy (eval mode, as it acts), the per-token rewards
along them, reward-to-go and the leave-one-out baseline over a source's samples
(``token_rl``'s), and one Adam step on −Σ A log π. The features stay those of the frozen
policy: θ is defined on them, so the reward never moves while the policy trains.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch

from seqil.algorithms.reward_learning.token_rl import leave_one_out_baseline, reward_to_go
from seqil.algorithms.rl.common import policy_gradient_loss
from seqil.errors import SeqilError
from seqil.mdp.batching import pad_batch
from seqil.mdp.lifelong import action_log_probs, pair_rows
from seqil.mdp.rollin import roll_in


def token_rewards(
    theta: torch.Tensor, features: Any, input_ids: torch.Tensor, attention: torch.Tensor,
    tokens: torch.Tensor, live: torch.Tensor, pad_id: int,
) -> torch.Tensor:  # fmt: skip
    """[B, T] θᵀ[φ(s_t, a_t); 1] along ``tokens`` (0 where ``live`` is off): summed over t,
    the R_θ(ζ) = θᵀμ(ζ) the fits and the candidate decode read."""
    with torch.no_grad():
        pairs = pair_rows(features, input_ids, attention, tokens, live, pad_id)
        return pairs @ theta.float().to(pairs.device)


def train_policy(
    frozen: torch.nn.Module, features: Any, actions: Any, sources: Sequence[Sequence[int]],
    theta: torch.Tensor, *, steps: int, samples: int, batch_size: int, learning_rate: float,
    entropy_weight: float, max_length: int, eos_id: int, pad_id: int, seed: int,
    desc: str = "policy",
) -> tuple[torch.nn.Module, dict[str, float]]:  # fmt: skip
    """(a copy of ``frozen`` after ``steps`` REINFORCE steps on θ's reward over ``sources``
    (encoded source ids), {"reward": the mean return R_θ of the last step's samples,
    "first_reward": of the first step's}). ``samples`` >= 2 (the baseline's)."""
    from tqdm.auto import tqdm

    if samples < 2:
        raise SeqilError(f"the policy's baseline needs >= 2 samples per source, got {samples}")
    if not sources:
        raise SeqilError("no sources to train the policy on")
    policy = copy.deepcopy(frozen).requires_grad_(True)
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    device = next(policy.parameters()).device
    generator = torch.Generator(device=device).manual_seed(int(seed))
    order = torch.Generator().manual_seed(int(seed))
    returns_seen: list[float] = []
    for _ in tqdm(range(steps), desc=desc, leave=False):
        rows = torch.randint(len(sources), (min(batch_size, len(sources)),), generator=order)
        ids = pad_batch([list(sources[int(r)]) for r in rows], pad_id).to(device)
        ids = ids.repeat_interleave(samples, 0)
        mask = (ids != pad_id).long()
        policy.eval()  # the sampler acts as at test time (no dropout), gradients kept
        with torch.no_grad():
            drawn = roll_in(policy, ids, mask, max_length=max_length, eos_id=eos_id,
                            pad_id=pad_id, action_mask=actions, sample=True,
                            generator=generator)  # fmt: skip
        tokens = drawn.tokens.to(device)
        live = (
            torch.arange(tokens.shape[1], device=device)[None, :]
            < drawn.lengths.to(device)[:, None]
        )
        log_pi = action_log_probs(policy, actions, ids, mask, tokens, live, pad_id)
        learnt = token_rewards(theta, features, ids, mask, tokens, live, pad_id)
        rewards = learnt - entropy_weight * log_pi.detach()
        returns = reward_to_go(rewards, live, 1.0)
        advantages = (returns - leave_one_out_baseline(returns, samples)) * live
        loss = policy_gradient_loss(log_pi, advantages, live)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        returns_seen.append(float(learnt.sum(1).mean()))
    policy.eval().requires_grad_(False)
    stats = {"reward": returns_seen[-1], "first_reward": returns_seen[0]} if returns_seen else {}
    return policy, stats


def greedy_outputs(
    policy: torch.nn.Module, actions: Any, sources: Sequence[Sequence[int]], *,
    max_length: int, eos_id: int, pad_id: int, batch_size: int = 64,
) -> list[list[int]]:  # fmt: skip
    """The policy's masked greedy output (EOS stripped) of every source, in order."""
    device = next(policy.parameters()).device
    out: list[list[int]] = []
    policy.eval()
    with torch.no_grad():
        for begin in range(0, len(sources), batch_size):
            ids = pad_batch([list(s) for s in sources[begin : begin + batch_size]], pad_id)
            ids = ids.to(device)
            decoded = roll_in(policy, ids, (ids != pad_id).long(), max_length=max_length,
                              eos_id=eos_id, pad_id=pad_id, action_mask=actions)  # fmt: skip
            out.extend(decoded.outputs())
    return out


__all__ = ["greedy_outputs", "token_rewards", "train_policy"]
