"""Lifelong IRL (elirl): tasks arrive one at a time, and each task's reward is a sparse code
on a basis every task shares (Mendez, Shivkumar & Eaton 2018, "Lifelong Inverse
Reinforcement Learning"; the survey seed; docs/design.md §4.17).

The tasks are the members of a family of one task kind, served as one pool
(``seqil.tasks.pooled``: one tokenizer; for NER one tag set, every member's tags): a tag
lattice (NER: WikiANN restricted to entity-type subsets,
``tasks/multitask/families/lifelong_ner.yaml``) or any other kind in the sampled form below
(descrambling per corpus, ``tasks/multitask/families/lifelong_descramble.yaml``). The
order is the family's own or one drawn from the seed. Every task's reward is linear over ONE
set of frozen features — on the lattice the encoder states h_t of a policy trained by BC on
the first task only (``encoder_steps``), or of ``--model`` — so that the tasks' parameters
live in one space:

    r_θ(s_t, y_t) = W_{y_t} · h_t + b_{y_t} + A[y_{t−1}, y_t]   (start / end potentials too),

θ ∈ R^d laid out by ``seqil.models.lattice.linear_crf_size`` over the union tags; a task's
lattice allows only its own tags (the others masked), so its demonstrations say nothing of
the other tags' coordinates. Per task t:

1. **MaxEnt IRL** — θ^(t) = argmin NLL_t(θ) + (ridge/2)‖θ_t‖² (the task's own coordinates),
   the exact CRF negative log-likelihood of its demonstrations (Ziebart et al. 2008; the
   forward algorithm), by full-batch L-BFGS (``irl_steps`` iterations, from zero);
2. **the Hessian** H^(t) of NLL_t at θ^(t), exact on the lattice
   (``seqil.models.lattice.linear_crf_hessian``: the feature counts' covariance), on
   ``hessian_examples`` of its demonstrations; zero on the coordinates the task masks;
3. **the code and the basis** — s^(t) = argmin μ‖s‖₁ + ‖θ^(t) − L s‖²_{H^(t)} (a lasso,
   scikit-learn on the whitened design), A, b and L updated incrementally, the first k
   tasks initialising L's columns (``seqil.algorithms.multitask.elirl_basis``); with
   ``reverse_transfer`` every earlier task is re-encoded against the new L;
4. **the policy** — the soft-optimal policy of r = (L s^(t))ᵀφ is the CRF p_{Ls}; the task
   is decoded by its mode (Viterbi) over its own tags.

**The sampled form** (a family without a lattice: descrambling). The same steps on
R_θ(ζ) = θᵀμ(ζ), μ(ζ) = Σ_t [φ(s_t, a_t); 1] the counts of the frozen policy's pair features
(``seqil.algorithms.features``: its decoder state and the action's output embedding) and the
output's length, θ ∈ R^{2·d_model + 1}, every coordinate shared by every task:

1. θ^(t) minimises the sampled MaxEnt NLL (guided cost learning's estimator of log Z,
   ``seqil.models.maxent.sampled_counts_nll``) over ``candidates`` samples per
   source of the FROZEN policy as the proposal q, with each demonstration in its source's
   sample set, + (ridge/2)‖θ‖², by the same L-BFGS. The proposal is fixed — drawn once,
   before the first task — which makes the objective convex and a task's fit a pure
   function of its demonstrations; the approximation it states is that p_θ is only seen
   where the frozen policy puts samples (each fit's mean effective sample size of its
   weights, in [1, k + 1], is recorded: ``effective_samples`` in ``lifelong.json``);
2. H^(t) is that objective's exact Hessian, the feature counts' covariance under the
   self-normalised importance weights (``sampled_counts_hessian``): the sampled estimate
   of the MaxEnt Hessian Cov_{p_θ}[μ] — not a diagonal or Gauss–Newton approximation;
3. as above;
4. the policy: each source is decoded by the candidate of highest (L s^(t))ᵀμ among the
   frozen policy's greedy output and its samples — the mode of p_{Ls} over the proposal's
   support, cheap enough for the results matrix after every task (a policy trained by RL
   per task per row is not); the zero reward decodes
   the greedy output, so b_j is the frozen policy itself. With ``policy_steps`` > 0, once
   the sequence ends each task's policy is also TRAINED on its final reward: a copy of the
   frozen policy, REINFORCE on θᵀ[φ; 1] − α log π (``elirl_policy``), saved under
   ``policies/<task>/`` and scored greedily (``policies`` in ``lifelong.json``).

``method`` runs a comparison on the same features, fits and decoding instead:
``independent`` (each task's own θ^(t), no sharing), ``sequential`` (ONE θ fine-tuned task
after task by the same fit from its last value: it forgets what later tasks overwrite) and
``joint`` (one θ fit on every task seen so far at once, from zero: the upper reference).

**Metrics after every task** (on ``eval_split``, the task's ``metric``): the results matrix
R[i][j] of task j after tasks 0 … i, the average over the tasks seen, and GEM's BWT and FWT
(``seqil.metrics.transfer``). FWT reads R[j−1][j], task j before its own demonstrations:
elirl decodes it with L s̄ (the seen tasks' mean code), independent with the seen tasks'
mean θ, sequential and joint with their current θ; b_j is the zero reward's decode.

**Resumable**: after each task the state (L, A, b, every θ^(t), H^(t), s^(t), R so far) is
saved under ``elirl/`` (safetensors + JSON, atomically) and ``--resume`` continues with the
next task; the frozen encoder policy is saved once, before the first task.

Steps counted (``train_steps``): the encoder's BC steps + every L-BFGS iteration.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from seqil.algorithms.config import ImitationConfig
from seqil.algorithms.multitask import elirl_basis as eb
from seqil.errors import SeqilError
from seqil.mdp.lifelong import (
    LIFELONG_FORMAT,
    METHODS,
    STATE_DIR,
    CountsData,
    LatticeData,
    LifelongTasks,
    SampledTasks,
    build_sampled_tasks,
    build_tasks,
    decoding_theta,
)  # fmt: skip
from seqil.metrics.transfer import average_after, backward_transfer, forward_transfer
from seqil.models import lattice as crf
from seqil.models.maxent import (
    counts_log_weights,
    effective_sample_size,
    sampled_counts_hessian,
    sampled_counts_nll,
)

ENCODER_DIR = "encoder"


@dataclass
class ELIRLConfig(ImitationConfig):
    """Lifelong IRL over a family of tag-lattice tasks, or a comparison on its features."""

    algo: str = field(default="elirl", metadata={"help": "the learner"})
    family: str | None = field(
        default=None,
        metadata={"help": "the tasks: a family file of one lattice task (NER), e.g. "
                  "tasks/multitask/families/lifelong_ner.yaml"},
    )  # fmt: skip
    method: str = field(
        default="elirl",
        metadata={"help": "elirl (the shared basis), or a comparison on the same features: "
                  "independent, sequential (one θ fine-tuned task after task), joint"},
    )  # fmt: skip
    task_order: str | None = field(
        default=None,
        metadata={"help": "the tasks' arrival order: comma-separated member names, 'family' "
                  "(the file's order), or unset: a permutation drawn from the seed"},
    )  # fmt: skip
    basis_size: int = field(default=3, metadata={"help": "k: columns of the shared basis L"})
    sparsity: float = field(default=0.1, metadata={"help": "μ: the codes' l1 weight (>= 0)"})
    basis_ridge: float = field(default=1e-3, metadata={"help": "λ: the ridge on L (> 0)"})
    reverse_transfer: bool = field(
        default=False,
        metadata={"help": "re-encode every earlier task against L after each new task"},
    )
    irl_steps: int = field(
        default=100, metadata={"help": "L-BFGS iterations of each task's MaxEnt IRL fit"}
    )
    reward_ridge: float = field(
        default=1e-2,
        metadata={"help": "ridge on θ in each fit, over the task's own coordinates (>= 0)"},
    )
    hessian_examples: int = field(
        default=256, metadata={"help": "demonstrations the Hessian H^(t) is computed on"}
    )
    encoder_steps: int = field(
        default=500,
        metadata={"help": "BC steps on the first task of the policy whose frozen encoder "
                  "gives the features (0: --model's encoder as it is)"},
    )  # fmt: skip
    metric: str = field(
        default="span_f1",
        metadata={
            "help": "the task metric of the results matrix (descrambling: token_kendall_tau)"
        },
    )
    policy_steps: int = field(
        default=0,
        metadata={"help": "the sampled form: REINFORCE steps of each task's policy on its final "
                  "reward, after the sequence (0: the best-candidate decode only)"},
    )  # fmt: skip
    policy_samples: int = field(
        default=4, metadata={"help": "samples per source of each policy step (>= 2)"}
    )
    entropy_weight: float = field(
        default=1.0,
        metadata={"help": "α of the policy's reward θᵀ[φ; 1] − α log π (1: its optimum is p_θ)"},
    )
    candidates: int = field(
        default=8,
        metadata={"help": "the sampled form (no lattice): samples per source of the frozen "
                  "policy — the proposal of log Z and, with its greedy output, the outputs a "
                  "task's policy picks from"},
    )  # fmt: skip

    def __post_init__(self) -> None:
        from seqil.algorithms.multitask.common import set_family_task
        from seqil.tasks.pooled import POOLED_TASK

        if self.method not in METHODS:
            raise SeqilError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.basis_size < 1:
            raise SeqilError(f"basis_size must be >= 1, got {self.basis_size}")
        if not (math.isfinite(self.sparsity) and self.sparsity >= 0):
            raise SeqilError(f"sparsity must be >= 0, got {self.sparsity}")
        if not (math.isfinite(self.basis_ridge) and self.basis_ridge > 0):
            raise SeqilError(f"basis_ridge must be > 0, got {self.basis_ridge}")
        if not (math.isfinite(self.reward_ridge) and self.reward_ridge >= 0):
            raise SeqilError(f"reward_ridge must be >= 0, got {self.reward_ridge}")
        for name in ("irl_steps", "hessian_examples", "candidates"):
            if getattr(self, name) < 1:
                raise SeqilError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.policy_steps < 0:
            raise SeqilError(f"policy_steps must be >= 0, got {self.policy_steps}")
        if self.policy_samples < 2:
            raise SeqilError(f"policy_samples must be >= 2, got {self.policy_samples}")
        if not (math.isfinite(self.entropy_weight) and self.entropy_weight >= 0):
            raise SeqilError(f"entropy_weight must be >= 0, got {self.entropy_weight}")
        if self.encoder_steps < 0:
            raise SeqilError(f"encoder_steps must be >= 0, got {self.encoder_steps}")
        if self.encoder_steps == 0 and self.model is None:
            raise SeqilError("encoder_steps 0 needs --model: the frozen features would be a "
                             "random encoder's")  # fmt: skip
        set_family_task(self, "tasks/multitask/families/lifelong_ner.yaml", task=POOLED_TASK)
        super().__post_init__()


# ---------------------------------------------------------------------- one task's fit
def minimise(
    nll: Callable[[torch.Tensor], torch.Tensor],
    size: int,
    coordinates: torch.Tensor,
    ridge: float,
    steps: int,
    start: torch.Tensor | None = None,
) -> tuple[torch.Tensor, int]:
    """(θ [size], iterations) minimising nll(θ) + (ridge/2)‖θ ⊙ c‖² by full-batch L-BFGS
    (strong-Wolfe line search) from ``start`` (zero when None); both forms' NLLs are convex
    in θ (a log-partition is convex, R_θ linear)."""
    theta = torch.zeros(size) if start is None else start.detach().float().clone()
    theta.requires_grad_(True)
    weight = coordinates.float()
    optimizer = torch.optim.LBFGS([theta], lr=1.0, max_iter=steps, history_size=20,
                                  line_search_fn="strong_wolfe", tolerance_grad=1e-7,
                                  tolerance_change=1e-10)  # fmt: skip

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = nll(theta) + 0.5 * ridge * ((theta * weight) ** 2).sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    iterations = int(optimizer.state[optimizer._params[0]].get("n_iter", steps))
    return theta.detach(), iterations


def fit_reward(
    data: LatticeData,
    tags: int,
    pair_allowed: torch.Tensor | None,
    coordinates: torch.Tensor,
    ridge: float,
    steps: int,
    start: torch.Tensor | None = None,
) -> tuple[torch.Tensor, int]:
    """(θ [d], iterations): the lattice form's fit, the mean CRF NLL of ``data`` (exact)."""

    def nll(theta: torch.Tensor) -> torch.Tensor:
        return crf.linear_crf_nll(theta, data.states, data.tags, data.lengths, tags,
                                  data.allowed, pair_allowed)  # fmt: skip

    size = crf.linear_crf_size(data.states.shape[-1], tags)
    return minimise(nll, size, coordinates, ridge, steps, start)


def fit_counts(
    data: CountsData, ridge: float, steps: int, start: torch.Tensor | None = None
) -> tuple[torch.Tensor, int]:
    """(θ [p], iterations): the sampled form's fit, ``sampled_counts_nll`` of ``data``."""

    def nll(theta: torch.Tensor) -> torch.Tensor:
        return sampled_counts_nll(theta, data.expert, data.samples, data.log_q,
                                  data.expert_log_q).float()  # fmt: skip

    size = int(data.expert.shape[-1])
    return minimise(nll, size, torch.ones(size, dtype=torch.bool), ridge, steps, start)


def fit_task(tasks: Any, data: Any, coordinates: torch.Tensor, ridge: float, steps: int,
             start: torch.Tensor | None = None) -> tuple[torch.Tensor, int]:  # fmt: skip
    """One fit of ``tasks``' form (lattice: exact CRF NLL; sampled: the sampled NLL)."""
    if tasks.form == "lattice":
        return fit_reward(data, tasks.tags, tasks.pair_allowed, coordinates, ridge, steps, start)
    return fit_counts(data, ridge, steps, start)


def task_hessian(tasks: Any, theta: torch.Tensor, data: Any) -> torch.Tensor:
    """[d, d] H^(t) of ``tasks``' form: exact on the lattice (``hessian_of``), the sampled
    NLL's own Hessian otherwise (``sampled_counts_hessian``)."""
    if tasks.form == "lattice":
        return hessian_of(theta, data, tasks.tags, tasks.pair_allowed)
    return sampled_counts_hessian(theta, data.expert, data.samples, data.log_q,
                                  data.expert_log_q)  # fmt: skip


def hessian_of(
    theta: torch.Tensor, data: LatticeData, tags: int, pair_allowed: torch.Tensor | None,
    chunk: int = 32,
) -> torch.Tensor:  # fmt: skip
    """[d, d] the exact Hessian of the mean CRF NLL of ``data`` at θ, in float64, summed
    over chunks of rows (the double-autograd Hessian's memory grows with d × rows)."""
    n = len(data)
    total = torch.zeros(theta.shape[0], theta.shape[0], dtype=torch.float64)
    for begin in range(0, n, chunk):
        rows = slice(begin, min(begin + chunk, n))
        width = max(int(data.lengths[rows].max()), 1)
        part = crf.linear_crf_hessian(
            theta.double(), data.states[rows, :width].double(), data.tags[rows, :width],
            data.lengths[rows], tags, data.allowed[rows, :width], pair_allowed,
        )  # fmt: skip
        total += part * (rows.stop - rows.start) / n
    return (total + total.T) / 2


def task_order(config: ELIRLConfig, names: Sequence[str]) -> list[str]:
    """The arrival order: given, the family's, or a permutation drawn from the seed."""
    if config.task_order is None:
        order = list(names)
        random.Random(config.seed).shuffle(order)
        return order
    if config.task_order == "family":
        return list(names)
    order = [n.strip() for n in config.task_order.split(",") if n.strip()]
    if sorted(order) != sorted(names):
        raise SeqilError(f"task_order must name every task of the family once ({', '.join(names)}),"
                         f" got {', '.join(order)}")  # fmt: skip
    return order


# ---------------------------------------------------------------------- the lifelong loop
@dataclass
class LifelongState:
    """What the sequence has learnt after ``seen`` tasks (saved after each)."""

    order: list[str]
    thetas: dict[str, torch.Tensor] = field(default_factory=dict)  # each task's own fit
    hessians: dict[str, torch.Tensor] = field(default_factory=dict)
    current: torch.Tensor | None = None  # sequential / joint: the one θ
    basis: eb.Basis | None = None
    results: list[list[float | None]] = field(default_factory=list)
    scores: list[dict[str, dict[str, float]]] = field(default_factory=list)
    baseline: list[float] = field(default_factory=list)
    iterations: int = 0
    effective_samples: dict[str, float] = field(default_factory=dict)  # the sampled form

    @property
    def seen(self) -> int:
        return len(self.results)


def policy_theta(method: str, state: LifelongState, name: str) -> torch.Tensor | None:
    """The θ a learner decodes task ``name`` with now (None: it has nothing for it): a seen
    task's by ``decoding_theta``; an unseen one (FWT) by the seen θs' mean (independent) or
    L s̄, the seen codes' mean (elirl)."""
    basis = state.basis
    codes = {t.name: t.code for t in basis.tasks} if basis is not None else {}
    seen = name in (codes if method == "elirl" else state.thetas)
    if method in ("sequential", "joint") or seen:
        matrix = None if basis is None else basis.basis
        return decoding_theta(method, name, thetas=state.thetas, current=state.current,
                              basis=matrix, codes=codes)  # fmt: skip
    if method == "independent":
        fits = list(state.thetas.values())
        return torch.stack(fits).mean(0) if fits else None
    if not codes:
        return None
    return (basis.basis @ torch.stack(list(codes.values())).mean(0)).float()


def learn_task(config: ELIRLConfig, tasks: LifelongTasks, state: LifelongState,
               name: str) -> None:  # fmt: skip
    """Task ``name``'s turn: the method's fit(s) and (elirl) the basis update, in place."""
    method = config.method
    if method == "joint":
        seen = state.order[: state.seen + 1]
        coordinates = torch.stack([tasks.coordinates(n) for n in seen]).any(0)
        state.current, used = fit_task(tasks, tasks.joined(seen), coordinates,
                                       config.reward_ridge, config.irl_steps)  # fmt: skip
        state.iterations += used
        return
    start = state.current if method == "sequential" else None
    theta, used = fit_task(tasks, tasks.train[name], tasks.coordinates(name),
                           config.reward_ridge, config.irl_steps, start)  # fmt: skip
    state.iterations += used
    if method == "sequential":
        state.current = theta
        return
    state.thetas[name] = theta
    if tasks.form == "sampled":  # how far the fixed proposal carries this fit
        data = tasks.train[name]
        _, log_w = counts_log_weights(theta, data.expert, data.samples, data.log_q,
                                      data.expert_log_q)  # fmt: skip
        state.effective_samples[name] = float(effective_sample_size(log_w).mean())
    if method == "elirl":
        hessian = task_hessian(tasks, theta, tasks.train[name].head(config.hessian_examples))
        state.hessians[name] = hessian
        if state.basis is None:
            state.basis = eb.Basis.empty(theta.shape[0], config.basis_size, config.sparsity,
                                         config.basis_ridge)  # fmt: skip
        state.basis = eb.add_task(state.basis, name, theta, hessian)
        if config.reverse_transfer:
            state.basis = eb.reverse_transfer(state.basis)


def score_stage(config: ELIRLConfig, tasks: LifelongTasks, state: LifelongState) -> None:
    """Row ``seen − 1`` of the results matrix: every seen task, and the next one (FWT)."""
    row: list[float | None] = [None] * len(state.order)
    scores: dict[str, dict[str, float]] = {}
    learnt = state.seen + 1  # the row is appended below
    for j, name in enumerate(state.order[: learnt + 1]):
        theta = policy_theta(config.method, state, name)
        if theta is None:
            continue
        scores[name] = tasks.score(theta, name)
        row[j] = scores[name][tasks.metric]
    state.results.append(row)
    state.scores.append(scores)


def transfer_summary(state: LifelongState) -> dict[str, Any]:
    """Average after each task, and (once every task is seen) BWT and FWT."""
    size = len(state.order)
    square = [row + [None] * (size - len(row)) for row in state.results]
    square += [[None] * size for _ in range(size - len(square))]
    averages = [average_after(square, t) for t in range(1, state.seen + 1)]
    out: dict[str, Any] = {"average_after": averages}
    if state.seen == size:
        out["bwt"] = backward_transfer(square)
        out["fwt"] = forward_transfer(square, state.baseline)
    return out


# ---------------------------------------------------------------------- saving, resuming
def _state_dir(config: ELIRLConfig) -> Path:
    return Path(config.output_dir) / STATE_DIR


def save_state(config: ELIRLConfig, state: LifelongState, steps: int) -> None:
    """Tensors first, the record that names them last: a crash keeps the last whole task."""
    from safetensors.torch import save_file

    from seqil.runs import write_json_atomic

    folder = _state_dir(config)
    folder.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    for name, theta in state.thetas.items():
        tensors[f"theta/{name}"] = theta.contiguous()
    for name, hessian in state.hessians.items():
        tensors[f"hessian/{name}"] = hessian.contiguous()
    if state.current is not None:
        tensors["current"] = state.current.contiguous()
    if state.basis is not None:
        tensors.update({"L": state.basis.basis, "A": state.basis.a, "b": state.basis.b})
        for task in state.basis.tasks:
            tensors[f"code/{task.name}"] = task.code.contiguous()
    name = f"state.task{state.seen}.safetensors"
    save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()},
              str(folder / f"{name}.tmp"))  # fmt: skip
    (folder / f"{name}.tmp").replace(folder / name)
    write_json_atomic(folder / "state.json", {
        "format": LIFELONG_FORMAT, "method": config.method, "order": state.order,
        "seen": state.seen, "tensors": name, "results": state.results, "scores": state.scores,
        "baseline": state.baseline, "iterations": state.iterations, "train_steps": steps,
        "effective_samples": state.effective_samples,
        "basis_tasks": [t.name for t in state.basis.tasks] if state.basis else [],
    })  # fmt: skip
    for old in folder.glob("state.task*.safetensors"):
        if old.name != name:
            old.unlink()


def load_state(config: ELIRLConfig, order: Sequence[str]) -> LifelongState | None:
    """The saved state of ``config``'s run folder (None: nothing saved, or no --resume)."""
    from safetensors.torch import load_file

    record = _state_dir(config) / "state.json"
    if not (config.resume and record.is_file()):
        return None
    saved = json.loads(record.read_text(encoding="utf-8"))
    if saved.get("format") != LIFELONG_FORMAT:
        raise SeqilError(f"{record}: state format {saved.get('format')!r}, expected "
                         f"{LIFELONG_FORMAT}")  # fmt: skip
    if saved["method"] != config.method or list(saved["order"]) != list(order):
        raise SeqilError(f"{record}: saved for method {saved['method']} and order "
                         f"{', '.join(saved['order'])}; this run is {config.method} over "
                         f"{', '.join(order)}")  # fmt: skip
    tensors = load_file(str(_state_dir(config) / saved["tensors"]))
    state = LifelongState(
        list(saved["order"]), results=saved["results"], scores=saved["scores"],
        baseline=saved["baseline"], iterations=int(saved["iterations"]),
        effective_samples=dict(saved.get("effective_samples", {})),
    )  # fmt: skip
    for key, value in tensors.items():
        kind, _, name = key.partition("/")
        if kind == "theta":
            state.thetas[name] = value
        elif kind == "hessian":
            state.hessians[name] = value
    state.current = tensors.get("current")
    if "L" in tensors:
        records = tuple(
            eb.TaskRecord(n, state.thetas[n].double(), state.hessians[n], tensors[f"code/{n}"])
            for n in saved["basis_tasks"]
        )
        state.basis = eb.Basis(tensors["L"], tensors["A"], tensors["b"], records,
                               config.sparsity, config.basis_ridge)  # fmt: skip
    return state


# ---------------------------------------------------------------------- the learner
def train_encoder(prepared: Any, config: ELIRLConfig, rows: Sequence[dict[str, Any]]) -> int:
    """``encoder_steps`` BC steps (Adam) of ``prepared.model`` on ``rows``: the policy whose
    frozen encoder gives every task's features. Returns the steps taken."""
    from seqil.algorithms.multitask.meta import bc_steps

    model = prepared.model
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    generator = torch.Generator().manual_seed(config.seed)
    bc_steps(model, optimizer, rows, config.encoder_steps, config.per_device_train_batch_size,
             prepared.pad_id, lambda n: torch.randperm(n, generator=generator).tolist(),
             desc="BC encoder (first task)")  # fmt: skip
    model.eval()
    return config.encoder_steps


def candidate_seed(config: ELIRLConfig) -> int:
    """The seed of the evaluation split's candidates (the training split's is ``seed``): in
    ``lifelong.json``, so ``seqil evaluate`` draws the same candidates on the same rows."""
    return int(config.seed) + 10_000


def task_data(config: ELIRLConfig, prepared: Any) -> LifelongTasks | SampledTasks:
    """Every task's training and evaluation data over the frozen policy: the lattice form
    where the family's task has a tag lattice, else the sampled form (its counts and
    candidates drawn here, once)."""
    train, evaluation = (prepared.train_raw, prepared.train), (prepared.eval_raw, prepared.eval)
    if prepared.task.lattice(prepared.tokenizer) is not None:
        return build_tasks(prepared.task, prepared.tokenizer, prepared.model, train, evaluation,
                           config.metric)  # fmt: skip
    from seqil.models.features import StateFeatures

    features = StateFeatures(prepared.model, prepared.pad_id)
    return build_sampled_tasks(prepared.task, prepared.tokenizer, prepared.model, features,
                               train, evaluation, config.metric, samples=config.candidates,
                               seed=config.seed, eval_seed=candidate_seed(config))  # fmt: skip


POLICY_DIR = "policies"


def train_policies(config: ELIRLConfig, prepared: Any, tasks: SampledTasks,
                   state: LifelongState) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Each task's policy trained on the reward it ends with (``policy_steps`` REINFORCE
    steps on its training sources, ``elirl_policy``), saved under ``policies/<task>/`` with
    its greedy scores on the evaluation split; a task whose scores are saved is read back
    (``--resume``). Returns {task: {"scores", "reward", "first_reward", "dir"}}."""
    from seqil.algorithms.multitask.elirl_policy import greedy_outputs, train_policy
    from seqil.mdp.actions import TaskActions
    from seqil.models.features import StateFeatures
    from seqil.runs import write_json_atomic
    from seqil.tasks.pooled import ORIGIN_COLUMN

    features = StateFeatures(prepared.model, prepared.pad_id)
    actions = TaskActions(prepared.task, prepared.tokenizer, int(prepared.model.config.vocab_size))
    decode = {"max_length": int(prepared.task.max_target_length), "eos_id": prepared.eos_id,
              "pad_id": prepared.pad_id}  # fmt: skip
    out: dict[str, dict[str, Any]] = {}
    for index, name in enumerate(state.order):
        folder = Path(config.output_dir) / POLICY_DIR / name
        record = folder / "scores.json"
        if config.resume and record.is_file():
            out[name] = json.loads(record.read_text(encoding="utf-8"))
            continue
        theta = policy_theta(config.method, state, name)
        train_ids, eval_ids = (
            encoded.select([i for i, o in enumerate(raw[ORIGIN_COLUMN]) if o == name])["input_ids"]
            for raw, encoded in ((prepared.train_raw, prepared.train),
                                 (prepared.eval_raw, prepared.eval))
        )  # fmt: skip
        policy, stats = train_policy(
            prepared.model, features, actions, train_ids, theta, steps=config.policy_steps,
            samples=config.policy_samples, batch_size=config.per_device_train_batch_size,
            learning_rate=config.learning_rate, entropy_weight=config.entropy_weight,
            seed=config.seed + index, desc=f"policy: {name}", **decode,
        )  # fmt: skip
        outputs = greedy_outputs(policy, actions, eval_ids, **decode)
        policy.save_pretrained(folder)
        prepared.tokenizer.save_pretrained(folder)
        out[name] = {"scores": tasks.score_outputs(name, outputs), **stats,
                     "dir": f"{POLICY_DIR}/{name}"}  # fmt: skip
        write_json_atomic(record, out[name])
    return out


def train(config: ELIRLConfig) -> dict[str, Any]:
    """Run the task sequence; save the state after each task; return the final summary."""
    from tqdm.auto import tqdm

    from seqil.algorithms.setup import prepare
    from seqil.runs import (
        LIFELONG_FILE,
        check_not_clobbering,
        save_run,
        write_json_atomic,
    )  # fmt: skip
    from seqil.tasks.pooled import ORIGIN_COLUMN

    check_not_clobbering(config)
    encoder_dir = Path(config.output_dir) / ENCODER_DIR
    resuming = config.resume and (encoder_dir / "config.json").is_file()
    prepared = prepare(config, model_dir=str(encoder_dir) if resuming else None)
    if config.policy_steps and prepared.task.lattice(prepared.tokenizer) is not None:
        raise SeqilError("policy_steps is for the sampled form: on a tag lattice the policy is "
                         "the exact CRF decode already")  # fmt: skip
    torch.manual_seed(config.seed)
    order = task_order(config, prepared.task.origins)
    if not resuming:
        if config.encoder_steps:
            first = [i for i, o in enumerate(prepared.train_raw[ORIGIN_COLUMN]) if o == order[0]]
            rows = [{"input_ids": prepared.train[i]["input_ids"],
                     "labels": prepared.train[i]["labels"]} for i in first]  # fmt: skip
            train_encoder(prepared, config, rows)
        prepared.model.save_pretrained(encoder_dir)
        prepared.tokenizer.save_pretrained(encoder_dir)
    encoder_steps = config.encoder_steps
    prepared.model.eval().requires_grad_(False)
    tasks = task_data(config, prepared)
    state = load_state(config, order) or LifelongState(order)
    if not state.baseline:
        zero = torch.zeros(tasks.size)
        state.baseline = [tasks.score(zero, n)[config.metric] for n in order]
    bar = tqdm(total=len(order), initial=state.seen, desc=f"{config.method}: tasks")
    while state.seen < len(order):
        name = order[state.seen]
        learn_task(config, tasks, state, name)
        score_stage(config, tasks, state)
        save_state(config, state, encoder_steps + state.iterations)
        bar.update(1)
        bar.set_postfix(average=f"{transfer_summary(state)['average_after'][-1]:.3f}")
    bar.close()
    summary = transfer_summary(state)
    policies = train_policies(config, prepared, tasks, state) if config.policy_steps else {}
    steps = encoder_steps + state.iterations + config.policy_steps * len(policies)
    final = {name: state.scores[-1][name] for name in order}
    metrics: dict[str, Any] = {
        f"average_{config.metric}": summary["average_after"][-1],
        "bwt": summary["bwt"], "fwt": summary["fwt"], "tasks": float(len(order)),
        "train_steps": float(steps), "total_steps": float(steps),
        "encoder_steps": float(encoder_steps), "lbfgs_iterations": float(state.iterations),
    }  # fmt: skip
    if policies:
        metrics["policy_steps"] = float(config.policy_steps * len(policies))
        metrics[f"policy_average_{config.metric}"] = sum(
            p["scores"][config.metric] for p in policies.values()
        ) / len(policies)
        for name, trained in policies.items():
            metrics[f"{name}/policy_{config.metric}"] = trained["scores"][config.metric]
    for name in order:
        metrics.update({f"{name}/{k}": v for k, v in final[name].items()})
    sampled = {"candidates": config.candidates, "candidate_seed": candidate_seed(config),
               "effective_samples": state.effective_samples}  # fmt: skip
    write_json_atomic(Path(config.output_dir) / LIFELONG_FILE, {
        "format": LIFELONG_FORMAT, "form": tasks.form, **(sampled if tasks.form == "sampled"
                                                           else {}),
        "policies": policies,
        "method": config.method, "order": order,
        "metric": config.metric, "split": config.eval_split, "results": state.results,
        "baseline": state.baseline, "average_after": summary["average_after"],
        "bwt": summary["bwt"], "fwt": summary["fwt"], "final": final,
        "train_steps": steps, "encoder_dir": ENCODER_DIR, "state": f"{STATE_DIR}/state.json",
    })  # fmt: skip
    save_run(prepared, config.output_dir, metrics)  # the final config too; metrics.json last
    return metrics


__all__ = [
    "ELIRLConfig",
    "LifelongState",
    "POLICY_DIR",
    "candidate_seed",
    "fit_counts",
    "fit_reward",
    "fit_task",
    "hessian_of",
    "learn_task",
    "minimise",
    "policy_theta",
    "task_data",
    "task_hessian",
    "task_order",
    "train",
    "train_policies",
    "transfer_summary",
]
