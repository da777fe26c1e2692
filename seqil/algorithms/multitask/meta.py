"""Meta-imitation over a task family: what MAML, first-order MAML and Reptile share.

One-shot imitation by meta-learning (Finn et al. 2017; docs/design.md §4.15): learn an
initialisation θ from which a few gradient steps on k demonstrations of a new task give a
good policy. Every outer step draws a meta-batch of tasks from the family (by the family's
task probabilities), and for each task a support set and a disjoint query set of its
training demonstrations; the **inner loop** adapts θ to the task by ``inner_steps`` SGD
steps on the support set,

    θ'_0 = θ,   θ'_{j+1} = θ'_j − α ∇ L_support(θ'_j),

with L the behaviour-cloning loss (mean token cross-entropy on the demonstrations; with
``inner_learner: dagger`` the support set is first rolled in by the current policy and
relabelled by the task's oracle, DAgger's data on those sources). The learners differ in the
outer update:

- MAML (``maml.py``): g = ∇_θ L_query(θ'(θ)), through the inner steps (second order);
- first-order MAML (``fomaml.py``): g = ∇_θ' L_query(θ') taken at the adapted weights;
- Reptile (``reptile.py``): no query loss, θ ← θ + ε · mean_tasks(θ' − θ) (Nichol et al.
  2018, Algorithm 2).

MAML and FOMAML average g over the meta-batch and take an Adam step (``learning_rate``).
The inner loop is functional (``torch.func.functional_call`` on a dict of weights), so the
module's own parameters are θ throughout and only the outer update changes them.

Steps: ``max_steps`` outer steps; every outer step costs ``meta_batch`` × (``inner_steps`` +
1) forward–backward passes (Reptile: × ``inner_steps``), reported as ``gradient_passes`` —
the count a comparison at equal steps uses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from seqil.algorithms.config import ImitationConfig
from seqil.algorithms.data import Collator
from seqil.algorithms.multitask.common import set_family_task
from seqil.algorithms.setup import Prepared
from seqil.errors import SeqilError
from seqil.mdp.batching import IGNORE_INDEX
from seqil.tasks.family import task_probabilities

Params = dict[str, torch.Tensor]
LossFn = Callable[[Params, Mapping[str, torch.Tensor]], torch.Tensor]
"""``loss(params, batch)``: the loss of the model evaluated with weights ``params``."""

INNER_LEARNERS = ("bc", "dagger")


@dataclass
class MetaConfig(ImitationConfig):
    """Options every meta-learner shares (``max_steps`` counts outer steps)."""

    family: str | None = field(
        default=None, metadata={"help": "the family file the tasks are drawn from"}
    )
    inner_steps: int = field(default=3, metadata={"help": "SGD steps of the inner loop"})
    inner_lr: float = field(default=0.1, metadata={"help": "α: the inner loop's SGD step size"})
    support_size: int = field(
        default=8, metadata={"help": "demonstrations of a task the inner loop adapts on"}
    )
    query_size: int = field(
        default=8, metadata={"help": "demonstrations of the task the outer loss is taken on"}
    )
    meta_batch: int = field(default=4, metadata={"help": "tasks per outer step"})
    inner_learner: str = field(
        default="bc",
        metadata={
            "help": "bc: the inner loop clones the support demonstrations; dagger: it "
            "trains on the current policy's roll-ins of the support sources, relabelled by "
            "the task's oracle (mixed with the expert by inner_beta)"
        },
    )
    inner_beta: float = field(
        default=0.5, metadata={"help": "dagger inner loop: the expert's share β of a roll-in"}
    )
    task_sampling: str = field(
        default="proportional",
        metadata={"help": "how tasks are drawn: proportional (p_i ∝ w_i n_i) or temperature"},
    )
    sampling_temperature: float = field(
        default=1.0, metadata={"help": "T of temperature sampling: p_i ∝ (w_i n_i)^(1/T)"}
    )
    max_steps: int = field(default=200, metadata={"help": "outer (meta) steps"})

    def __post_init__(self) -> None:
        for name in ("inner_steps", "support_size", "meta_batch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SeqilError(f"{name} must be an int >= 1, got {value!r}")
        if not isinstance(self.query_size, int) or self.query_size < 0:
            raise SeqilError(f"query_size must be an int >= 0, got {self.query_size!r}")
        if not (math.isfinite(self.inner_lr) and self.inner_lr > 0):
            raise SeqilError(f"inner_lr must be > 0, got {self.inner_lr}")
        if self.inner_learner not in INNER_LEARNERS:
            raise SeqilError(
                f"inner_learner must be one of {', '.join(INNER_LEARNERS)}, got "
                f"{self.inner_learner!r}"
            )
        if not 0.0 <= self.inner_beta <= 1.0:
            raise SeqilError(f"inner_beta must be in [0, 1], got {self.inner_beta}")
        if self.task_sampling not in ("proportional", "temperature"):
            raise SeqilError(
                f"task_sampling must be proportional or temperature, got {self.task_sampling!r}"
            )
        if not self.sampling_temperature > 0:
            raise SeqilError(f"sampling_temperature must be > 0, got {self.sampling_temperature}")
        if self.max_steps is None or self.max_steps < 1:
            raise SeqilError(f"max_steps (outer steps) must be >= 1, got {self.max_steps}")
        set_family_task(self, "tasks/multitask/families/meta_train.yaml")
        super().__post_init__()


# ---------------------------------------------------------------------------- pure parts


def named_params(model: torch.nn.Module) -> Params:
    """θ as a dict of the module's own (trainable) parameters."""
    return {name: p for name, p in model.named_parameters() if p.requires_grad}


def inner_adapt(
    params: Params,
    loss_fn: LossFn,
    batches: Sequence[Mapping[str, torch.Tensor]],
    inner_lr: float,
    *,
    second_order: bool,
) -> Params:
    """θ' after ``len(batches)`` SGD steps θ'_{j+1} = θ'_j − α ∇ L(θ'_j; batch_j).

    ``second_order``: keep the graph through every step, so that θ' is a differentiable
    function of ``params`` (MAML); otherwise every step starts from detached weights and θ'
    is a constant (first-order MAML, Reptile). A parameter the loss does not reach keeps its
    value (zero gradient).
    """
    current = dict(params)
    for batch in batches:
        loss = loss_fn(current, batch)
        names = [n for n, p in current.items() if p.requires_grad]
        grads = torch.autograd.grad(
            loss, [current[n] for n in names], create_graph=second_order, allow_unused=True
        )
        updated = dict(current)
        for name, grad in zip(names, grads, strict=True):
            if grad is None:
                continue
            step = current[name] - inner_lr * grad
            updated[name] = step if second_order else step.detach().requires_grad_(True)
        current = updated
    return current


def maml_gradient(
    params: Params, adapted: Params, query_loss: torch.Tensor
) -> dict[str, torch.Tensor]:
    """∇_θ L_query(θ'(θ)): ``adapted`` built with ``second_order=True`` from ``params``."""
    names = list(params)
    grads = torch.autograd.grad(query_loss, [params[n] for n in names], allow_unused=True)
    return {n: torch.zeros_like(params[n]) if g is None else g
            for n, g in zip(names, grads, strict=True)}  # fmt: skip


def first_order_gradient(adapted: Params, query_loss: torch.Tensor) -> dict[str, torch.Tensor]:
    """∇_θ' L_query(θ'): the query loss's gradient at the adapted weights (FOMAML)."""
    names = [n for n, p in adapted.items() if p.requires_grad]
    grads = torch.autograd.grad(query_loss, [adapted[n] for n in names], allow_unused=True)
    return {n: torch.zeros_like(adapted[n]) if g is None else g
            for n, g in zip(names, grads, strict=True)}  # fmt: skip


def second_order_context() -> Any:
    """Attention kernels that can be differentiated twice: PyTorch's fused CPU / flash
    scaled-dot-product attention has no double backward, so MAML's inner loop runs on the
    plain ("math") kernel, which computes the same attention."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    return sdpa_kernel(SDPBackend.MATH)


@torch.no_grad()
def reptile_update(model: torch.nn.Module, adapted: Sequence[Params], epsilon: float) -> None:
    """θ ← θ + ε · mean_i(θ'_i − θ), in place on ``model``'s parameters."""
    if not adapted:
        raise SeqilError("reptile_update needs at least one task's adapted weights")
    for name, p in named_params(model).items():
        mean = sum(a[name].detach() for a in adapted) / len(adapted)
        p.add_(epsilon * (mean - p))


def bc_loss(model: torch.nn.Module) -> LossFn:
    """The behaviour-cloning loss of ``model`` run with given weights: mean cross-entropy
    over the batch's label tokens (``IGNORE_INDEX`` excluded)."""
    from torch.func import functional_call

    def loss(params: Params, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        labels = batch["labels"]
        inputs = {"input_ids": batch["input_ids"], "attention_mask": batch["attention_mask"]}
        if "decoder_input_ids" in batch:
            inputs["decoder_input_ids"] = batch["decoder_input_ids"]
        else:
            inputs["decoder_input_ids"] = model.prepare_decoder_input_ids_from_labels(
                labels=labels.clamp(min=0)
            )
        logits = functional_call(model, params, args=(), kwargs=inputs).logits
        if logits.dtype in (torch.float16, torch.bfloat16):
            logits = logits.float()  # a half-precision softmax loses the loss's small terms
        return torch.nn.functional.cross_entropy(
            logits.reshape(-1, logits.shape[-1]),
            labels.reshape(-1),
            ignore_index=IGNORE_INDEX,
        )

    return loss


def bc_steps(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    rows: Sequence[Mapping[str, Any]],
    steps: int,
    batch_size: int,
    pad_id: int,
    shuffle: Callable[[int], list[int]],
    desc: str | None = None,
) -> None:
    """``steps`` optimizer steps of the BC loss on ``rows`` (encoded, with ``labels``), in
    place: batches of ``batch_size`` (at most the rows), every row once per pass, each pass
    in the order ``shuffle(n)`` gives (the caller's generator, so runs replay exactly)."""
    from tqdm.auto import tqdm

    loss_fn = bc_loss(model)
    collate = Collator(pad_id)
    device = next(model.parameters()).device
    size = min(batch_size, len(rows))
    order: list[int] = []
    for _ in tqdm(range(steps), desc=desc, leave=False, disable=desc is None):
        if len(order) < size:
            order += shuffle(len(rows))
        chosen, order = order[:size], order[size:]
        batch = {k: v.to(device) for k, v in collate([rows[i] for i in chosen]).items()}
        loss = loss_fn(named_params(model), batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()


# ---------------------------------------------------------------------------- episodes


class Episodes:
    """Draws a meta-batch of tasks and each task's support and query demonstrations.

    Tasks are drawn with the family's probabilities p_i ∝ (w_i n_i)^(1/T), without
    replacement within a meta-batch while tasks remain; a task's support and query sets are
    disjoint draws from its training rows (a task with too few rows for both is refused).
    """

    def __init__(self, prepared: Prepared, config: MetaConfig) -> None:
        import numpy as np

        self.prepared, self.config = prepared, config
        family = prepared.task
        rows = family.row_tasks(prepared.train["input_ids"], prepared.tokenizer)
        self.rows = [np.flatnonzero(np.asarray(rows) == i) for i in range(len(family.members))]
        need = config.support_size + config.query_size
        for member, own in zip(family.members, self.rows, strict=True):
            if len(own) < need:
                raise SeqilError(
                    f"task {member.name!r} has {len(own)} training rows, fewer than "
                    f"support_size + query_size = {need}"
                )
        temperature = config.sampling_temperature if config.task_sampling == "temperature" else 1.0
        self.probabilities = np.asarray(task_probabilities(
            [len(r) for r in self.rows], [m.weight for m in family.members], temperature
        ))  # fmt: skip
        self.rng = np.random.default_rng(config.seed)
        self.collate = Collator(prepared.pad_id)

    def tasks(self) -> list[int]:
        count = min(self.config.meta_batch, int((self.probabilities > 0).sum()))
        return [int(t) for t in self.rng.choice(len(self.rows), size=count, replace=False,
                                                p=self.probabilities)]  # fmt: skip

    def split(self, task: int) -> tuple[Any, Any]:
        """(support, query) rows of ``task``, as encoded dataset slices."""
        size = self.config.support_size + self.config.query_size
        chosen = self.rng.choice(self.rows[task], size=size, replace=False).tolist()
        train = self.prepared.train
        support = train.select(chosen[: self.config.support_size])
        query = train.select(chosen[self.config.support_size :])
        return support, query

    def batch(self, rows: Any, device: torch.device) -> dict[str, torch.Tensor]:
        columns = [
            c for c in ("input_ids", "labels", "decoder_input_ids") if c in rows.column_names
        ]
        features = [{c: row[c] for c in columns} for row in rows]
        return {k: v.to(device) for k, v in self.collate(features).items()}


def support_batches(
    prepared: Prepared, config: MetaConfig, episodes: Episodes, support: Any, seed: int
) -> list[dict[str, torch.Tensor]]:
    """The inner loop's ``inner_steps`` batches: the whole support set at every step —
    cloned as it is (bc), or DAgger's relabelled roll-ins of its sources (dagger)."""
    device = next(prepared.model.parameters()).device
    if config.inner_learner == "dagger":
        from seqil.algorithms.collect import collect

        support = collect(prepared, support, beta=config.inner_beta, seed=seed,
                          desc="inner roll-in")  # fmt: skip
    batch = episodes.batch(support, device)
    return [batch] * config.inner_steps


# ---------------------------------------------------------------------------- the loop


def gradient_outer_step(
    prepared: Prepared, config: MetaConfig, episodes: Episodes, step: int, *, second_order: bool
) -> float:
    """One MAML (``second_order``) or first-order MAML step: each task's query-loss
    gradient — through the inner loop, or at the adapted weights — averaged over the
    meta-batch, then one step of the outer Adam. Returns the mean query loss."""
    model = prepared.model
    optimizer = outer_optimizer(model, config)
    loss_fn = bc_loss(model)
    params = named_params(model)
    device = next(model.parameters()).device
    total = {name: torch.zeros_like(p) for name, p in params.items()}
    tasks = episodes.tasks()
    losses = []
    for i, task in enumerate(tasks):
        support, query = episodes.split(task)
        batches = support_batches(prepared, config, episodes, support, seed=step * 1000 + i)
        if second_order:
            with second_order_context():
                adapted = inner_adapt(params, loss_fn, batches, config.inner_lr,
                                      second_order=True)  # fmt: skip
                query_loss = loss_fn(adapted, episodes.batch(query, device))
                grads = maml_gradient(params, adapted, query_loss)
        else:
            start = {n: p.detach().clone().requires_grad_(True) for n, p in params.items()}
            adapted = inner_adapt(start, loss_fn, batches, config.inner_lr, second_order=False)
            query_loss = loss_fn(adapted, episodes.batch(query, device))
            grads = first_order_gradient(adapted, query_loss)
        for name, grad in grads.items():
            total[name] += grad / len(tasks)
        losses.append(float(query_loss.detach()))
    optimizer.zero_grad(set_to_none=True)
    for name, p in params.items():
        p.grad = total[name]
    optimizer.step()
    return sum(losses) / len(losses)


def outer_optimizer(model: torch.nn.Module, config: MetaConfig) -> torch.optim.Optimizer:
    """The outer Adam, built once per model and kept on it (its moments carry over)."""
    optimizer = getattr(model, "_seqil_meta_optimizer", None)
    if optimizer is None:
        optimizer = torch.optim.Adam(
            [p for p in model.parameters() if p.requires_grad],
            lr=config.learning_rate,
            betas=(config.adam_beta1, config.adam_beta2),
            eps=config.adam_epsilon,
        )
        model._seqil_meta_optimizer = optimizer
    return optimizer


OuterStep = Callable[[Prepared, MetaConfig, Episodes, int], float]
"""``outer_step(prepared, config, episodes, step)``: one meta-update of ``prepared.model``;
returns the step's mean loss (query loss, or the support loss for Reptile)."""


def train_meta(config: MetaConfig, outer_step: OuterStep, passes_per_task: int) -> dict[str, Any]:
    """Prepare the family, run ``max_steps`` outer steps, finish the run (dev metrics per
    task, saved with ``gradient_passes`` and ``outer_steps``)."""
    from tqdm.auto import tqdm

    from seqil.algorithms.setup import prepare
    from seqil.algorithms.trainer import finish_run
    from seqil.runs import check_not_clobbering

    check_not_clobbering(config)
    prepared = prepare(config)
    device = torch.device("cpu" if config.use_cpu or not torch.cuda.is_available() else "cuda")
    prepared.model.to(device).train()
    episodes = Episodes(prepared, config)
    losses: list[float] = []
    bar = tqdm(range(config.max_steps), desc=f"{config.algo} outer steps")
    for step in bar:
        losses.append(outer_step(prepared, config, episodes, step))
        if (step + 1) % max(1, int(config.logging_steps)) == 0:
            recent = losses[-int(config.logging_steps) :]
            bar.set_postfix(loss=f"{sum(recent) / len(recent):.4f}")
    prepared.model.eval()
    passes = config.max_steps * config.meta_batch * passes_per_task
    extra = {
        "outer_steps": float(config.max_steps),
        "gradient_passes": float(passes),
        "final_meta_loss": float(sum(losses[-10:]) / max(1, len(losses[-10:]))),
    }
    return finish_run(prepared, passes, extra)
