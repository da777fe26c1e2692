"""Cost-sensitive imitation losses: soft targets ∝ exp(−Q*/τ) on the allowed actions.

For cost-sensitive learners (AggreVaTe(D), LOLS) a state's target is a distribution over the
actions the task allows there, built from the oracle's compact cost table (one cost per
distinct reference token, one for EOS, one shared by every other token) with τ in units of
the state's smallest cost gap. ``cost_sensitive_loss`` computes its cross-entropy without
materialising the [B, T, V] target.

See docs/design.md §4.2.
"""

from __future__ import annotations

from typing import Any

import torch

from seqil.mdp.actions import StateActions

#: The soft targets' default τ, in units of each state's smallest non-zero cost gap (see
#: ``soft_targets``): the runner-up gets e^{−1/τ} ≈ 0.7 % of the best action's weight, so on
#: NER (Hamming: every wrong tag costs one more) the gold tag keeps 1 / (1 + 12 e^{−5}) ≈ 92 %
#: of the mass among WNUT-17's 13 tags and 96 % among WikiANN's 7.
SOFT_TEMPERATURE = 0.2
#: A cost difference counts as a gap (not a tie) above this, relative to max(1, |best|):
#: training costs are float32, and ties computed in float64 can round one ulp apart, while a
#: real ROUGE-L gap is ≥ 2 / (n + m)(n + m + 1) ≈ 5e-5 for 100-token outputs and references.
COST_GAP_RTOL = 1e-5
#: The hard-label loss's softmax (``action_softmax``): over the vocabulary, over each state's
#: allowed actions (``allowed_nll``), or allowed where the task has a fixed candidate set.
ACTION_SOFTMAXES = ("full", "allowed", "auto")


def _gap_scaled_logits(
    costs: torch.Tensor, temperature: float, dim: int = -1
) -> tuple[torch.Tensor, torch.Tensor]:
    """(−(Q − best) / (τ · gap), best) for costs ``Q`` (inf: not an action) along ``dim``.

    ``gap`` is the smallest non-zero difference Q(a) − best over the finite entries (1 where
    every finite entry ties the best: the target is then uniform over them, whatever τ).
    Rows with no finite entry give −inf everywhere and best 0.
    """
    finite = torch.isfinite(costs)
    best = torch.where(finite, costs, float("inf")).amin(dim=dim, keepdim=True)
    best = torch.where(torch.isfinite(best), best, torch.zeros_like(best))
    excess = torch.where(finite, costs - best, float("inf"))
    tol = COST_GAP_RTOL * best.abs().clamp(min=1.0)
    gap = torch.where(excess > tol, excess, float("inf")).amin(dim=dim, keepdim=True)
    gap = torch.where(torch.isfinite(gap), gap, torch.ones_like(gap))
    return torch.where(finite, -excess / (temperature * gap), float("-inf")), best


def soft_targets(
    ref_tokens: torch.Tensor,
    ref_costs: torch.Tensor,
    other_cost: torch.Tensor,
    eos_cost: torch.Tensor,
    vocab_size: int,
    eos_id: int,
    temperature: float,
    allowed: torch.Tensor | StateActions,
) -> torch.Tensor:
    """Target p(a | s_t) ∝ exp(−(Q*(s_t, a) − min Q*) / (τ · gap_t)) on the allowed actions.

    AggreVaTeD's cost-sensitive target (Sun et al. 2017, §3) with exact Q*, restricted to the
    actions the task allows at s_t (``allowed``; zero mass on every other token). Over the
    whole vocabulary the thousands of tokens sharing the "other" cost would swamp the good
    ones (NER at τ = 0.5: the gold tag kept ~0.1 % of the mass).

    τ is scale-free: it is in units of gap_t, the state's smallest non-zero cost difference
    among its allowed actions (integers for Hamming and Kendall-τ, about 0.02 for ROUGE-L),
    so the runner-up always gets e^{−1/τ} of the best action's weight; where n − 1 allowed
    actions are all one gap worse, the best keeps 1 / (1 + (n − 1) e^{−1/τ}). A small τ
    approaches the hard oracle label; tied best actions share the mass equally.

    The dense reference form (B·T·V memory): training uses ``cost_sensitive_loss``, which
    computes the same loss without materialising p; tests check the two agree.

    Args:
        ref_tokens: [B, M] reference ids (−1 for padding).
        ref_costs: [B, T, M] Q* of appending each reference token (inf for padding).
        other_cost: [B, T] Q* of any token outside the reference; eos_cost: [B, T].
        allowed: the allowed actions per state, [B, T, V] bool or ``StateActions``.
    Returns:
        [B, T] rows of [V] probabilities; rows with no allowed finite-cost action are 0.
    """
    if isinstance(allowed, StateActions):
        allowed = allowed.dense(vocab_size)
    batch, steps, _ = ref_costs.shape
    # A spare column V takes the padding; repeated tokens carry equal costs (amin of equals).
    dense = other_cost[:, :, None].expand(batch, steps, vocab_size + 1).clone()
    index = ref_tokens.masked_fill(ref_tokens < 0, vocab_size)[:, None, :].expand(batch, steps, -1)
    dense.scatter_reduce_(2, index, ref_costs.to(dense.dtype), reduce="amin", include_self=False)
    dense = dense[..., :vocab_size]
    dense[:, :, eos_id] = eos_cost
    dense = dense.masked_fill(~allowed[..., :vocab_size].to(dense.device), float("inf"))
    logits, _ = _gap_scaled_logits(dense, temperature)
    valid = torch.isfinite(logits).any(dim=-1, keepdim=True)
    probs = torch.softmax(torch.where(valid, logits, torch.zeros_like(logits)), dim=-1)
    return probs * valid


def soft_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over positions with a target of −Σ_a p(a) log π(a | s).

    Args:
        logits: [B, T, V]; targets: [B, T, V] (rows of zeros are ignored).
    """
    has_target = targets.sum(-1) > 0
    log_probs = torch.log_softmax(logits.float(), dim=-1)
    per_position = -(targets * log_probs.masked_fill(targets == 0, 0.0)).sum(-1)
    return per_position[has_target].sum() / has_target.sum().clamp(min=1)


def cost_sensitive_loss(
    logits: torch.Tensor,
    ref_tokens: torch.Tensor,
    ref_costs: torch.Tensor,
    other_cost: torch.Tensor,
    eos_cost: torch.Tensor,
    eos_id: int,
    temperature: float,
    positions: torch.Tensor,
    allowed: torch.Tensor | StateActions,
) -> torch.Tensor:
    """−Σ_a p(a | s) log π(a | s) with p the ``soft_targets`` distribution (allowed actions
    only, τ in units of the state's smallest cost gap), without materialising p over V.

    Equal to ``soft_cross_entropy(logits, soft_targets(..., allowed))`` in value and gradient
    (tested), but Q* takes one value per distinct reference token, one for EOS and one
    shared by the other allowed tokens, so the expectation splits into those three groups;
    the "other" group needs only Σ_{a allowed} log π(a): a gather over the candidates when
    ``allowed`` is in candidate form, one masked sum over V when dense. π is the full
    softmax (the disallowed tokens' probability is pushed down too). The gradient is the
    cross-entropy one, π − p, written in one dense pass (``_SoftTargetNLL``), so the loss
    costs about what cross-entropy costs: no [B, T, V] autograd graph.

    Args:
        logits: [B, T, V]; ref_tokens: [B, M] (−1 padding); ref_costs: [B, T, M];
        other_cost, eos_cost: [B, T]; positions: [B, T] bool, the states to train;
        allowed: the allowed actions per state, [B, T, V] bool or ``StateActions``.
    """
    batch, steps, vocab = logits.shape
    width = ref_tokens.shape[1]
    device = logits.device
    if isinstance(allowed, torch.Tensor):
        allowed = StateActions(mask=allowed)
    # Each distinct reference token once: drop padding, EOS and repeats.
    same = ref_tokens[:, :, None] == ref_tokens[:, None, :]
    earlier = torch.ones(width, width, dtype=torch.bool, device=device).tril(-1)
    first = (ref_tokens >= 0) & (ref_tokens != eos_id) & ~(same & earlier).any(-1)
    index = ref_tokens.clamp(min=0)[:, None, :].expand(batch, steps, width)
    if allowed.mask is not None:  # dense: one float mask, used by the forward and backward
        mask = allowed.mask[..., :vocab].to(device)
        # Through uint8: a bool → float cast is a third slower on CPUs.
        mask = (mask.view(torch.uint8) if mask.dtype == torch.bool else mask).float()
        candidate_index = candidate_ok = None
        ref_allowed = mask.gather(2, index) > 0
        eos_ok = mask[..., eos_id] > 0
        n_allowed = mask.sum(-1)
    else:  # candidates: [B, T, W] only
        assert allowed.ids is not None and allowed.ok is not None
        mask = None
        ids = allowed.ids.to(device)
        candidate_ok = allowed.ok.to(device=device, dtype=torch.float)
        candidate_index = ids[:, None, :].expand(batch, steps, ids.shape[1])
        match = (ref_tokens[:, :, None] == ids[:, None, :]).float()  # [B, M, W]
        ref_allowed = torch.bmm(candidate_ok, match.transpose(1, 2)) > 0  # [B, T, M]
        eos_ok = (candidate_ok * (ids == eos_id)[:, None, :]).sum(-1) > 0
        n_allowed = candidate_ok.sum(-1)
    # The groups, each restricted to the allowed actions (inf: no such allowed action).
    ref_ok = first[:, None, :] & ref_allowed  # [B, T, M]
    n_other = n_allowed - ref_ok.sum(-1) - eos_ok.float()  # [B, T]
    inf = float("inf")
    costs = ref_costs.float().masked_fill(~ref_ok, inf)
    eos = eos_cost.float().masked_fill(~eos_ok, inf)
    other = other_cost.float().masked_fill(n_other < 0.5, inf)
    # The same scaling as soft_targets over the M + 2 distinct values.
    values = torch.cat([costs, eos[..., None], other[..., None]], dim=-1)
    scaled, _ = _gap_scaled_logits(values, temperature)
    finite = torch.isfinite(scaled).any(-1)
    weights = torch.exp(scaled)  # exp(−inf) = 0: not an allowed action
    w_ref, w_eos, w_other = weights[..., :width], weights[..., width], weights[..., width + 1]
    z = w_ref.sum(-1) + w_eos + n_other * w_other
    train = positions & finite & (z > 0)
    # Each trained state weighs 1 / (number of trained states): the mean over states.
    state_weight = train.float() / train.sum().clamp(min=1)
    z = z.clamp(min=1e-30)
    return _SoftTargetNLL.apply(
        logits,
        index,
        w_ref / z[..., None],
        w_eos / z,
        w_other / z,
        ref_ok,
        eos_ok,
        n_allowed,
        mask,
        candidate_index,
        candidate_ok,
        eos_id,
        state_weight,
    )


class _SoftTargetNLL(torch.autograd.Function):
    """Σ_s c_s · (−Σ_a p_s(a) log softmax(z_s)_a) for the grouped targets p, with the
    gradient c_s (softmax(z_s) − p_s) computed in place, as cross-entropy does.

    p_s is p_other on every allowed token except the allowed distinct reference tokens
    (``ref_ok``), which take p_ref, and EOS (where allowed), which takes p_eos; it is 0 on
    every disallowed token; Σ_a p_s(a) is 1 on trained states. The allowed set is a float
    ``mask`` [B, T, V] or candidates (``candidate_index`` [B, T, W], ``candidate_ok``).
    Autograd over the grouped expression would build one [B, T, V] gradient per term
    (gather, sum, log-softmax) and add them; this builds one.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        logits: torch.Tensor,  # [B, T, V]
        index: torch.Tensor,  # [B, T, M] reference ids (padding clamped to 0)
        p_ref: torch.Tensor,  # [B, T, M], 0 where not ``ref_ok``
        p_eos: torch.Tensor,  # [B, T], 0 where EOS is not allowed
        p_other: torch.Tensor,  # [B, T], 0 where no other token is allowed
        ref_ok: torch.Tensor,  # [B, T, M] bool: a distinct, allowed reference token
        eos_ok: torch.Tensor,  # [B, T] bool: EOS allowed
        n_allowed: torch.Tensor,  # [B, T] float: number of allowed actions
        mask: torch.Tensor | None,  # [B, T, V] float 0/1, or None with candidates
        candidate_index: torch.Tensor | None,  # [B, T, W] candidate ids
        candidate_ok: torch.Tensor | None,  # [B, T, W] float 0/1
        eos_id: int,
        state_weight: torch.Tensor,  # [B, T]
    ) -> torch.Tensor:
        work = logits.detach().float()
        lse = torch.logsumexp(work, dim=-1)  # [B, T]
        lp_ref = work.gather(2, index) - lse[..., None]
        lp_eos = work[..., eos_id] - lse
        if mask is not None:
            allowed_sum = (work * mask).sum(-1)
        else:
            allowed_sum = (work.gather(2, candidate_index) * candidate_ok).sum(-1)
        # Σ_{a allowed} log π(a) = Σ_{a allowed} z_a − n · lse, in float64: n · lse is large.
        lp_all = allowed_sum.double() - n_allowed.double() * lse.double()
        lp_other = lp_all - (lp_ref * ref_ok).sum(-1).double() - (lp_eos * eos_ok).double()
        expected = (p_ref * lp_ref).sum(-1) + p_eos * lp_eos + p_other * lp_other.float()
        ctx.save_for_backward(
            logits, index, p_ref, p_eos, p_other, ref_ok, eos_ok, mask, candidate_index,
            candidate_ok, state_weight,
        )  # fmt: skip
        ctx.eos_id = eos_id
        return -(state_weight * expected).sum()

    @staticmethod
    def backward(ctx: Any, grad_output: torch.Tensor):  # type: ignore[override]
        (
            logits, index, p_ref, p_eos, p_other, ref_ok, eos_ok, mask, candidate_index,
            candidate_ok, state_weight,
        ) = ctx.saved_tensors  # fmt: skip
        scale = (state_weight * grad_output)[..., None]  # [B, T, 1]
        other = p_other[..., None] * scale
        softmax = torch.softmax(logits.detach().float(), dim=-1)
        # c (softmax − p_other on the allowed tokens), then the reference tokens and EOS
        # take their own target instead of p_other (scatter_add: repeats add 0).
        grad = softmax.mul_(scale)
        if mask is not None:
            grad.addcmul_(mask, other, value=-1.0)
        else:
            grad.scatter_add_(2, candidate_index, -other * candidate_ok)
        grad.scatter_add_(2, index, -(p_ref - p_other[..., None]) * ref_ok * scale)
        grad[..., ctx.eos_id] -= (p_eos - p_other) * eos_ok * scale[..., 0]
        return (grad.to(logits.dtype),) + (None,) * 12


def allowed_nll(
    logits: torch.Tensor,
    labels: torch.Tensor,
    allowed: StateActions,
    ignore_index: int = -100,
    label_smoothing: float = 0.0,
) -> torch.Tensor:
    """Σ_t −log π(a*_t | s_t) with π the softmax over the actions the task allows at s_t.

    With ``label_smoothing`` ε the target is (1 − ε) on a*_t plus ε spread uniformly over
    the allowed actions (Szegedy et al. 2016, eq. in §7, with the uniform prior over the
    allowed set instead of the vocabulary): (1 − ε)(−log π(a*_t)) + ε · mean_{a allowed}
    (−log π(a)); ε = 0 is the plain likelihood. Over the full vocabulary this is
    ``torch.nn.functional.cross_entropy(..., label_smoothing=ε)``.

    The likelihood of the policy that is deployed: every decode is a masked argmax (or a
    masked sample), so mass on a disallowed token is never used, and normalising over the
    whole vocabulary (``cross_entropy``) spends the gradient pushing down tokens that can
    never be chosen. The label is always counted as allowed (a scheduled-sampling prefix can
    use up a descrambling bag's copy of it), so the loss stays finite.

    Args:
        logits: [B, T, W] scores of ``allowed.ids`` (candidate form; a ``CandidateHead``'s
            output) or [B, T, V] scores of the vocabulary (dense form).
        labels: [B, T] target ids, ``ignore_index`` where there is none.
        allowed: the allowed actions of every state (``rollin_state_actions``).

    Returns: the summed loss (a scalar); the caller divides by its token count.
    """
    valid = labels != ignore_index
    target = labels.clamp(min=0)
    if allowed.ids is not None:
        assert allowed.ok is not None
        hit = allowed.ids[:, None, :] == target[:, :, None]  # [B, T, W]
        missing = valid & ~hit.any(-1)
        if bool(missing.any()):
            from seqil.errors import SeqilError

            raise SeqilError(
                "a label is not among its row's candidate actions (the task's "
                "action_candidates); train with --action-softmax full"
            )
        ok = allowed.ok.to(logits.device) | hit
        gold = logits.masked_fill(~hit, float("-inf")).amax(-1)
    else:
        vocab = logits.shape[-1]
        ok = allowed.dense(vocab).to(logits.device).clone()
        ok.scatter_(-1, target[..., None], True)
        gold = logits.gather(-1, target[..., None]).squeeze(-1)
    scores = logits.float()
    norm = torch.logsumexp(scores.masked_fill(~ok, float("-inf")), dim=-1)
    loss = norm - gold.float()
    if label_smoothing:
        uniform = norm - scores.masked_fill(~ok, 0.0).sum(-1) / ok.sum(-1).clamp(min=1)
        loss = (1.0 - label_smoothing) * loss + label_smoothing * uniform
    return loss.masked_fill(~valid, 0.0).sum()
