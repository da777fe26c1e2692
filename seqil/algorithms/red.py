"""Random expert distillation (red) and its BC-regularised form (bc-red) on the token-level
MDP (Wang, Ciliberto, Amadori and Demiris 2019, "Random Expert Distillation: Imitation
Learning via Expert Policy Support Estimation", Alg. 1; docs/design.md §4.11.3).

RED estimates the SUPPORT of the expert's state-action distribution instead of training a
discriminator against the policy. A fixed, randomly initialised network f(s, a) and a
predictor f̂(s, a) of the same architecture (``pair_mlp`` on the shared pair features
φ(s, a) of ``StateFeatures``, output width ``red_output_dim``) start from different random
weights, both drawn from ``config.seed``; f is never trained, and f̂ is trained on expert
pairs only to minimise

    L(θ̂) = mean over expert pairs of ‖f̂(s, a) − f(s, a)‖²

(random network distillation: on the expert's support f̂ learns f, away from it the error
stays large). The policy pairs play no part in this — RED is a support estimator, not a
classifier — so ``update`` ignores them except to report their error. The reward is the
paper's

    r(s, a) = exp(−σ ‖f̂(s, a) − f(s, a)‖²)   ∈ (0, 1],

1 on a pair f̂ has memorised, towards 0 far from the expert's support.

σ: the paper picks it by hand so that the expert's pairs get rewards close to 1. Here
``red_sigma`` fixes it by hand; unset, σ = 1 / (mean error on the expert pairs at the first
update, before that update's step), frozen after. The untrained predictor's error e_0 is the
scale of "no support": the expert pairs start at reward e^{−1} ≈ 0.37 and rise towards 1 as
f̂ learns them (reward ≥ 0.9 once their error is below e_0 / 10), while pairs off the
support keep a larger error and a lower reward. The predictor's generalisation lowers their
error too — in the support test, 300 steps cut the error of the expert's pairs (and of
unseen pairs near them) some thousand-fold and that of far pairs tenfold, rewards 1.00
against 0.74 — so with this σ the rewards crowd towards 1 and the advantages shrink;
``red_sigma`` (a hand-picked σ, as the paper's) or ``normalize_advantages`` counter that.
A σ that tracked the current expert error instead would keep the expert's reward at e^{−1}
and rescale the reward under the policy at every step; a frozen σ keeps r a fixed function
of the error, as in the paper, where f̂ is trained before the RL and then fixed. (Here f̂
keeps training on each RL step's expert pairs, ``reward_updates`` Adam steps per RL step:
the same estimator reached online, since the expert's pairs do not move.)

bc-red is red with ``bc_steps`` = 1: one teacher-forcing step after each RL step, in the
same optimizer (``token_rl``, the schedule of ``bc_rl``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from seqil.algorithms.features import StateFeatures
from seqil.algorithms.setup import Prepared
from seqil.algorithms.token_rl import (
    AdamReward,
    PairBatch,
    TokenRLConfig,
    masked_mean,
    nan_guard,
    pair_mlp,
    require_bc_steps,
    train_token_rl,
)
from seqil.errors import SeqilError

SIGMA_KEY = "sigma"


@dataclass
class REDConfig(TokenRLConfig):
    """RED: the shared token-level RL options plus the random network's width and σ; the
    networks use ``reward_hidden``, the predictor ``reward_learning_rate`` and
    ``reward_updates``."""

    algo: str = field(default="red", metadata={"help": "the learner"})
    red_output_dim: int = field(
        default=32, metadata={"help": "output width of the random network f and predictor f̂"}
    )
    red_sigma: float | None = field(
        default=None,
        metadata={
            "help": "σ of r = exp(−σ‖f̂ − f‖²); unset: 1 / the expert pairs' mean error at "
            "the first update, frozen after"
        },
    )

    def __post_init__(self) -> None:
        if self.red_output_dim < 1:
            raise SeqilError(f"red_output_dim must be >= 1, got {self.red_output_dim}")
        if self.red_sigma is not None and not (
            math.isfinite(self.red_sigma) and self.red_sigma > 0
        ):
            raise SeqilError(f"red_sigma must be > 0 when set, got {self.red_sigma}")
        super().__post_init__()


@dataclass
class BCREDConfig(REDConfig):
    """BC-regularised RED: one BC step after every RL step."""

    algo: str = field(default="bc-red", metadata={"help": "the learner"})
    bc_steps: int = field(default=1, metadata={"help": "BC steps per cycle (>= 1)"})

    def __post_init__(self) -> None:
        require_bc_steps(self, "red")
        super().__post_init__()


# ---------------------------------------------------------------------- by-hand pieces
def distillation_error(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """‖f̂ − f‖² over the last dimension: [..., k] → [...]."""
    return (predicted - target).pow(2).sum(-1)


def red_reward(error: torch.Tensor, sigma: float) -> torch.Tensor:
    """r = exp(−σ · error): 1 where the predictor matches the random network, → 0 far away."""
    return torch.exp(-sigma * error)


# ---------------------------------------------------------------------- the reward model
class RandomExpertDistillation(AdamReward):
    """f (fixed, random) and f̂ (trained on expert pairs) on φ(s, a); the module docstring's
    reward. Placement, float32 under autocast and the saved Adam state are ``AdamReward``'s
    (shared with gail and airl); f has no gradient, so Adam only ever moves f̂.

    ``state_dict``: both networks' parameters (``target.*``, ``predictor.*``), σ (``sigma``,
    NaN until the first update sets it) and, once Adam has stepped, its moments
    (``adam.<i>.<key>``).

    Args:
        pair_dim: the width of φ(s, a).
        hidden: the networks' hidden width.
        output_dim: the width k of f(s, a) ∈ R^k.
        learning_rate: the predictor's Adam learning rate.
        seed: draws both networks' initial weights (f first, then f̂: different weights).
        sigma: a fixed σ, or None for the first-update rule.
        device: where to build them.
    """

    uses_policy_log_probs = False
    what = "RED predictor"

    def __init__(
        self,
        pair_dim: int,
        hidden: int,
        output_dim: int,
        learning_rate: float,
        seed: int,
        sigma: float | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        with torch.random.fork_rng(devices=[]):  # the run's global RNG stays untouched
            torch.manual_seed(int(seed))
            target = pair_mlp(pair_dim, hidden, output_dim).requires_grad_(False)
            predictor = pair_mlp(pair_dim, hidden, output_dim)
        super().__init__({"target": target, "predictor": predictor}, learning_rate, device)
        self.sigma = None if sigma is None else float(sigma)

    @property
    def target(self) -> torch.nn.Module:
        return self.networks["target"]

    @property
    def predictor(self) -> torch.nn.Module:
        return self.networks["predictor"]

    def errors(self, pairs: torch.Tensor) -> torch.Tensor:
        """[...] ‖f̂(φ) − f(φ)‖² of pair features ``pairs`` [..., pair_dim] (gradient to f̂),
        in float32 on the pairs' device."""
        self.place(pairs.device)
        with torch.autocast(device_type=self.device.type, enabled=False):
            pairs = pairs.float()
            with torch.no_grad():
                target = self.target(pairs)
            return distillation_error(self.predictor(pairs), target)

    def update(self, expert: PairBatch, policy: PairBatch) -> dict[str, float]:
        """One Adam step of f̂ towards f on the expert's pairs; ``policy`` is only measured.
        The statistics are those of the networks before the step."""
        error = self.errors(expert.pairs)
        loss = masked_mean(error, expert.mask)
        nan_guard(loss.detach(), "RED's predictor error")
        if self.sigma is None:
            # The untrained predictor's error on the expert: the scale of "no support".
            self.sigma = 1.0 / max(float(loss.detach()), 1e-12)
        with torch.no_grad():
            policy_error = self.errors(policy.pairs)
            stats = {
                "expert_error": float(loss.detach()),
                "policy_error": float(masked_mean(policy_error, policy.mask)),
                "expert_reward": float(
                    masked_mean(red_reward(error.detach(), self.sigma), expert.mask)
                ),
                "reward": float(masked_mean(red_reward(policy_error, self.sigma), policy.mask)),
                "sigma": self.sigma,
            }
        self.step(loss)
        return stats

    @torch.no_grad()
    def rewards(self, policy: PairBatch) -> torch.Tensor:
        if self.sigma is None:
            raise SeqilError("RED's σ is set at the first update: call update() before rewards()")
        reward = red_reward(self.errors(policy.pairs), self.sigma)
        return torch.where(policy.mask, reward, torch.zeros_like(reward))

    # -- resume: AdamReward's tensors plus σ
    def state_dict(self) -> dict[str, torch.Tensor]:
        out = super().state_dict()
        out[SIGMA_KEY] = torch.tensor([math.nan if self.sigma is None else self.sigma])
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        state = dict(state)
        sigma = state.pop(SIGMA_KEY, None)
        super().load_state_dict(state)
        if sigma is not None:
            value = float(sigma.reshape(-1)[0])
            self.sigma = None if math.isnan(value) else value


def make_reward_model(
    prepared: Prepared, config: TokenRLConfig, features: StateFeatures
) -> RandomExpertDistillation:
    return RandomExpertDistillation(
        features.pair_dim,
        config.reward_hidden,
        int(getattr(config, "red_output_dim", 32)),
        config.reward_learning_rate,
        seed=int(config.seed),
        sigma=getattr(config, "red_sigma", None),
        device=next(features.model.parameters()).device,
    )


def train(config: REDConfig) -> dict[str, Any]:
    """Train with RED's support-estimation reward (bc_steps = 1: bc-red); return the dev
    metrics."""
    return train_token_rl(config, make_reward_model)


__all__ = [
    "BCREDConfig",
    "REDConfig",
    "RandomExpertDistillation",
    "distillation_error",
    "make_reward_model",
    "red_reward",
    "train",
]
