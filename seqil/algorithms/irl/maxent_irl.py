"""Maximum-entropy IRL (maxent_irl) and its BC-regularised form (bc_maxent_irl) on the
token-level MDP (Ziebart et al. 2008, "Maximum Entropy Inverse Reinforcement Learning";
the lecture seed's eqs. 1–8; docs/design.md §4.13).

The dynamics are deterministic (append a token), so the MaxEnt distribution over the
task's allowed outputs ζ of a source is p_θ(ζ) = exp(R_θ(ζ)) / Z_θ, R_θ(ζ) = Σ_t r_θ(s_t, a_t),
and the demonstrations' log-likelihood L(θ) = mean_D [R_θ(ζ_D) − log Z_θ] has the gradient
μ_D − E_{p_θ}[μ] (feature counts, lecture eq. 8). The reward update ascends it, Adam
(``reward_learning_rate``), ``reward_updates`` steps per RL step, with Z_θ computed one of
two ways (``maxent_estimator``):

- **exact** — where the task's outputs are a tag lattice (``Task.lattice``: NER) and the
  reward is Markov in the previous tag, r_θ(s_t, y_t) = w_{y_t} · h_t + b_{y_t} +
  A[y_{t−1}, y_t] (h_t the frozen starting policy's encoder state of word t; A from a start
  state at t = 0; the forced EOS earns e[y_last]): p_θ is a linear-chain CRF, and log Z_θ is
  the forward algorithm over the allowed tags and transitions (``seqil.models.lattice``).
  Autograd through it gives E_{p_θ}[μ] exactly. The policy samples are not used.
- **sampled** — everywhere else (descrambling, summarisation; or NER when asked), guided
  cost learning's estimator (Finn, Levine & Abbeel 2016, eq. 3): the current policy's k
  samples ζ_j of each source are the proposal q, and log Z_θ ≈ log (1/k) Σ_j exp(R_θ(ζ_j)) /
  q(ζ_j), so the gradient's E_{p_θ}[μ] is the self-normalised importance-weighted mean of
  the samples' feature counts, weights ∝ exp(R_θ(ζ_j) − log q(ζ_j)). r_θ is a linear head
  on the shared pair features φ(s, a) (``maxent_reward`` = ``mlp``: two tanh layers).
  A batch whose log-weights are not all finite stops the run with a one-line error.

The policy is the shared token-level RL update (``token_rl``: k samples per source, the
leave-one-out baseline) on the entropy-regularised reward r_θ(s, a) − α log π(a | s)
(``entropy_weight`` α): with α = 1 the optimal policy of that objective is p_θ itself (the
soft-optimal policy of r_θ, design §4.13). bc_maxent_irl interleaves one BC step after
every RL step (``bc_steps`` = 1).

With the exact estimator the run also reports the **lattice policy**: the CRF p_θ's mode
(Viterbi), decoded on the dev split and scored by the task's metrics (``lattice_*`` in
``metrics.json``) beside the seq2seq policy trained on r_θ — how much of what the reward
encodes the seq2seq policy learns to act on; ``seqil evaluate`` scores it on any split
(the decode ``lattice_viterbi``) from the run's ``reward_model.safetensors``, which holds
the frozen encoder too (``seqil.models.crf_tagger``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from seqil.algorithms.features import StateFeatures
from seqil.algorithms.reward_learning.token_rl import (
    AdamReward,
    PairBatch,
    TokenRLConfig,
    features_device,
    pair_mlp,
    require_bc_steps,
    train_token_rl,
)
from seqil.algorithms.setup import Prepared
from seqil.errors import SeqilError
from seqil.models import lattice as crf
from seqil.models.crf_tagger import ENCODER_PREFIX, CRFTagger, decode_all
from seqil.models.lattice import TagLattice
from seqil.models.maxent import effective_sample_size, sampled_log_partition

ESTIMATORS = ("auto", "exact", "sampled")
REWARD_HEADS = ("linear", "mlp")


@dataclass
class MaxEntIRLConfig(TokenRLConfig):
    """MaxEnt IRL: the shared token-level RL options, plus the estimator of Z_θ."""

    algo: str = field(default="maxent_irl", metadata={"help": "the learner"})
    maxent_estimator: str = field(
        default="auto",
        metadata={
            "help": "how E_p[μ] is computed: exact (forward–backward on the task's tag "
            "lattice: NER), sampled (guided cost learning: importance-weighted policy "
            "samples), auto (exact where the task has a lattice)"
        },
    )
    maxent_reward: str = field(
        default="linear",
        metadata={"help": "the sampled estimator's r_θ on φ(s, a): linear or mlp"},
    )
    entropy_weight: float = field(
        default=1.0,
        metadata={"help": "α of the policy's reward r_θ − α log π (1: the optimum is p_θ)"},
    )

    def __post_init__(self) -> None:
        if self.maxent_estimator not in ESTIMATORS:
            raise SeqilError(
                f"maxent_estimator must be one of {', '.join(ESTIMATORS)}, "
                f"got {self.maxent_estimator!r}"
            )
        if self.maxent_reward not in REWARD_HEADS:
            raise SeqilError(
                f"maxent_reward must be one of {', '.join(REWARD_HEADS)}, "
                f"got {self.maxent_reward!r}"
            )
        if not (math.isfinite(self.entropy_weight) and self.entropy_weight >= 0):
            raise SeqilError(f"entropy_weight must be >= 0, got {self.entropy_weight}")
        super().__post_init__()


@dataclass
class BCMaxEntIRLConfig(MaxEntIRLConfig):
    """BC-regularised MaxEnt IRL: one BC step after every RL step."""

    algo: str = field(default="bc_maxent_irl", metadata={"help": "the learner"})
    bc_steps: int = field(default=1, metadata={"help": "BC steps per cycle (>= 1)"})

    def __post_init__(self) -> None:
        require_bc_steps(self, "maxent_irl")
        super().__post_init__()


# ---------------------------------------------------------------------- by-hand pieces
def importance_log_weights(
    returns: torch.Tensor, log_q: torch.Tensor, samples_per_source: int
) -> torch.Tensor:
    """[B, k] log w_j = R_θ(ζ_j) − log q(ζ_j) of each source's k samples (rows grouped by
    source, as ``repeat_interleave(k)`` makes). Refuses weights that are not all finite."""
    rows = returns.shape[0]
    if samples_per_source < 1 or rows % samples_per_source:
        raise SeqilError(f"{rows} sample rows are not k = {samples_per_source} per source")
    log_w = (returns - log_q).reshape(rows // samples_per_source, samples_per_source)
    if not bool(torch.isfinite(log_w).all()):
        bad = int((~torch.isfinite(log_w)).sum())
        raise SeqilError(
            f"maxent_irl: {bad} of {log_w.numel()} importance weights exp(R − log q) are zero "
            "or infinite (a sample the policy cannot draw, or a diverged reward): the sampled "
            "estimator of Z has nothing to weigh; lower reward_learning_rate or use the "
            "exact estimator"
        )
    return log_w


def entropy_regularised(
    rewards: torch.Tensor, log_probs: torch.Tensor | None, weight: float
) -> torch.Tensor:
    """r − α log π(a | s): the per-pair reward whose expected return is E[R_θ] + α H(π)."""
    if weight == 0 or log_probs is None:
        return rewards
    return rewards - weight * log_probs.to(rewards.device).float()


# ---------------------------------------------------------------------- the exact form
class LatticeMaxEntReward(AdamReward):
    """The exact estimator: r_θ Markov in the previous tag, Z_θ by the forward algorithm.

    The potentials and the frozen encoder they read are a ``CRFTagger`` (the lattice
    policy); the reward model file holds both, so a finished run decodes that policy alone.

    Args:
        encoder: the frozen starting policy whose encoder states are h_t.
        lattice: the task's ``TagLattice``.
        vocab: the policy's vocabulary size (token id → tag index).
        eos_id: the EOS token id (its pair earns the end reward).
        learning_rate: Adam's.
        entropy_weight: α of the policy's reward.
        device: the features' device.
    """

    uses_policy_log_probs = True  # the entropy term of the policy's reward
    uses_expert_log_probs = False
    uses_features = False  # reads the encoder states itself, not φ(s, a)
    what = "MaxEnt IRL reward (lattice)"

    def __init__(
        self,
        encoder: torch.nn.Module,
        lattice: TagLattice,
        vocab: int,
        eos_id: int,
        learning_rate: float,
        entropy_weight: float,
        device: torch.device | str = "cpu",
    ) -> None:
        tagger = CRFTagger(encoder, lattice, vocab)
        super().__init__({"lattice": tagger.potentials}, learning_rate, device)
        self.tagger = tagger
        self.eos_id = int(eos_id)
        self.entropy_weight = float(entropy_weight)
        self.last_stats: dict[str, float] = {}

    def place(self, device: torch.device) -> None:
        super().place(device)
        self.tagger.tag_index = self.tagger.tag_index.to(device)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {**super().state_dict(), **self.tagger.encoder_tensors()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict({k: v for k, v in state.items()
                                 if not k.startswith(ENCODER_PREFIX)})  # fmt: skip
        self.tagger.load_encoder_tensors(state, "the saved reward model")

    def update(self, expert: PairBatch, policy: PairBatch) -> dict[str, float]:
        with self.full_precision(expert):
            unary, transitions, start, end, lengths, allowed = self.tagger.terms(
                expert.input_ids, expert.attention_mask
            )
            tags = self.tagger.tags_of(expert.actions, unary.shape[1])
            log_z = crf.log_partition(
                unary, transitions, start, end, lengths, allowed,
                self.tagger.pair_allowed(unary.device),
            )  # fmt: skip
            score = crf.sequence_score(tags, unary, transitions, start, end, lengths)
            loss = (log_z - score).mean()
            self.step(loss)
        # ‖∇L‖ = ‖μ_D − E_p[μ]‖ (mean over the batch): the feature-matching residual.
        residual = torch.sqrt(
            sum(
                (p.grad.detach() ** 2).sum()
                for p in self.networks.parameters()
                if p.grad is not None
            )  # fmt: skip
        )
        self.last_stats = {"nll": float(loss.detach()), "feature_residual": float(residual)}
        return dict(self.last_stats)

    @torch.no_grad()
    def token_rewards(self, batch: PairBatch) -> torch.Tensor:
        """[B, T] r_θ(s_t, a_t) of the batch's pairs: a tag earns u(t, y_t) + A(y_{t−1}, y_t)
        (the start's at t = 0), EOS earns e(y_last); 0 where no pair exists."""
        with self.full_precision(batch):
            unary, transitions, start, end, _, _ = self.tagger.terms(
                batch.input_ids, batch.attention_mask
            )
            steps = batch.actions.shape[1]
            tags = self.tagger.tags_of(batch.actions, unary.shape[1])
            is_tag = self.tagger.tag_index[batch.actions.clamp(min=0)] >= 0
            is_tag &= batch.mask & (batch.actions >= 0)
            width = unary.shape[1]
            node = unary.gather(-1, tags.unsqueeze(-1)).squeeze(-1)  # [B, width]
            previous = torch.cat([tags[:, :1], tags[:, :-1]], dim=1)
            edge = torch.cat([start[tags[:, :1]], transitions[previous[:, 1:], tags[:, 1:]]], 1)
            tag_reward = torch.zeros(batch.actions.shape, device=unary.device)
            cols = min(steps, width)
            tag_reward[:, :cols] = (node + edge)[:, :cols]
            # The EOS pair's reward is the end potential of the tag before it.
            count = is_tag.sum(dim=1)
            last = tags.gather(1, (count - 1).clamp(min=0).unsqueeze(-1)).squeeze(-1)
            end_reward = torch.where(count > 0, end[last], torch.zeros_like(end[last]))
            is_eos = (batch.actions == self.eos_id) & batch.mask
            reward = torch.where(is_tag, tag_reward, torch.zeros_like(tag_reward))
            reward = torch.where(is_eos, end_reward.unsqueeze(-1).expand_as(reward), reward)
        return reward

    @torch.no_grad()
    def rewards(self, policy: PairBatch) -> torch.Tensor:
        reward = entropy_regularised(
            self.token_rewards(policy), policy.log_probs, self.entropy_weight
        )
        return torch.where(policy.mask, reward, torch.zeros_like(reward))

    def decode(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> list[list[int]]:
        """The lattice policy: the CRF p_θ's mode (Viterbi) as token ids, one per word."""
        self.place(input_ids.device)
        return self.tagger.decode(input_ids, attention_mask)


# ---------------------------------------------------------------------- the sampled form
class SampledMaxEntReward(AdamReward):
    """The sampled estimator: r_θ on φ(s, a), Z_θ by importance sampling the policy.

    Args:
        pair_dim: the width of φ(s, a).
        head: ``linear`` or ``mlp``.
        hidden: the MLP's hidden width.
        samples_per_source: k.
        learning_rate: Adam's.
        entropy_weight: α of the policy's reward.
        device: the features' device.
    """

    uses_policy_log_probs = True  # q(ζ) of each sample
    uses_expert_log_probs = False
    uses_features = True
    what = "MaxEnt IRL reward"

    def __init__(
        self,
        pair_dim: int,
        head: str,
        hidden: int,
        samples_per_source: int,
        learning_rate: float,
        entropy_weight: float,
        device: torch.device | str = "cpu",
    ) -> None:
        network = torch.nn.Linear(pair_dim, 1) if head == "linear" else pair_mlp(pair_dim, hidden)
        super().__init__({"r": network}, learning_rate, device)
        self.k = int(samples_per_source)
        self.entropy_weight = float(entropy_weight)

    def token_rewards(self, batch: PairBatch) -> torch.Tensor:
        """[B, T] r_θ(s_t, a_t) (0 where no pair exists; with gradient)."""
        self.place(batch.pairs.device)
        reward = self.networks["r"](batch.pairs.float()).squeeze(-1)
        return torch.where(batch.mask, reward, torch.zeros_like(reward))

    def update(self, expert: PairBatch, policy: PairBatch) -> dict[str, float]:
        if policy.log_probs is None:
            raise ValueError("maxent_irl needs the samples' log q (uses_policy_log_probs)")
        with self.full_precision(policy):
            demonstrated = self.token_rewards(expert).sum(dim=1)  # [B]
            returns = self.token_rewards(policy).sum(dim=1)  # [B·k]
            log_probs = policy.log_probs.float().to(returns.device)
            log_q = torch.where(policy.mask, log_probs, torch.zeros_like(log_probs)).sum(dim=1)
            log_w = importance_log_weights(returns, log_q.detach(), self.k)
            loss = (sampled_log_partition(log_w) - demonstrated).mean()
            self.step(loss)
        return {
            "nll": float(loss.detach()),
            "effective_samples": float(effective_sample_size(log_w.detach()).mean()),
            "expert_return": float(demonstrated.detach().mean()),
            "policy_return": float(returns.detach().mean()),
        }

    @torch.no_grad()
    def rewards(self, policy: PairBatch) -> torch.Tensor:
        with self.full_precision(policy):
            reward = self.token_rewards(policy)
        reward = entropy_regularised(reward, policy.log_probs, self.entropy_weight)
        return torch.where(policy.mask, reward, torch.zeros_like(reward))


# ---------------------------------------------------------------------- the learner
def resolved_estimator(config: MaxEntIRLConfig, task: Any, tokenizer: Any) -> str:
    """``exact`` or ``sampled``; ``exact`` on a task without a lattice is refused."""
    has_lattice = task.lattice(tokenizer) is not None
    if config.maxent_estimator == "exact" and not has_lattice:
        raise SeqilError(
            f"maxent_estimator exact needs a task whose outputs are a tag lattice (ner); "
            f"{task.name} has none: use sampled"
        )
    if config.maxent_estimator == "auto":
        return "exact" if has_lattice else "sampled"
    return config.maxent_estimator


class _LatticeMetrics:
    """``extra_metrics`` of the exact form: the lattice policy scored on the dev split."""

    def __init__(self, reward: LatticeMaxEntReward, prepared: Prepared) -> None:
        self.reward, self.prepared = reward, prepared

    def __call__(self) -> dict[str, float]:
        prepared = self.prepared
        size = max(int(prepared.config.per_device_eval_batch_size), 1)
        self.reward.place(next(prepared.model.parameters()).device)
        outputs = decode_all(self.reward.tagger, prepared.eval, prepared.pad_id, size)
        predictions = [prepared.task.decode(o, prepared.tokenizer) for o in outputs]
        references = [list(r) for r in prepared.eval_raw["references"]]
        scores = prepared.task.compute_metrics(predictions, references)
        out = {f"lattice_{name}": float(value) for name, value in scores.items()}
        out.update({f"reward_model/{k}": v for k, v in self.reward.last_stats.items()})
        return out


def make_reward_model(
    prepared: Prepared, config: MaxEntIRLConfig, features: StateFeatures
) -> LatticeMaxEntReward | SampledMaxEntReward:
    estimator = resolved_estimator(config, prepared.task, prepared.tokenizer)
    if estimator == "exact":
        reward = LatticeMaxEntReward(
            features.model,
            prepared.task.lattice(prepared.tokenizer),
            int(prepared.model.config.vocab_size),
            prepared.eos_id,
            config.reward_learning_rate,
            config.entropy_weight,
            features_device(features),
        )
        reward.extra_metrics = _LatticeMetrics(reward, prepared)  # type: ignore[attr-defined]
        return reward
    return SampledMaxEntReward(
        features.pair_dim,
        config.maxent_reward,
        config.reward_hidden,
        config.samples_per_source,
        config.reward_learning_rate,
        config.entropy_weight,
        features_device(features),
    )


def train(config: MaxEntIRLConfig) -> dict[str, Any]:
    """Train MaxEnt IRL (bc_steps = 1: bc_maxent_irl); return the dev metrics."""
    return train_token_rl(config, make_reward_model)


__all__ = [
    "BCMaxEntIRLConfig",
    "LatticeMaxEntReward",
    "MaxEntIRLConfig",
    "SampledMaxEntReward",
    "effective_sample_size",
    "entropy_regularised",
    "importance_log_weights",
    "make_reward_model",
    "resolved_estimator",
    "sampled_log_partition",
    "train",
]
