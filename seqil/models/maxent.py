"""MaxEnt likelihoods estimated from samples (Ziebart et al. 2008; Finn, Levine & Abbeel
2016, "Guided Cost Learning"), as pure functions: the log-partition estimate of
importance-weighted samples, and — for a LINEAR reward R_θ(ζ) = θᵀμ(ζ) on fixed feature
counts — the sampled negative log-likelihood and its exact Hessian. The exact forms on a
tag lattice are ``seqil.models.lattice``'s ``linear_crf_*``.

Read by ``maxent_irl``'s sampled estimator (``sampled_log_partition``) and by lifelong IRL's
sampled form (``seqil.algorithms.multitask.elirl``, docs/design.md §4.17).
"""

from __future__ import annotations

import math

import torch


def sampled_log_partition(log_w: torch.Tensor) -> torch.Tensor:
    """[B] log Ẑ = log (1/k) Σ_j w_j (Finn et al. 2016, eq. 3): its gradient is the
    self-normalised weighted mean of the samples' ∇R_θ."""
    return torch.logsumexp(log_w, dim=1) - math.log(log_w.shape[1])


def effective_sample_size(log_w: torch.Tensor) -> torch.Tensor:
    """[B] (Σ w)² / Σ w² of each source's weights, in [1, k]."""
    w = torch.softmax(log_w, dim=1)
    return 1.0 / (w * w).sum(dim=1)


def counts_log_weights(
    theta: torch.Tensor, expert: torch.Tensor, samples: torch.Tensor, log_q: torch.Tensor,
    expert_log_q: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """([n, k + 1, p] each source's sample set — its k proposal samples and its
    demonstration — and [n, k + 1] their log w = θᵀμ − log q) for a LINEAR reward
    R_θ(ζ) = θᵀμ(ζ) on fixed feature counts, in float64.

    Shapes: theta [p]; expert [n, p]; samples [n, k, p]; log_q [n, k]; expert_log_q [n]."""
    counts = torch.cat([samples, expert[:, None]], dim=1).double()
    log_w = counts @ theta.double() - torch.cat([log_q, expert_log_q[:, None]], dim=1).double()
    return counts, log_w


def sampled_counts_nll(
    theta: torch.Tensor, expert: torch.Tensor, samples: torch.Tensor, log_q: torch.Tensor,
    expert_log_q: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """The sampled MaxEnt NLL of a linear reward on fixed samples: mean_i [log Ẑ_i −
    θᵀμ(ζ_i^D)], log Ẑ_i = log (1/(k+1)) Σ_j exp(θᵀμ_ij − log q_ij) over source i's k samples
    of the proposal q and its demonstration (Finn et al. 2016, eq. 3; the demonstrations
    join the sample set as in their §4, so the estimate of Z is never below the
    demonstration's own weight and the NLL is bounded below). Convex in θ: a log-sum-exp of
    affine functions minus a linear one. Shapes as ``counts_log_weights``; a scalar."""
    _, log_w = counts_log_weights(theta, expert, samples, log_q, expert_log_q)
    return (sampled_log_partition(log_w) - expert.double() @ theta.double()).mean()


def sampled_counts_hessian(
    theta: torch.Tensor,
    expert: torch.Tensor,
    samples: torch.Tensor,
    log_q: torch.Tensor,
    expert_log_q: torch.Tensor,
) -> torch.Tensor:
    """[p, p] the exact Hessian of ``sampled_counts_nll`` at θ: mean_i Cov_{w_i}[μ], the
    feature counts' covariance under each source's self-normalised importance weights
    w_ij ∝ exp(θᵀμ_ij − log q_ij) — the sampled estimate of the exact MaxEnt Hessian
    Cov_{p_θ}[μ] (Ziebart et al. 2008; on a lattice, ``linear_crf_hessian``), in float64."""
    counts, log_w = counts_log_weights(theta, expert, samples, log_q, expert_log_q)
    w = torch.softmax(log_w, dim=1)  # [n, k + 1]
    mean = torch.einsum("nk,nkp->np", w, counts)
    second = torch.einsum("nk,nkp,nkq->pq", w, counts, counts)
    hessian = (second - mean.T @ mean) / counts.shape[0]
    return (hessian + hessian.T) / 2


__all__ = [
    "counts_log_weights",
    "effective_sample_size",
    "sampled_counts_hessian",
    "sampled_counts_nll",
    "sampled_log_partition",
]
