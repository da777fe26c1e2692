"""The training engine every learner shares, built on transformers' ``Seq2SeqTrainer``.

A trajectory of T states is ONE training example (DESIGN.md §3): its decoder inputs are the
roll-in shifted right and its labels are the oracle's action at every position (a hard
target), or, for cost-sensitive learners, a distribution ∝ exp(−Q*/τ) over the state's
allowed actions, built from the oracle's compact cost table and the task's action mask (a
soft target; τ in units of the state's smallest cost gap). One forward/backward pass trains
all T states.

``prepare`` turns a config into the task, tokenizer, policy and encoded splits;
``ImitationTrainer`` adds the soft-target loss and optional per-step hooks to the Trainer;
``decode_and_score`` is the free-running dev evaluation every run ends with; ``save_run``
writes what a run folder holds (model, tokenizer, config, metrics), loadable with
``from_pretrained``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from transformers import Seq2SeqTrainer

from seqil.algorithms.config import ImitationConfig
from seqil.algorithms.rollin import roll_in
from seqil.errors import SeqilError

IGNORE_INDEX = -100
TOKENIZER_DIR = "tokenizer"


@dataclass
class Prepared:
    """Everything a learner needs, built once from its config."""

    config: ImitationConfig
    task: Any
    tokenizer: Any
    model: torch.nn.Module
    oracle: Any
    train_raw: Any
    train: Any
    eval_raw: Any
    eval: Any

    @property
    def eos_id(self) -> int:
        return int(self.tokenizer.eos_token_id)

    @property
    def pad_id(self) -> int:
        return int(self.tokenizer.pad_token_id)

    def action_mask(self) -> TaskActions:
        """The task's allowed actions bound to this tokenizer and model (see ``TaskActions``)."""
        return TaskActions(self.task, self.tokenizer, self.model.config.vocab_size)


class TaskActions:
    """A task's action constraint for roll-ins: called as ``(source, prefix) -> [B, V]``
    bool (the embedding may be padded past the tokenizer: extra columns are False), plus
    the candidate form the decoder prefers — ``candidates(source)`` -> ``[B, W]`` or
    ``None`` and ``candidate_mask(source, prefix, candidates)`` -> ``[B, W]``."""

    def __init__(self, task: Any, tokenizer: Any, vocab_size: int) -> None:
        self.task, self.tokenizer, self.vocab_size = task, tokenizer, vocab_size

    def __call__(self, source: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        allowed = self.task.action_mask(source.cpu(), prefix.cpu(), self.tokenizer)
        if allowed.shape[1] < self.vocab_size:
            pad = allowed.new_zeros(allowed.shape[0], self.vocab_size - allowed.shape[1])
            allowed = torch.cat([allowed, pad], dim=1)
        return allowed

    def candidates(self, source: torch.Tensor) -> torch.Tensor | None:
        return self.task.action_candidates(source.cpu(), self.tokenizer)

    def candidate_mask(
        self, source: torch.Tensor, prefix: torch.Tensor, candidates: torch.Tensor
    ) -> torch.Tensor:
        return self.task.candidate_mask(source.cpu(), prefix.cpu(), candidates, self.tokenizer)


def state_masks(
    actions: Any, input_ids: torch.Tensor, prefixes: torch.Tensor, steps: int, vocab: int
) -> torch.Tensor:
    """[B, steps, vocab] bool: the task's allowed actions at every state t = prefixes[:, :t].

    The one per-state mask of teacher-forced passes (evaluation, RL log-probabilities):
    from the task's fixed candidate set when it has one, else from its full mask.
    """
    from seqil.algorithms.rollin import CandidateActions

    source, prefixes = input_ids.cpu(), prefixes.cpu()
    candidates = actions.candidates(source) if isinstance(actions, CandidateActions) else None
    rows = []
    for t in range(steps):
        if candidates is not None:
            ok = actions.candidate_mask(source, prefixes[:, :t], candidates)
            full = torch.zeros(source.shape[0], vocab, dtype=torch.bool)
            full.scatter_(1, candidates, ok)  # repeats are pad, never allowed
            rows.append(full)
        else:
            rows.append(actions(source, prefixes[:, :t])[:, :vocab])
    return torch.stack(rows, dim=1)


def masked_argmax(
    actions: Any, input_ids: torch.Tensor, prefixes: torch.Tensor, logits: torch.Tensor
) -> torch.Tensor:
    """[B, T] the allowed action with the highest score at each state t = prefixes[:, :t].

    With a fixed candidate set only the [B, W] candidate scores are compared (no [B, V]
    mask per state: a third of an evaluation's time otherwise); else via ``state_masks``.
    """
    from seqil.algorithms.rollin import CandidateActions

    batch, steps, vocab = logits.shape
    source, prefixes = input_ids.cpu(), prefixes.cpu()
    candidates = actions.candidates(source) if isinstance(actions, CandidateActions) else None
    if candidates is None:
        allowed = state_masks(actions, input_ids, prefixes, steps, vocab).to(logits.device)
        return logits.masked_fill(~allowed, float("-inf")).argmax(-1)
    candidates = candidates.to(logits.device)
    out = torch.empty(batch, steps, dtype=torch.long, device=logits.device)
    for t in range(steps):
        ok = actions.candidate_mask(source, prefixes[:, :t], candidates.cpu()).to(logits.device)
        scores = logits[:, t].gather(1, candidates).masked_fill(~ok, float("-inf"))
        out[:, t] = candidates.gather(1, scores.argmax(-1, keepdim=True))[:, 0]
    return out


def prepare(config: ImitationConfig, *, model_dir: str | None = None) -> Prepared:
    """Build task, tokenizer, policy and encoded splits from ``config``.

    ``model_dir`` (a run folder or a saved model) takes precedence over ``config.model``:
    a resumed run reloads its own weights and tokenizer.
    """
    from transformers import set_seed

    from seqil.models import build_default_model, load_model, load_tokenizer
    from seqil.tasks import get_task

    set_seed(config.seed)  # the initial weights depend on the seed only
    task = get_task(config.task, **config.task_kwargs())
    train_raw = task.load(config.source, split="train")
    if config.max_train_examples is not None:
        train_raw = train_raw.select(range(min(config.max_train_examples, len(train_raw))))
    eval_raw = task.load(config.source, split=config.eval_split)
    if config.max_eval_examples is not None:
        eval_raw = eval_raw.select(range(min(config.max_eval_examples, len(eval_raw))))

    source = model_dir or config.model
    if source is not None:
        tokenizer_path = Path(source) / TOKENIZER_DIR
        tokenizer = load_tokenizer(str(tokenizer_path if tokenizer_path.is_dir() else source))
        model = load_model(source)
        _ensure_task_tokens(task, tokenizer, model)
    else:
        tokenizer = task.build_tokenizer(
            train_raw, kind=config.tokenizer_kind, vocab_size=config.vocab_size
        )
        model = build_default_model(
            len(tokenizer),
            pad_id=tokenizer.pad_token_id,
            eos_id=tokenizer.eos_token_id,
            d_model=config.d_model,
            num_layers=config.num_layers,
            num_decoder_layers=config.num_layers,
            dropout_rate=config.dropout_rate,
        )
    return Prepared(
        config=config,
        task=task,
        tokenizer=tokenizer,
        model=model,
        oracle=task.oracle(tokenizer),
        train_raw=train_raw,
        train=task.encode(train_raw, tokenizer),
        eval_raw=eval_raw,
        eval=task.encode(eval_raw, tokenizer),
    )


def _ensure_task_tokens(task: Any, tokenizer: Any, model: torch.nn.Module) -> None:
    """A pretrained tokenizer lacks NER's tags: add them as single tokens and grow the model."""
    extra = list(getattr(task, "label_names", []) or [])
    missing = [tag for tag in extra if tag not in tokenizer.get_vocab()]
    if missing:
        tokenizer.add_tokens(missing)
    if len(tokenizer) > model.get_input_embeddings().weight.shape[0]:
        model.resize_token_embeddings(len(tokenizer))


# ---------------------------------------------------------------------- batching
def pad_batch(rows: Sequence[Sequence[int]], value: int, width: int | None = None) -> torch.Tensor:
    """[B, max length] LongTensor of ``rows`` right-padded with ``value``."""
    width = max((len(r) for r in rows), default=0) if width is None else width
    out = torch.full((len(rows), width), value, dtype=torch.long)
    for i, row in enumerate(rows):
        out[i, : len(row)] = torch.as_tensor(list(row)[:width], dtype=torch.long)
    return out


def strip_reference(labels: Sequence[int], eos_id: int, pad_id: int) -> list[int]:
    """A target's content tokens: padding and the final EOS removed."""
    out = [int(i) for i in labels if i != pad_id and i != IGNORE_INDEX]
    return out[:-1] if out and out[-1] == eos_id else out


def length_batches(dataset: Any, batch_size: int) -> list[list[int]]:
    """Index batches of similar target length (longest first), covering ``dataset`` once.

    A batched decode runs until its longest row ends; grouping rows of similar length (for
    tagging and bag-constrained descrambling the output length is known exactly) removes the
    steps that would only decode padding. Ties keep dataset order, so this is deterministic.
    """
    lengths = [len(x) for x in dataset["labels"]]
    order = sorted(range(len(lengths)), key=lambda i: (-lengths[i], i))
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


def restore_order(batches: Sequence[Sequence[int]], rows: Sequence[Any]) -> list[Any]:
    """``rows`` produced batch by batch over ``batches`` back in dataset order."""
    out: list[Any] = [None] * len(rows)
    flat = [i for batch in batches for i in batch]
    for position, index in enumerate(flat):
        out[index] = rows[position]
    return out


class Collator:
    """Pads a list of encoded examples into a training batch.

    Recognised fields: ``input_ids`` / ``attention_mask`` (the source), ``labels`` (targets
    per position, IGNORE_INDEX where none), optional ``decoder_input_ids`` (a roll-in shifted
    right; when absent the model shifts ``labels``), and the optional soft-target table
    ``cost_ref_tokens`` [M], ``cost_ref`` [T, M], ``cost_other`` [T], ``cost_eos`` [T].
    """

    def __init__(self, pad_id: int) -> None:
        self.pad_id = pad_id

    def __call__(self, features: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        batch: dict[str, torch.Tensor] = {
            "input_ids": pad_batch([f["input_ids"] for f in features], self.pad_id),
        }
        batch["attention_mask"] = (batch["input_ids"] != self.pad_id).long()
        labels = [f["labels"] for f in features]
        width = max(len(x) for x in labels)
        batch["labels"] = pad_batch(labels, IGNORE_INDEX, width)
        if "decoder_input_ids" in features[0]:
            batch["decoder_input_ids"] = pad_batch(
                [f["decoder_input_ids"] for f in features], self.pad_id, width
            )
        if "cost_ref" in features[0]:
            refs = [f["cost_ref_tokens"] for f in features]
            m = max(1, max(len(r) for r in refs))
            batch["cost_ref_tokens"] = pad_batch(refs, -1, m)
            ref = torch.full((len(features), width, m), float("inf"))
            other = torch.full((len(features), width), float("inf"))
            eos = torch.full((len(features), width), float("inf"))
            for i, f in enumerate(features):
                table = torch.as_tensor(f["cost_ref"], dtype=torch.float).reshape(-1, len(refs[i]))
                t = table.shape[0]
                ref[i, :t, : table.shape[1]] = table
                other[i, :t] = torch.as_tensor(f["cost_other"], dtype=torch.float)
                eos[i, :t] = torch.as_tensor(f["cost_eos"], dtype=torch.float)
            batch["cost_ref"], batch["cost_other"], batch["cost_eos"] = ref, other, eos
        return batch


# ---------------------------------------------------------------------- losses
#: The soft targets' default τ, in units of each state's smallest non-zero cost gap (see
#: ``soft_targets``): the runner-up gets e^{−1/τ} ≈ 0.7 % of the best action's weight, so on
#: NER (Hamming: every wrong tag costs one more) the gold tag keeps 1 / (1 + 12 e^{−5}) ≈ 92 %
#: of the mass among WNUT-17's 13 tags and 96 % among WikiANN's 7.
SOFT_TEMPERATURE = 0.2
#: A cost difference counts as a gap (not a tie) above this, relative to max(1, |best|):
#: training costs are float32, and ties computed in float64 can round one ulp apart, while a
#: real ROUGE-L gap is ≥ 2 / (n + m)(n + m + 1) ≈ 5e-5 for 100-token outputs and references.
COST_GAP_RTOL = 1e-5


@dataclass(frozen=True)
class StateActions:
    """The allowed actions of every state of a training batch [B, T], in one of two forms.

    - candidates (the task has a small fixed set per source, ``Task.action_candidates``:
      NER's tags, a descrambling bag): ``ids`` [B, W], each id at most once per row (padding
      is never allowed), and ``ok`` [B, T, W] bool — no V-sized tensor at all;
    - dense (any other task): ``mask`` [B, T, V] bool.
    """

    mask: torch.Tensor | None = None
    ids: torch.Tensor | None = None
    ok: torch.Tensor | None = None

    def dense(self, vocab: int) -> torch.Tensor:
        """[B, T, vocab] bool."""
        if self.mask is not None:
            return self.mask[..., :vocab]
        assert self.ids is not None and self.ok is not None
        batch, steps, _ = self.ok.shape
        # A spare column takes ids past ``vocab`` (never the case for a task's candidates).
        out = torch.zeros(batch, steps, vocab + 1, dtype=torch.bool, device=self.ok.device)
        index = self.ids.clamp(max=vocab)[:, None, :].expand(batch, steps, -1)
        out.scatter_(2, index, self.ok)  # repeats (padding) are never allowed
        return out[..., :vocab]


def rollin_state_actions(
    actions: Any,
    input_ids: torch.Tensor,
    decoder_input_ids: torch.Tensor,
    steps: int,
    vocab: int,
) -> StateActions:
    """The task's allowed actions at every state of a training batch (``StateActions``).

    A collected trajectory's decoder inputs are [start] + roll-in (``collect``, LOLS), so
    state t is the prefix ``decoder_input_ids[:, 1 : t + 1]``: the start token is dropped (it
    is EOS for BART, which a task's mask would read as a finished output). Padding in the
    prefix is ignored by the masks, so rows shorter than the batch are fine. The candidate
    form where the task has one (as ``masked_argmax``), else ``state_masks``.
    """
    from seqil.algorithms.rollin import CandidateActions

    source, prefixes = input_ids.cpu(), decoder_input_ids[:, 1:].cpu()
    candidates = actions.candidates(source) if isinstance(actions, CandidateActions) else None
    if candidates is None:
        return StateActions(mask=state_masks(actions, source, prefixes, steps, vocab))
    ok = [actions.candidate_mask(source, prefixes[:, :t], candidates) for t in range(steps)]
    return StateActions(ids=candidates, ok=torch.stack(ok, dim=1))


def rollin_state_masks(
    actions: Any,
    input_ids: torch.Tensor,
    decoder_input_ids: torch.Tensor,
    steps: int,
    vocab: int,
) -> torch.Tensor:
    """[B, steps, vocab] bool: ``rollin_state_actions`` as a dense mask."""
    return rollin_state_actions(actions, input_ids, decoder_input_ids, steps, vocab).dense(vocab)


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


class ImitationTrainer(Seq2SeqTrainer):
    """A ``Seq2SeqTrainer`` that trains on roll-ins and, when present, soft targets.

    Args (beyond the Trainer's):
        soft_temperature: τ of the soft targets built from the batch's cost table, in units
            of each state's smallest non-zero cost gap (``soft_targets``).
        eos_id: the EOS id (the column of ``cost_eos``).
        actions: the task's action constraint (``Prepared.action_mask()``, a
            ``TaskActions``): the soft targets live on each state's allowed actions only.
            Required for batches with a cost table; the hard-label path never uses it.
        batch_hook: ``f(trainer, model, inputs) -> inputs`` applied to every training
            batch before the loss (scheduled sampling rewrites decoder inputs here).
    """

    def __init__(
        self,
        *args: Any,
        soft_temperature: float = SOFT_TEMPERATURE,
        eos_id: int = 1,
        actions: Any = None,
        batch_hook: Callable[[Any, torch.nn.Module, dict[str, Any]], dict[str, Any]] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        if soft_temperature <= 0:
            raise SeqilError(f"soft_temperature must be > 0, got {soft_temperature}")
        self.soft_temperature = soft_temperature
        self.eos_id = eos_id
        self.actions = actions
        self.batch_hook = batch_hook

    def compute_loss(
        self,
        model: torch.nn.Module,
        inputs: dict[str, Any],
        return_outputs: bool = False,
        num_items_in_batch: Any = None,
    ):
        inputs = dict(inputs)
        if self.batch_hook is not None and model.training:
            inputs = self.batch_hook(self, model, inputs)
        cost_keys = ("cost_ref_tokens", "cost_ref", "cost_other", "cost_eos")
        if "cost_ref" not in inputs:
            for key in cost_keys:
                inputs.pop(key, None)
            if num_items_in_batch is None or not model.training:
                return super().compute_loss(model, inputs, return_outputs, num_items_in_batch)
            return self._token_sum_loss(model, inputs, return_outputs, num_items_in_batch)
        costs = [inputs.pop(key) for key in cost_keys]
        labels = inputs.pop("labels")
        decoder_input_ids = inputs.pop("decoder_input_ids", None)
        if decoder_input_ids is None:
            decoder_input_ids = self.accelerator.unwrap_model(
                model
            ).prepare_decoder_input_ids_from_labels(labels=labels.clamp(min=0))
        if self.actions is None:
            raise SeqilError(
                "cost-sensitive targets live on the task's allowed actions: build the trainer "
                "with actions=prepared.action_mask() (make_trainer does)"
            )
        outputs = model(**inputs, decoder_input_ids=decoder_input_ids)
        logits = outputs.logits
        # The allowed actions of every state t = decoder_input_ids[:, 1 : t + 1], built on
        # the CPU from the task's masks (the candidate form where it has one, else [B, T, V]).
        allowed = rollin_state_actions(
            self.actions, inputs["input_ids"], decoder_input_ids, logits.shape[1], logits.shape[2]
        )
        loss = cost_sensitive_loss(
            logits, *costs, self.eos_id, self.soft_temperature, labels != IGNORE_INDEX, allowed
        )
        return (loss, outputs) if return_outputs else loss

    def _token_sum_loss(
        self, model: torch.nn.Module, inputs: dict[str, Any], return_outputs: bool, count: Any
    ):
        """Cross-entropy summed over the batch's label tokens, divided by ``count`` — the
        Trainer's ``num_items_in_batch``: the label tokens of every gradient-accumulation
        micro-batch and, with ``average_tokens_across_devices``, of every rank.

        The Trainer would pass ``count`` to the model, but T5 (transformers 5) accepts and
        ignores it, so each rank would average its own tokens and then be scaled by the
        number of processes. With the sum / global count here, DDP's gradient mean equals
        one process on the global batch (tested), and gradient accumulation is exact.
        """
        labels = inputs.pop("labels")
        if inputs.get("decoder_input_ids") is None:
            inputs["decoder_input_ids"] = self.accelerator.unwrap_model(
                model
            ).prepare_decoder_input_ids_from_labels(labels=labels)
        outputs = model(**inputs)
        logits = outputs.logits
        loss = torch.nn.functional.cross_entropy(
            logits.float().reshape(-1, logits.shape[-1]),
            labels.reshape(-1).to(logits.device),
            ignore_index=IGNORE_INDEX,
            reduction="sum",
        )
        loss = loss / torch.as_tensor(count, device=loss.device, dtype=loss.dtype)
        if self.args.average_tokens_across_devices:
            loss = loss * self.accelerator.num_processes  # undone by DDP's gradient mean
        return (loss, outputs) if return_outputs else loss


def make_trainer(
    prepared: Prepared,
    train_dataset: Any,
    *,
    args: ImitationConfig | None = None,
    callbacks: list[Any] | None = None,
    **kwargs: Any,
) -> ImitationTrainer:
    """An ``ImitationTrainer`` on ``train_dataset`` with the engine's collator and the
    task's allowed actions (for soft targets; ``actions=`` in ``kwargs`` overrides them)."""
    kwargs.setdefault("actions", prepared.action_mask())
    return ImitationTrainer(
        model=prepared.model,
        args=args or prepared.config,
        train_dataset=train_dataset,
        data_collator=Collator(prepared.pad_id),
        processing_class=prepared.tokenizer,
        callbacks=callbacks,
        eos_id=prepared.eos_id,
        **kwargs,
    )


# ---------------------------------------------------------------------- evaluation
def references_tensor(prepared: Prepared, labels: Sequence[Sequence[int]]):
    """([B, M] references padded with pad, [B] lengths) from encoded ``labels``."""
    refs = [strip_reference(x, prepared.eos_id, prepared.pad_id) for x in labels]
    return pad_batch(refs, prepared.pad_id), torch.tensor([len(r) for r in refs])


def decode_dataset(
    prepared: Prepared,
    dataset: Any,
    *,
    batch_size: int | None = None,
    desc: str = "decoding",
    **rollin_options: Any,
) -> list[list[int]]:
    """Free-running (greedy, masked) outputs for every example, EOS stripped."""
    from tqdm.auto import tqdm

    model = prepared.model
    device = next(model.parameters()).device
    batch_size = batch_size or prepared.config.per_device_eval_batch_size
    outputs: list[list[int]] = []
    mask = prepared.action_mask()
    batches = length_batches(dataset, batch_size)
    for index in tqdm(batches, desc=desc, leave=False):
        rows = dataset[index]
        input_ids = pad_batch(rows["input_ids"], prepared.pad_id).to(device)
        rollin = roll_in(
            model,
            input_ids,
            (input_ids != prepared.pad_id).long(),
            max_length=prepared.task.max_target_length,
            eos_id=prepared.eos_id,
            pad_id=prepared.pad_id,
            action_mask=mask,
            **rollin_options,
        )
        content = rollin.content_lengths().tolist()
        tokens = rollin.tokens.cpu().tolist()
        outputs.extend(row[:n] for row, n in zip(tokens, content, strict=True))
    return restore_order(batches, outputs)


def evaluate_policy(
    prepared: Prepared, dataset: Any = None, raw: Any = None
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """Greedy free-running decode of the evaluation split.

    Returns the metrics — the task's, the mean oracle loss and the teacher-forced vs
    free-running per-token error (``tf_error``, ``fr_error``, ``error_gap``) — and one record
    per example (source, prediction, references, oracle loss) for paired comparisons.
    """
    dataset = prepared.eval if dataset is None else dataset
    raw = prepared.eval_raw if raw is None else raw
    outputs = decode_dataset(prepared, dataset)
    predictions = [prepared.task.decode(o, prepared.tokenizer) for o in outputs]
    references = [list(r) for r in raw["references"]]
    metrics = dict(prepared.task.compute_metrics(predictions, references))
    refs = [strip_reference(x, prepared.eos_id, prepared.pad_id) for x in dataset["labels"]]
    losses = [float(prepared.oracle.loss(o, r)) for o, r in zip(outputs, refs, strict=True)]
    metrics["oracle_loss"] = float(sum(losses) / max(len(losses), 1))
    scores = prepared.task.token_scores(outputs, refs)
    for name, values in scores.items():
        metrics[name] = float(sum(values) / max(len(values), 1))
    metrics.update(token_errors(prepared, dataset, outputs))
    metrics["examples"] = float(len(outputs))
    records = [
        {"source": src, "prediction": pred, "references": refs_, "oracle_loss": loss}
        for src, pred, refs_, loss in zip(
            raw["source"], predictions, references, losses, strict=True
        )
    ]
    for name, values in scores.items():
        for record, value in zip(records, values, strict=True):
            record[name] = value
    return metrics, records


def decode_and_score(prepared: Prepared, dataset: Any = None, raw: Any = None) -> dict[str, float]:
    """The metrics of :func:`evaluate_policy` alone."""
    return evaluate_policy(prepared, dataset, raw)[0]


def finish_run(
    prepared: Prepared, train_steps: int, extra: dict[str, float] | None = None
) -> dict[str, float]:
    """Evaluate the trained policy, save the run folder, return the metrics."""
    from seqil.algorithms.distributed import barrier, is_main

    metrics, records = evaluate_policy(prepared)
    metrics["train_steps"] = float(train_steps)
    metrics.update(extra or {})
    if is_main():  # under DDP every rank evaluates the same policy; rank 0 saves
        out = save_run(prepared, prepared.config.output_dir, metrics, records)
        if getattr(prepared.config, "push_to_hub", False):
            push_run(prepared.config, out)
    barrier()
    return metrics


def push_run(config: Any, folder: Path) -> str:
    """Upload a finished run folder (model, tokenizer, card, metrics) to the hub, with the
    Trainer's own arguments: ``hub_model_id`` (default: the folder's name),
    ``hub_token``, ``hub_private_repo``. Returns the repository id."""
    from huggingface_hub import HfApi

    repo_id = config.hub_model_id or Path(folder).name
    api = HfApi(token=getattr(config, "hub_token", None))
    try:
        api.create_repo(repo_id, private=bool(config.hub_private_repo), exist_ok=True)
        api.upload_folder(
            repo_id=repo_id,
            folder_path=str(folder),
            commit_message=f"seqil: {config.algo} on {config.task}",
            ignore_patterns=["rounds/*", "*.tmp"],
        )
    except Exception as error:  # noqa: BLE001 — any hub failure becomes one clear line
        raise SeqilError(f"push to the hub as {repo_id!r} failed: {error}") from error
    return repo_id


@torch.no_grad()
def token_errors(
    prepared: Prepared, dataset: Any, outputs: Sequence[Sequence[int]]
) -> dict[str, float]:
    """Per-token error against the oracle, teacher-forced (TF) and free-running (FR).

    TF: the policy's masked greedy action on each reference prefix; FR: the actions of its
    own free-running outputs (EOS included). An error is an action outside the oracle's
    optimal set at that state (DESIGN.md §4). ``error_gap`` = FR − TF: how much worse the
    policy does on its own prefixes — a setting without a gap has no exposure bias to fix.
    """
    model = prepared.model
    device = next(model.parameters()).device
    eos, pad = prepared.eos_id, prepared.pad_id
    mask = prepared.action_mask()
    batch_size = prepared.config.per_device_eval_batch_size
    counts = {"tf_errors": 0.0, "tf_states": 0.0, "fr_errors": 0.0, "fr_states": 0.0}
    was_training = model.training
    model.eval()
    for begin in range(0, len(dataset), batch_size):
        rows = dataset[begin : begin + batch_size]
        input_ids = pad_batch(rows["input_ids"], pad)
        references, ref_lengths = references_tensor(prepared, rows["labels"])
        batch = input_ids.shape[0]
        # Teacher forcing: decoder input = [start] + reference; states 0..m (m: stop).
        targets = torch.cat([references, torch.full((batch, 1), pad)], dim=1)
        targets[torch.arange(batch), ref_lengths] = eos
        labels = torch.where(
            torch.arange(targets.shape[1])[None, :] <= ref_lengths[:, None], targets, IGNORE_INDEX
        )
        logits = (
            model(
                input_ids=input_ids.to(device),
                attention_mask=(input_ids != pad).long().to(device),
                labels=labels.to(device),
            )
            .logits.float()
            .cpu()
        )
        tf_actions = masked_argmax(mask, input_ids, references, logits)
        tf_labels = prepared.oracle.label(references, ref_lengths, references, ref_lengths)
        states = tf_labels.num_states
        actions = torch.full((batch, states), pad, dtype=torch.long)
        width = min(states, tf_actions.shape[1])
        actions[:, :width] = tf_actions[:, :width]
        ok = tf_labels.is_optimal(actions) | ~tf_labels.valid
        counts["tf_errors"] += float((~ok).sum())
        counts["tf_states"] += float(tf_labels.valid.sum())
        # Free running: the policy's own outputs, each action judged on its own prefix.
        own = [list(o) for o in outputs[begin : begin + batch]]
        content = torch.tensor([len(o) for o in own])
        tokens = pad_batch([o + [eos] for o in own], pad)
        fr_labels = prepared.oracle.label(tokens, content, references, ref_lengths)
        fr_actions = torch.full((batch, fr_labels.num_states), pad, dtype=torch.long)
        fr_actions[:, : tokens.shape[1]] = tokens
        # An output cut at the maximum length counts as stopped there (its last action EOS).
        ok = fr_labels.is_optimal(fr_actions) | ~fr_labels.valid
        counts["fr_errors"] += float((~ok).sum())
        counts["fr_states"] += float(fr_labels.valid.sum())
    if was_training:
        model.train()
    tf = counts["tf_errors"] / max(counts["tf_states"], 1.0)
    fr = counts["fr_errors"] / max(counts["fr_states"], 1.0)
    return {"tf_error": tf, "fr_error": fr, "error_gap": fr - tf}


# ---------------------------------------------------------------------- run folders
def save_run(
    prepared: Prepared,
    output_dir: str | os.PathLike[str],
    metrics: dict[str, Any],
    records: Sequence[dict[str, Any]] = (),
) -> Path:
    """Write model, tokenizer, final config, metrics and per-example predictions."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    prepared.model.save_pretrained(out)
    prepared.tokenizer.save_pretrained(out / TOKENIZER_DIR)
    # The tokenizer at the top level too, so AutoTokenizer.from_pretrained(run) works.
    prepared.tokenizer.save_pretrained(out)
    write_json_atomic(out / "config.seqil.json", json.loads(prepared.config.to_json_string()))
    if records:
        tmp = out / "predictions.jsonl.tmp"
        with tmp.open("w", encoding="utf-8") as handle:
            for record in records:
                handle.write(json.dumps(record, ensure_ascii=False) + "\n")
        os.replace(tmp, out / "predictions.jsonl")
    from seqil.models.card import model_card

    card = out / "README.md.tmp"
    card.write_text(
        model_card(json.loads(prepared.config.to_json_string()), metrics), encoding="utf-8"
    )
    os.replace(card, out / "README.md")
    # metrics.json last: its presence marks a finished run.
    write_json_atomic(out / "metrics.json", metrics)
    return out


def write_json_atomic(path: str | os.PathLike[str], payload: Any) -> None:
    """Write JSON through a temporary file and a rename, so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def check_not_clobbering(config: ImitationConfig) -> None:
    """Refuse to overwrite a finished run unless resuming or explicitly overwriting."""
    out = Path(config.output_dir or "")
    if (out / "metrics.json").exists() and not config.resume and not config.overwrite_output_dir:
        raise SeqilError(
            f"{out} already holds a finished run; pass --resume to continue it, "
            "--overwrite-output-dir to replace it, or another --output-dir"
        )
