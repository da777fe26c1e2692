"""Disagreement-regularized imitation learning (dril) on the token-level MDP (Brantley, Sun
and Henaff 2020, "Disagreement-Regularized Imitation Learning", Alg. 1; docs/design.md
§4.11.4).

1. **Ensemble.** E policies π_1 … π_E (``ensemble_size``, default 5), each a copy of the
   starting policy's architecture trained by behaviour cloning — seqil's BC trainer,
   ``make_trainer`` — for ``ensemble_epochs`` epochs on its own bootstrap resample of the
   training demonstrations (N examples drawn with replacement from the N). A member starts
   from fresh random weights when the run builds its policy (no ``--model``: the paper's
   independently initialised networks) and from the starting policy's weights when
   ``--model`` names one (re-initialising a pretrained model would throw its pretraining
   away); ``ensemble_init`` overrides this. Member e's initial weights, resample and data
   order come from seeds derived from (``seed``, e) alone, so a member is the same whatever
   E is. The ensemble is trained once, before any policy update, and never again.
2. **Uncertainty cost.** C_U(s, a) = Var_e π_e(a | s), the variance over the members of
   each one's probability of the action, its softmax restricted to the task's allowed
   actions (the test-time policy's distribution), members in eval mode. The variance is the
   sample variance (1 / (E − 1)), as the authors' code computes it (``np.cov``); the
   clipping below does not depend on the factor.
3. **Clipping.** C_clip(s, a) = −1 if C_U(s, a) ≤ q_a, else +1. By default
   (``dril_threshold`` = ``per_action``) q_a is one quantile per action, as the authors'
   ``policy_variance`` computes it: the ``dril_quantile`` quantile (paper: 0.98) of
   C_U(s, a) over the demonstration states s (reference prefixes, EOS included) where a is
   allowed — every allowed action at every state, not only the expert's. An action allowed
   at no demonstration state falls back to the single q below. ``single`` keeps one q: the
   quantile of C_U over the expert's own pairs (s, y*), as the paper's text states it;
   it is the cheap rule where nearly the whole vocabulary is allowed (summarisation: the
   per-action rule holds states × vocabulary values). Both are computed once, after the
   ensemble is trained. The policy's reward is r = −C_clip: +1 where the ensemble agrees
   about the action as much as it does at 98 % of the demonstration states, −1 where it
   disagrees more — the states and actions the demonstrations do not cover.
4. **Update.** One BC minibatch step and one policy-gradient step on C_clip, alternating
   in the same optimizer: ``token_rl`` with ``rl_steps`` = ``bc_steps`` = 1, fixed (dril is
   BC-regularised by construction; there is no bc-dril).

The ensemble is state worth keeping: members are saved as they finish in the run folder,
``ensemble/member-<e>/`` (``save_pretrained``), with ``ensemble/manifest.json`` (format
version, E, epochs, learning rate, initialisation, seeds, which members are finished, and
q). A run with ``--resume`` loads the finished members of a matching manifest and trains
only the missing ones; without ``--resume`` the folder is cleared and the ensemble
retrained. Each RL step runs every member once over the step's expert and sampled rows
together (one teacher-forced forward per member per step, no gradient, float32).
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from seqil.algorithms.features import StateFeatures
from seqil.algorithms.reward_learning.token_rl import (
    PairBatch,
    TokenRLConfig,
    decoder_inputs,
    masked_mean,
    train_token_rl,
)
from seqil.algorithms.rl.common import masked_log_probs
from seqil.algorithms.setup import Prepared
from seqil.errors import SeqilError
from seqil.mdp.actions import state_masks
from seqil.mdp.batching import IGNORE_INDEX

ENSEMBLE_DIR = "ensemble"
THRESHOLD_RULES = ("per_action", "single")
MANIFEST_FILE = "manifest.json"
FORMAT_VERSION = 1
INITS = ("auto", "fresh", "copy")
SEED_STREAMS = ("init", "bootstrap", "train")
"""What a member's seeds are for: its fresh initial weights, its bootstrap resample, and
its Trainer's ``seed`` (dropout, data order)."""


@dataclass
class DRILConfig(TokenRLConfig):
    """DRIL: the shared token-level RL options (one RL step, one BC step) plus the
    ensemble's."""

    algo: str = field(default="dril", metadata={"help": "the learner"})
    bc_steps: int = field(
        default=1, metadata={"help": "BC steps per RL step: 1, fixed (DRIL alternates them)"}
    )
    ensemble_size: int = field(default=5, metadata={"help": "E, the ensemble's members (>= 2)"})
    ensemble_epochs: float = field(
        default=10.0, metadata={"help": "BC epochs of each member on its bootstrap resample"}
    )
    ensemble_learning_rate: float | None = field(
        default=None, metadata={"help": "the members' BC learning rate (unset: learning_rate)"}
    )
    ensemble_init: str = field(
        default="auto",
        metadata={
            "help": "members' initial weights: fresh (random, per member), copy (the starting "
            "policy's) or auto (fresh without --model, copy with it)"
        },
    )
    dril_quantile: float = field(
        default=0.98,
        metadata={"help": "q is this quantile of the cost on the demonstrations, in (0, 1)"},
    )
    dril_threshold: str = field(
        default="per_action",
        metadata={
            "help": "per_action: one q per action over the demonstration states where it is "
            "allowed (the authors' policy_variance); single: one q over the expert's pairs"
        },
    )

    def __post_init__(self) -> None:
        if self.rl_steps != 1 or self.bc_steps != 1:
            raise SeqilError(
                "dril alternates one policy-gradient step and one BC step: rl_steps and "
                f"bc_steps must both be 1, got rl_steps={self.rl_steps} bc_steps={self.bc_steps}"
            )
        if self.ensemble_size < 2:
            raise SeqilError(
                f"ensemble_size must be >= 2 (one member has no variance), got {self.ensemble_size}"
            )
        if not (math.isfinite(self.ensemble_epochs) and self.ensemble_epochs > 0):
            raise SeqilError(f"ensemble_epochs must be > 0, got {self.ensemble_epochs}")
        rate = self.ensemble_learning_rate
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise SeqilError(f"ensemble_learning_rate must be > 0 when set, got {rate}")
        if self.ensemble_init not in INITS:
            raise SeqilError(
                f"ensemble_init must be one of {', '.join(INITS)}, got {self.ensemble_init!r}"
            )
        if not 0.0 < self.dril_quantile < 1.0:
            raise SeqilError(f"dril_quantile must be in (0, 1), got {self.dril_quantile}")
        if self.dril_threshold not in THRESHOLD_RULES:
            raise SeqilError(
                f"dril_threshold must be one of {', '.join(THRESHOLD_RULES)}, got "
                f"{self.dril_threshold!r}"
            )
        super().__post_init__()

    def resolved_init(self) -> str:
        """``fresh`` or ``copy`` (``auto``: fresh without ``--model``, copy with it)."""
        if self.ensemble_init != "auto":
            return self.ensemble_init
        return "fresh" if self.model is None else "copy"


# ---------------------------------------------------------------------- by-hand pieces
def ensemble_variance(probs: torch.Tensor) -> torch.Tensor:
    """C_U = the sample variance over the members (dim 0) of π_e(a | s): [E, ...] → [...]."""
    if probs.shape[0] < 2:
        raise SeqilError(f"the ensemble variance needs >= 2 members, got {probs.shape[0]}")
    return probs.var(dim=0, correction=1)


def clipped_cost(variance: torch.Tensor, threshold: float | torch.Tensor) -> torch.Tensor:
    """C_clip = −1 where C_U ≤ q, +1 where C_U > q (the policy's reward is −C_clip);
    ``threshold`` is one q or a tensor of q's broadcast against ``variance``."""
    return torch.where(variance <= threshold, -torch.ones_like(variance), torch.ones_like(variance))


def per_action_thresholds(
    actions: torch.Tensor, variances: torch.Tensor, quantile: float, vocab: int, fallback: float
) -> torch.Tensor:
    """[V] q_a = the ``quantile`` quantile of the variances observed for action a (``actions``
    [N] ids, ``variances`` [N]: one entry per allowed action per demonstration state), as
    ``np.quantile``; ``fallback`` for an action with no entry."""
    import numpy as np

    out = np.full(vocab, float(fallback))
    ids = actions.detach().reshape(-1).cpu().numpy()
    values = variances.detach().reshape(-1).double().cpu().numpy()
    order = np.argsort(ids, kind="stable")
    ids, values = ids[order], values[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if ids.size else np.array([], int)
    for begin, end in zip(starts, np.r_[starts[1:], ids.size], strict=True):
        out[ids[begin]] = float(np.quantile(values[begin:end], quantile))
    return torch.from_numpy(out)


def quantile_threshold(values: torch.Tensor, quantile: float) -> float:
    """q = the ``quantile`` quantile of ``values`` (linear interpolation, as ``np.quantile``,
    which the authors' code uses)."""
    import numpy as np

    flat = values.detach().reshape(-1).double().cpu().numpy()
    if flat.size == 0:
        raise SeqilError("no expert pairs to set DRIL's threshold from (empty training split?)")
    return float(np.quantile(flat, quantile))


def member_seeds(seed: int, index: int) -> dict[str, int]:
    """Member ``index``'s 31-bit seeds, one per ``SEED_STREAMS`` entry, hashed from (run seed,
    member) by NumPy's ``SeedSequence`` — distinct members and runs draw unrelated streams,
    and a member's seeds do not depend on E."""
    import numpy as np

    if index < 0:
        raise SeqilError(f"member index must be >= 0, got {index}")
    entropy = [int(seed) % 2**64, int(index), 0x4452494C]  # "DRIL"
    states = np.random.SeedSequence(entropy).generate_state(len(SEED_STREAMS), dtype=np.uint32)
    return {name: int(value >> 1) for name, value in zip(SEED_STREAMS, states, strict=True)}


def bootstrap_indices(size: int, seed: int) -> list[int]:
    """``size`` row indices drawn uniformly with replacement from range(size)."""
    import numpy as np

    if size < 1:
        raise SeqilError("cannot bootstrap an empty training split")
    return np.random.default_rng(seed).integers(0, size, size=size).tolist()


@torch.no_grad()
def member_probabilities(
    members: Sequence[torch.nn.Module],
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    actions: torch.Tensor,
    mask: torch.Tensor,
    task_actions: Any,
    start_id: int,
    pad_id: int,
) -> torch.Tensor:
    """[E, B, T] π_e(a_t | s_t) of every member for action sequences ``actions`` [B, T]
    (valid where ``mask``; 0 elsewhere), each member's softmax restricted to the task's
    allowed actions; members in eval mode, float32, no gradient."""
    device = input_ids.device
    actions = torch.where(mask, actions, torch.full_like(actions, pad_id))
    decoder = decoder_inputs(actions, start_id, pad_id)
    allowed = None
    out = []
    with torch.autocast(device_type=device.type, enabled=False):
        for member in members:
            member.to(device)
            logits = member(
                input_ids=input_ids, attention_mask=attention_mask, decoder_input_ids=decoder
            ).logits
            if allowed is None:  # the same mask for every member: built once
                vocab = logits.shape[-1]
                allowed = state_masks(task_actions, input_ids, actions, actions.shape[1], vocab)
                allowed = allowed.to(logits.device)
            picked, _ = masked_log_probs(logits, actions, allowed)
            probs = picked.exp()
            out.append(torch.where(mask, probs, torch.zeros_like(probs)))
    return torch.stack(out)


def _stack_rows(batches: Sequence[PairBatch], pad_id: int) -> tuple[torch.Tensor, ...]:
    """The rows of several pair batches as one (sources and actions padded to the widest)."""
    source = max(b.input_ids.shape[1] for b in batches)
    steps = max(b.actions.shape[1] for b in batches)

    def pad(x: torch.Tensor, width: int, value: Any) -> torch.Tensor:
        extra = width - x.shape[1]
        if extra == 0:
            return x
        return torch.cat(
            [x, torch.full((x.shape[0], extra), value, dtype=x.dtype, device=x.device)], 1
        )

    return (
        torch.cat([pad(b.input_ids, source, pad_id) for b in batches]),
        torch.cat([pad(b.attention_mask, source, 0) for b in batches]),
        torch.cat([pad(b.actions, steps, pad_id) for b in batches]),
        torch.cat([pad(b.mask, steps, False) for b in batches]),
    )


# ---------------------------------------------------------------------- the reward model
class EnsembleDisagreement:
    """r(s, a) = −C_clip(s, a) from a fixed ensemble (module docstring).

    ``update`` trains nothing (the ensemble is fixed); it runs every member once over the
    expert's and the samples' rows together, reports the costs, and keeps the samples'
    variance for the ``rewards`` call that follows. ``state_dict`` holds q and its quantile
    level; the members themselves are saved under ``ensemble/``.

    Args:
        members: the E trained policies.
        task_actions: the task's allowed actions (``Prepared.action_mask()``).
        threshold: q.
        quantile: the level q was taken at.
        start_id, pad_id: the decoder start and padding ids.
    """

    uses_policy_log_probs = False
    uses_features = False

    def __init__(
        self,
        members: Sequence[torch.nn.Module],
        task_actions: Any,
        threshold: float,
        quantile: float,
        start_id: int,
        pad_id: int,
        ensemble_steps: int = 0,
    ) -> None:
        if len(members) < 2:
            raise SeqilError(f"DRIL needs >= 2 ensemble members, got {len(members)}")
        self.ensemble_steps = int(ensemble_steps)
        self.members = [m.eval().requires_grad_(False) for m in members]
        self.task_actions = task_actions
        self.threshold: float | torch.Tensor = (
            threshold.double() if isinstance(threshold, torch.Tensor) else float(threshold)
        )
        self.quantile = float(quantile)
        self.start_id, self.pad_id = int(start_id), int(pad_id)
        self._cached: tuple[PairBatch, torch.Tensor] | None = None

    def extra_metrics(self) -> dict[str, float]:
        """What ``metrics.json`` adds: the members' BC steps (every step counts)."""
        return {"ensemble_steps": float(self.ensemble_steps)}

    def variances(self, *batches: PairBatch) -> list[torch.Tensor]:
        """C_U [B_i, T_i] of each batch's pairs (0 where its mask is off), from one forward
        per member over all the batches' rows."""
        input_ids, attention, actions, mask = _stack_rows(batches, self.pad_id)
        probs = member_probabilities(
            self.members, input_ids, attention, actions, mask,
            self.task_actions, self.start_id, self.pad_id,
        )  # fmt: skip
        variance = torch.where(mask, ensemble_variance(probs), torch.zeros_like(probs[0]))
        out, row = [], 0
        for batch in batches:
            rows, steps = batch.actions.shape
            out.append(variance[row : row + rows, :steps])
            row += rows
        return out

    def update(self, expert: PairBatch, policy: PairBatch) -> dict[str, float]:
        expert_var, policy_var = self.variances(expert, policy)
        self._cached = (policy, policy_var)
        expert_cost = clipped_cost(expert_var, self.thresholds(expert.actions))
        policy_cost = clipped_cost(policy_var, self.thresholds(policy.actions))
        return {
            "expert_variance": float(masked_mean(expert_var, expert.mask)),
            "policy_variance": float(masked_mean(policy_var, policy.mask)),
            "expert_cost": float(masked_mean(expert_cost, expert.mask)),
            "policy_cost": float(masked_mean(policy_cost, policy.mask)),
            "threshold": float(masked_mean(self.thresholds(policy.actions), policy.mask)),
        }

    @torch.no_grad()
    def rewards(self, policy: PairBatch) -> torch.Tensor:
        if self._cached is not None and self._cached[0] is policy:
            variance = self._cached[1]
        else:
            (variance,) = self.variances(policy)
        reward = -clipped_cost(variance, self.thresholds(policy.actions))
        return torch.where(policy.mask, reward, torch.zeros_like(reward))

    def thresholds(self, actions: torch.Tensor) -> torch.Tensor:
        """[B, T] q for each action of ``actions`` (one q, or q_a per action), float32."""
        if isinstance(self.threshold, torch.Tensor):
            table = self.threshold.to(device=actions.device, dtype=torch.float32)
            return table[actions.clamp(min=0, max=table.numel() - 1)]
        return torch.full(actions.shape, self.threshold, device=actions.device)

    def state_dict(self) -> dict[str, torch.Tensor]:
        threshold = self.threshold
        if not isinstance(threshold, torch.Tensor):
            threshold = torch.tensor([threshold], dtype=torch.float64)
        return {
            "threshold": threshold,
            "quantile": torch.tensor([self.quantile], dtype=torch.float64),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if "threshold" not in state:
            raise SeqilError("the saved reward model is not DRIL's (no threshold)")
        saved = state["threshold"].reshape(-1).double()
        self.threshold = float(saved[0]) if saved.numel() == 1 else saved
        if "quantile" in state:
            self.quantile = float(state["quantile"].reshape(-1)[0])


# ---------------------------------------------------------------------- the ensemble
def ensemble_dir(output_dir: str | os.PathLike[str]) -> Path:
    return Path(output_dir) / ENSEMBLE_DIR


def member_dir(output_dir: str | os.PathLike[str], index: int) -> Path:
    return ensemble_dir(output_dir) / f"member-{index}"


def _identity(prepared: Prepared, config: DRILConfig) -> dict[str, Any]:
    """What defines a member besides its index: a saved member is reused only when these
    match (``--resume`` with other ensemble options is refused)."""
    return {
        "format_version": FORMAT_VERSION,
        "algo": "dril",
        "task": config.task,
        "seed": int(config.seed),
        "model": config.model,
        "init": config.resolved_init(),
        "epochs": float(config.ensemble_epochs),
        "learning_rate": float(config.ensemble_learning_rate or config.learning_rate),
        "train_examples": len(prepared.train),
    }


def read_manifest(path: Path) -> dict[str, Any]:
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise SeqilError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(payload, dict) or "format_version" not in payload:
        raise SeqilError(f"{path}: not a seqil DRIL ensemble manifest")
    if payload["format_version"] != FORMAT_VERSION:
        raise SeqilError(
            f"{path}: format version {payload['format_version']}; this seqil reads version "
            f"{FORMAT_VERSION}"
        )
    return payload


def _write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    from seqil.algorithms.distributed import is_main
    from seqil.runs import write_json_atomic

    if is_main():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, manifest)


def open_manifest(prepared: Prepared, config: DRILConfig) -> dict[str, Any]:
    """The manifest to continue (``--resume`` and a matching one on disk) or a fresh one
    (an old ensemble folder is cleared)."""
    from seqil.algorithms.distributed import barrier, is_main

    root = ensemble_dir(config.output_dir)
    path = root / MANIFEST_FILE
    identity = _identity(prepared, config)
    if config.resume and path.is_file():
        manifest = read_manifest(path)
        saved = {key: manifest.get(key) for key in identity}
        if saved != identity:
            diff = ", ".join(
                f"{key}={saved[key]!r} (now {identity[key]!r})"
                for key in identity
                if saved[key] != identity[key]
            )
            raise SeqilError(
                f"{path}: the saved ensemble was built with {diff}; resume with the same "
                "ensemble options, or start afresh without --resume"
            )
        manifest.setdefault("members", [])
        return manifest
    if root.exists() and is_main():
        shutil.rmtree(root)
    barrier()
    return {**identity, "ensemble_size": 0, "seeds": [], "members": [], "threshold": None}


def initial_member(model: torch.nn.Module, init: str, seed: int) -> torch.nn.Module:
    """A member before training: the starting policy's weights (``copy``) or the same
    architecture with fresh random weights drawn from ``seed`` (``fresh``)."""
    if init == "copy":
        return copy.deepcopy(model).cpu().train()
    with torch.random.fork_rng(devices=[]):  # the run's global RNG stays untouched
        torch.manual_seed(int(seed))
        return type(model)(copy.deepcopy(model.config)).train()


def member_args(config: DRILConfig, folder: Path, seed: int) -> Any:
    """The Trainer arguments of one member's BC: the run's, with the member's seed, epochs
    and learning rate, no checkpoints, no reporting, no hub upload (the run's own
    ``save_steps`` checkpoints must stay the policy's)."""
    from transformers.trainer_utils import SaveStrategy

    args = copy.copy(config)
    args.seed = seed
    args.max_steps = -1
    args.num_train_epochs = config.ensemble_epochs
    args.learning_rate = config.ensemble_learning_rate or config.learning_rate
    args.output_dir = str(folder)
    args.save_strategy = SaveStrategy.NO
    args.load_best_model_at_end = False
    args.push_to_hub = False
    args.report_to = []
    return args


def train_member(prepared: Prepared, config: DRILConfig, index: int) -> tuple[Any, int]:
    """Member ``index`` trained by BC on its bootstrap resample; (model, gradient steps)."""
    seeds = member_seeds(config.seed, index)
    member = initial_member(prepared.model, config.resolved_init(), seeds["init"])
    rows = bootstrap_indices(len(prepared.train), seeds["bootstrap"])
    dataset = prepared.train.select(rows).select_columns(["input_ids", "labels"])
    from seqil.algorithms.trainer import make_trainer

    work = ensemble_dir(config.output_dir) / f"member-{index}.work"
    args = member_args(config, work, seeds["train"])
    trainer = make_trainer(replace(prepared, model=member), dataset, args=args)
    result = trainer.train()
    del trainer
    if work.exists():
        shutil.rmtree(work, ignore_errors=True)
    return member.eval().requires_grad_(False), int(result.global_step)


def _save_member(model: Any, target: Path) -> None:
    """``save_pretrained`` into a temporary folder renamed into place (rank 0 only)."""
    from seqil.algorithms.distributed import is_main

    if not is_main():
        return
    tmp = target.with_name(target.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    target.parent.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(tmp))
    if target.exists():
        shutil.rmtree(target)
    os.replace(tmp, target)


def member_distributions(
    members: Sequence[torch.nn.Module],
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    actions: torch.Tensor,
    task_actions: Any,
    start_id: int,
    pad_id: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """([E, B, T, V] π_e(· | s_t) of every member along the action sequences ``actions``
    [B, T], each softmax restricted to the allowed actions; [B, T, V] the allowed mask):
    float32, no gradient, members in eval mode."""
    device = input_ids.device
    decoder = decoder_inputs(actions, start_id, pad_id)
    allowed = None
    out = []
    with torch.no_grad(), torch.autocast(device_type=device.type, enabled=False):
        for member in members:
            member.to(device)
            logits = member(
                input_ids=input_ids, attention_mask=attention_mask, decoder_input_ids=decoder
            ).logits.float()
            if allowed is None:
                vocab = logits.shape[-1]
                allowed = state_masks(task_actions, input_ids, actions, actions.shape[1], vocab)
                allowed = allowed.to(logits.device)
            logits = logits.masked_fill(~allowed, float("-inf"))
            out.append(torch.softmax(logits, dim=-1).nan_to_num(0.0))
    assert allowed is not None
    return torch.stack(out), allowed


def expert_variances(
    members: Sequence[torch.nn.Module],
    prepared: Prepared,
    batch_size: int,
    device: torch.device | str = "cpu",
    per_action: bool = False,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
    """C_U over the training demonstrations, the members run on ``device``: (the expert
    pairs' C_U(s, y*) [N], flat CPU float64; with ``per_action``, (action ids [M], C_U [M])
    for every allowed action at every demonstration state, else None)."""
    from seqil.algorithms.data import Collator

    device = torch.device(device)
    start = prepared.model.config.decoder_start_token_id
    start_id = prepared.pad_id if start is None else int(start)
    actions = prepared.action_mask()
    collate = Collator(prepared.pad_id)
    rows = prepared.train.select_columns(["input_ids", "labels"])
    # The full distributions are E × B × T × V floats: fewer rows at a time.
    step = min(batch_size, 16) if per_action else batch_size
    out, ids, values = [], [], []
    for begin in range(0, len(rows), step):
        chunk = rows[begin : begin + step]
        batch = collate(
            [{key: chunk[key][i] for key in chunk} for i in range(len(chunk["labels"]))]
        )
        labels = batch["labels"].to(device)
        mask = labels != IGNORE_INDEX
        source = batch["input_ids"].to(device), batch["attention_mask"].to(device)
        if not per_action:
            probs = member_probabilities(
                members, *source, labels, mask, actions, start_id, prepared.pad_id
            )
            out.append(ensemble_variance(probs)[mask].double().cpu())
            continue
        taken = torch.where(mask, labels, torch.full_like(labels, prepared.pad_id))
        dists, allowed = member_distributions(
            members, *source, taken, actions, start_id, prepared.pad_id
        )
        # The variance at the allowed (state, action) entries only: over the whole
        # vocabulary it was most of a NER cell's time (8 tags allowed of ~8k ids).
        index = taken.unsqueeze(0).unsqueeze(-1).expand(dists.shape[0], -1, -1, 1)
        pairs = ensemble_variance(dists.gather(-1, index).squeeze(-1))  # [B, T]
        out.append(pairs[mask].double().cpu())
        where = allowed & mask.unsqueeze(-1)
        ids.append(where.nonzero()[:, 2].cpu())
        values.append(ensemble_variance(dists[:, where]).double().cpu())
    expert = torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)
    if not per_action:
        return expert, None
    return expert, (torch.cat(ids), torch.cat(values))


def _announce_ensemble(prepared: Prepared, config: DRILConfig) -> None:
    """The ensemble's cost, said before it trains: its members' epochs are their own, so
    ``--max-steps`` (the policy's budget) does not bound them."""
    from seqil.algorithms.imitation.dagger import updates_per_epoch

    per_member = math.ceil(config.ensemble_epochs * updates_per_epoch(config, len(prepared.train)))
    bound = f"; --max-steps {config.max_steps} bounds the policy's steps only" if (
        config.max_steps and config.max_steps > 0
    ) else ""  # fmt: skip
    _say(
        f"the ensemble: {config.ensemble_size} members × about {per_member} BC steps "
        f"({config.ensemble_epochs:g} epochs of {len(prepared.train)} examples; shorten it "
        f"with --ensemble-epochs or --ensemble-size){bound}"
    )


def _say(message: str) -> None:
    """One progress line on stderr (rank 0), beside the members' Trainer progress bars."""
    import sys

    from seqil.algorithms.distributed import is_main

    if is_main():
        print(f"dril: {message}", file=sys.stderr, flush=True)


def build_ensemble(
    prepared: Prepared, config: DRILConfig
) -> tuple[list[torch.nn.Module], float | torch.Tensor, int]:
    """The E members (trained, or loaded from a resumed run's ``ensemble/``), q, and the
    members' gradient steps in all (from the manifest for loaded ones)."""
    from seqil.algorithms.distributed import barrier

    root = ensemble_dir(config.output_dir)
    path = root / MANIFEST_FILE
    manifest = open_manifest(prepared, config)
    records = {int(r["index"]): r for r in manifest["members"]}
    members: list[torch.nn.Module] = []
    _announce_ensemble(prepared, config)
    for index in range(config.ensemble_size):
        record, folder = records.get(index), member_dir(config.output_dir, index)
        if record is not None and record.get("finished") and folder.is_dir():
            members.append(type(prepared.model).from_pretrained(str(folder)).eval())
            _say(f"ensemble member {index + 1}/{config.ensemble_size} loaded from {folder}")
            continue
        _say(
            f"training ensemble member {index + 1}/{config.ensemble_size} by BC on a "
            f"bootstrap resample of {len(prepared.train)} examples"
        )
        model, steps = train_member(prepared, config, index)
        _save_member(model, folder)
        records[index] = {
            "index": index,
            "seeds": member_seeds(config.seed, index),
            "finished": True,
            "steps": steps,
        }
        manifest["members"] = [records[i] for i in sorted(records)]
        manifest["threshold"] = None  # the member set changed
        _write_manifest(path, manifest)
        barrier()
        members.append(model)
    for model in members:
        model.requires_grad_(False)

    manifest["ensemble_size"] = config.ensemble_size
    manifest["seeds"] = [member_seeds(config.seed, i) for i in range(config.ensemble_size)]
    saved = manifest.get("threshold")
    wanted = {
        "quantile": float(config.dril_quantile),
        "members": config.ensemble_size,
        "rule": config.dril_threshold,
    }
    threshold: float | torch.Tensor
    if isinstance(saved, dict) and {k: saved.get(k) for k in wanted} == wanted:
        value = saved["value"]
        threshold = (
            torch.tensor(value, dtype=torch.float64) if isinstance(value, list) else float(value)
        )
    else:
        per_action = config.dril_threshold == "per_action"
        values, entries = expert_variances(
            members, prepared, config.per_device_eval_batch_size, config.device, per_action
        )
        single = quantile_threshold(values, config.dril_quantile)
        threshold = single
        if entries is not None:
            vocab = int(prepared.model.config.vocab_size)
            threshold = per_action_thresholds(*entries, config.dril_quantile, vocab, single)
        stored = threshold.tolist() if isinstance(threshold, torch.Tensor) else threshold
        manifest["threshold"] = {**wanted, "value": stored, "pairs": int(values.numel())}
        if entries is None:
            _say(
                f"q = {single:.4g}, the {config.dril_quantile} quantile of the ensemble's "
                f"variance over {values.numel()} expert pairs"
            )
        else:
            seen = int(torch.unique(entries[0]).numel())
            _say(
                f"q_a: the {config.dril_quantile} quantile of each action's ensemble "
                f"variance over the demonstration states ({entries[0].numel()} values, "
                f"{seen} actions; {single:.4g} for the others)"
            )
    _write_manifest(path, manifest)
    barrier()
    steps = sum(int(records[i].get("steps") or 0) for i in range(config.ensemble_size))
    return members, threshold, steps


def make_reward_model(
    prepared: Prepared, config: DRILConfig, features: StateFeatures
) -> EnsembleDisagreement:
    """Train (or load) the ensemble and set q; the factory ``train_token_rl`` calls."""
    members, threshold, steps = build_ensemble(prepared, config)
    return EnsembleDisagreement(
        members,
        prepared.action_mask(),
        threshold,
        config.dril_quantile,
        start_id=features.start_id,
        pad_id=prepared.pad_id,
        ensemble_steps=steps,
    )


def train(config: DRILConfig) -> dict[str, Any]:
    """Train the ensemble (or load it), then alternate BC and policy-gradient steps on the
    clipped disagreement cost; return the dev metrics."""
    return train_token_rl(config, make_reward_model)


__all__ = [
    "DRILConfig",
    "EnsembleDisagreement",
    "bootstrap_indices",
    "build_ensemble",
    "clipped_cost",
    "ensemble_variance",
    "make_reward_model",
    "member_probabilities",
    "member_seeds",
    "quantile_threshold",
    "train",
    "train_member",
]
