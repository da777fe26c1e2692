"""A policy's logits read as soft Q-values on the token MDP (inverse soft-Q imitation: Garg
et al. 2021; Wulfmeier et al. 2024; docs/design.md §4.14): V(s) = logsumexp_a Q(s, a) over
the allowed actions, log π = Q − V, and the implied reward r(s, a) = Q(s, a) − γ V(s′) with
V = 0 after a row's last action. Pure functions: ``iqlearn`` trains on them and
``seqil.evaluation.implied_reward`` measures them.
"""

from __future__ import annotations

import torch


def soft_values(logits: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
    """[B, T] V(s_t) = logsumexp_a Q(s_t, a) over the allowed actions (all when None).

    Args: logits [B, T, V] (the Q-values); allowed [B, T, V] bool or None."""
    q = logits.float()
    if allowed is not None:
        q = q.masked_fill(~allowed, float("-inf"))
    return torch.logsumexp(q, dim=-1)


def next_values(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, T] V(s_{t+1}) along each row: V at the next position, 0 after a row's last pair
    (the terminal state after EOS or truncation). ``mask`` [B, T]: the pairs that exist."""
    following = torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], dim=1) & mask
    shifted = torch.cat([values[:, 1:], torch.zeros_like(values[:, :1])], dim=1)
    return torch.where(following, shifted, torch.zeros_like(values))


def implied_rewards(
    logits: torch.Tensor,
    actions: torch.Tensor,
    mask: torch.Tensor,
    allowed: torch.Tensor | None,
    discount: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(r [B, T] = Q(s_t, a_t) − γ V(s_{t+1}), log π(a_t | s_t) [B, T], V [B, T]); 0 where
    ``mask`` is off. ``actions`` [B, T] (any value where masked off)."""
    values = soft_values(logits, allowed)
    safe = torch.where(mask, actions, torch.zeros_like(actions))
    q = logits.float().gather(-1, safe.unsqueeze(-1)).squeeze(-1)
    reward = q - discount * next_values(values, mask)
    log_pi = q - values
    zero = torch.zeros_like(reward)
    return torch.where(mask, reward, zero), torch.where(mask, log_pi, zero), values


__all__ = ["implied_rewards", "next_values", "soft_values"]
