"""EM over unlabelled experts (em_mixture): K policies, each the imitation of one hidden
expert (Babeş-Vroman et al. 2011, "Apprenticeship learning about multiple intentions";
the survey seed; docs/design.md §4.16).

The demonstrations τ_1 … τ_n of a pool (``seqil.tasks.pooled``: several experts' data with
their origin hidden) come from K experts. Cluster j has a prior ρ_j and a policy π_j (a
seq2seq policy; P(τ | j) = Π_t π_j(a_t | s_t), its teacher-forced likelihood — the very
quantity behaviour cloning maximises, so the E- and M-steps optimise one objective):

- **E-step** — z_ij = ρ_j P(τ_i | j) / Σ_l ρ_l P(τ_i | l), in log space (a log-softmax over
  j of log ρ_j + log P(τ_i | j)); the log-likelihood L = Σ_i log Σ_j ρ_j P(τ_i | j).
- **M-step** — ρ_j = Σ_i z_ij / n (exact), then π_j trained on every demonstration weighted
  by z_ij: ``m_step_steps`` Adam steps on batches drawn ∝ z_ij (so the batch loss is an
  unbiased estimate of the weighted objective Σ_i z_ij log P(τ_i | j), and no step is spent
  on a demonstration the cluster does not explain). That is a generalised M-step (it raises
  the objective, it does not maximise it), so with ``m_step_check`` (default) a cluster
  keeps its new weights only where they raise Σ_i z_ij log P(τ_i | j) — Dempster, Laird &
  Rubin's (1977) GEM condition, under which L never falls. Without it L may fall, by the
  noise of the M-step's SGD; every fall is recorded (``log_likelihood_falls``).
- **Convergence** — stop when L changes by less than ``tolerance`` nats per demonstration
  between iterations, or after ``em_iterations``.

**Initialisation** (``init``): one BC policy trained ``init_steps`` on the whole pool is
every cluster's starting policy; what differs is the first responsibilities:

- ``kmeans`` (default): k-means (scikit-learn, 10 restarts) of the sources' TF-IDF vectors
  (``kmeans_features``: character 1–3-grams with case kept, or words) reduced to
  ``kmeans_dims`` dimensions (LSA), as hard responsibilities for the first M-step.
  Experts that differ in what they are shown (tweets against Wikipedia) are told apart by
  the source alone, at no training step; and K copies of one policy are a fixed point of
  EM, which a partition of the data breaks at once. (Character n-grams were chosen over
  words after comparing the two on the training pools' purity: tasks/multitask/README.md.)
- ``perturbed_bc``: each copy first trained ``m_step_steps`` more on its own order of the
  whole pool, then an E-step. For experts shown the same inputs (two annotators of one
  corpus) the sources carry no signal; the copies then differ only by their data orders,
  and the responsibilities start near 1/K.

Steps counted (``train_steps``): ``init_steps`` + (perturbed_bc: K · ``m_step_steps``) +
iterations · K · ``m_step_steps`` — every optimizer step of every cluster.

**Run folder**: ``clusters/cluster-<j>/`` (each a complete run folder: ``seqil evaluate``
reads one alone), ``mixture.json`` (priors, the log-likelihood per iteration, the
initialisation, the routing rule; format versioned), ``responsibilities.json`` (z of every
training demonstration, with its origin for judging only), and the routed mixture's dev
metrics. **Routing at test time** (the output is unknown): every cluster decodes greedily,
and the input goes to the cluster whose own greedy output it finds most likely
(max_j log π_j(ŷ_j | x)); ``seqil evaluate`` on the run folder evaluates that routed
mixture (one report, per-origin metrics beside it). The EM state is saved after every
iteration under ``em/`` and ``--resume`` continues from it (each cluster's optimizer
restarts there).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from seqil.algorithms.config import ImitationConfig
from seqil.errors import SeqilError
from seqil.mdp.mixture import route_by_confidence, sequence_log_likelihoods
from seqil.metrics.clustering import cluster_agreement, cluster_origins
from seqil.runs import MIXTURE_FILE

INITS = ("kmeans", "perturbed_bc")
KMEANS_FEATURES = ("char", "word")
ROUTINGS = ("confidence",)
MIXTURE_FORMAT = 1
STATE_DIR = "em"


@dataclass
class EMMixtureConfig(ImitationConfig):
    """EM over unlabelled experts: K policies, their priors and responsibilities."""

    algo: str = field(default="em_mixture", metadata={"help": "the learner"})
    family: str | None = field(
        default=None,
        metadata={"help": "the pool: a family file whose members are the hidden experts"},
    )
    clusters: int = field(default=2, metadata={"help": "K: mixture components (>= 2)"})
    em_iterations: int = field(default=8, metadata={"help": "most EM iterations"})
    m_step_steps: int = field(
        default=200, metadata={"help": "optimizer steps of each cluster per M-step"}
    )
    init: str = field(
        default="kmeans",
        metadata={"help": "first responsibilities: kmeans (of the sources' TF-IDF) or "
                  "perturbed_bc (copies trained on their own data orders)"},
    )  # fmt: skip
    init_steps: int = field(
        default=500, metadata={"help": "BC steps of the starting policy every cluster copies"}
    )
    kmeans_dims: int = field(default=100, metadata={"help": "LSA dimensions of k-means' input"})
    kmeans_features: str = field(
        default="char",
        metadata={"help": "k-means' TF-IDF terms: char (character 1-3-grams, cased) or word"},
    )
    tolerance: float = field(
        default=1e-3,
        metadata={"help": "converged when L changes by less than this, nats per demonstration"},
    )
    m_step_check: bool = field(
        default=True,
        metadata={"help": "keep a cluster's M-step only if it raises Σ_i z_ij log P(τ_i | j) "
                  "(generalised EM: the log-likelihood never falls)"},
    )  # fmt: skip
    routing: str = field(
        default="confidence",
        metadata={"help": "test-time rule: confidence (the cluster most sure of its own "
                  "greedy output)"},
    )  # fmt: skip

    def __post_init__(self) -> None:
        from seqil.algorithms.multitask.common import set_family_task
        from seqil.tasks.pooled import POOLED_TASK

        if self.clusters < 2:
            raise SeqilError(f"clusters must be >= 2 (a mixture), got {self.clusters}")
        if self.em_iterations < 1:
            raise SeqilError(f"em_iterations must be >= 1, got {self.em_iterations}")
        if self.m_step_steps < 1:
            raise SeqilError(f"m_step_steps must be >= 1, got {self.m_step_steps}")
        if self.init not in INITS:
            raise SeqilError(f"init must be one of {', '.join(INITS)}, got {self.init!r}")
        if self.init_steps < 0:
            raise SeqilError(f"init_steps must be >= 0, got {self.init_steps}")
        if self.kmeans_features not in KMEANS_FEATURES:
            raise SeqilError(f"kmeans_features must be one of {', '.join(KMEANS_FEATURES)}, "
                             f"got {self.kmeans_features!r}")  # fmt: skip
        if self.kmeans_dims < 1:
            raise SeqilError(f"kmeans_dims must be >= 1, got {self.kmeans_dims}")
        if not (math.isfinite(self.tolerance) and self.tolerance >= 0):
            raise SeqilError(f"tolerance must be >= 0, got {self.tolerance}")
        if self.routing not in ROUTINGS:
            raise SeqilError(f"routing must be one of {', '.join(ROUTINGS)}, got {self.routing!r}")
        set_family_task(self, "tasks/multitask/families/pool_ner.yaml", task=POOLED_TASK)
        super().__post_init__()


# ---------------------------------------------------------------------- the EM arithmetic
def e_step(log_likelihoods: torch.Tensor, log_priors: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Responsibilities and the data log-likelihood (Babeş-Vroman et al. 2011, eq. 3).

    Args:
        log_likelihoods: [n, K] log P(τ_i | j).
        log_priors: [K] log ρ_j.

    Returns:
        z [n, K] (rows sum to 1) and L = Σ_i log Σ_j ρ_j P(τ_i | j).
    """
    joint = log_likelihoods.double() + log_priors.double()[None, :]
    evidence = torch.logsumexp(joint, dim=1)
    return torch.exp(joint - evidence[:, None]), float(evidence.sum())


def m_step_priors(responsibilities: torch.Tensor) -> torch.Tensor:
    """[K] ρ_j = Σ_i z_ij / n: the priors' exact M-step."""
    return responsibilities.double().mean(dim=0)


def weighted_log_likelihoods(
    responsibilities: torch.Tensor, log_likelihoods: torch.Tensor
) -> torch.Tensor:
    """[K] Σ_i z_ij log P(τ_i | j): each cluster's part of EM's expected log-likelihood."""
    return (responsibilities.double() * log_likelihoods.double()).sum(dim=0)


class ClusterModels(Protocol):
    """What EM needs of the K cluster models (seq2seq policies, or a tabular toy)."""

    def fit(self, responsibilities: torch.Tensor) -> None:
        """The M-step of every cluster on the demonstrations weighted by ``z[:, j]``."""

    def log_likelihoods(self) -> torch.Tensor:
        """[n, K] log P(τ_i | j) of every demonstration under every cluster."""

    def snapshot(self) -> None:
        """Remember every cluster's current parameters (before an M-step)."""

    def revert(self, cluster: int) -> None:
        """Put back cluster's parameters of the last snapshot."""


@dataclass(frozen=True)
class EMResult:
    """What EM found: responsibilities, priors and the log-likelihood after each M-step.

    Attributes:
        responsibilities: [n, K] z after the last E-step.
        priors: [K] ρ of the last M-step.
        log_likelihoods: L after each iteration's M-step (the E-step that follows it).
        kept: per iteration, which clusters kept their M-step (all True without the check).
        converged: whether the change of L fell under the tolerance.
    """

    responsibilities: torch.Tensor
    priors: torch.Tensor
    log_likelihoods: tuple[float, ...]
    kept: tuple[tuple[bool, ...], ...]
    converged: bool

    def __post_init__(self) -> None:
        n, k = self.responsibilities.shape
        if self.priors.shape != (k,):
            raise SeqilError(f"{k} clusters but priors of shape {tuple(self.priors.shape)}")
        if len(self.kept) != len(self.log_likelihoods):
            raise SeqilError("one kept-row per iteration")
        if n and not torch.allclose(self.responsibilities.sum(1).double(),
                                    torch.ones(n, dtype=torch.float64), atol=1e-6):  # fmt: skip
            raise SeqilError("responsibilities do not sum to 1 over the clusters")

    @property
    def falls(self) -> list[float]:
        """Every fall of L between iterations (nats)."""
        history = self.log_likelihoods
        return [b - a for a, b in zip(history, history[1:], strict=False) if b < a]


def run_em(
    models: ClusterModels,
    responsibilities: torch.Tensor,
    iterations: int,
    tolerance: float = 0.0,
    check: bool = True,
    start: EMResult | None = None,
    after_iteration: Any = None,
) -> EMResult:
    """EM from first responsibilities ``z`` [n, K]: per iteration the priors' and the
    clusters' M-step on z, then the E-step; ``check`` keeps a cluster's M-step only where
    it raises Σ_i z_ij log P(τ_i | j) (the GEM condition). ``start`` continues a saved
    run; ``after_iteration(result, log_likelihoods)`` is called after every iteration."""
    z = responsibilities.double()
    n = z.shape[0]
    history = list(start.log_likelihoods) if start else []
    kept_rows = [tuple(k) for k in start.kept] if start else []
    # The GEM check compares with the last parameters' likelihoods (recomputed on resume).
    previous = models.log_likelihoods().double() if start is not None and check else None
    result = start
    for _ in range(len(history), iterations):
        priors = m_step_priors(z)
        models.snapshot()
        models.fit(z.float())
        current = models.log_likelihoods().double()
        kept = [True] * z.shape[1]
        if check and previous is not None:
            gained = weighted_log_likelihoods(z, current) - weighted_log_likelihoods(z, previous)
            for j in torch.nonzero(gained < 0).flatten().tolist():
                models.revert(j)
                current[:, j] = previous[:, j]
                kept[j] = False
        z, total = e_step(current, torch.log(priors.clamp(min=1e-300)))
        history.append(total)
        kept_rows.append(tuple(kept))
        previous = current
        converged = len(history) > 1 and abs(history[-1] - history[-2]) / max(n, 1) < tolerance
        result = EMResult(z, priors, tuple(history), tuple(kept_rows), converged)
        if after_iteration is not None:
            after_iteration(result, current)
        if converged:
            break
    if result is None:
        raise SeqilError("EM ran no iteration (iterations must exceed the saved ones)")
    return result


# ---------------------------------------------------------------------- the seq2seq clusters
class PolicyClusters:
    """K seq2seq policies, each a copy of ``model`` with its own Adam.

    Args:
        model: the starting policy (copied K times).
        rows: the encoded demonstrations (``input_ids``, ``labels``).
        clusters: K.
        steps: optimizer steps per M-step.
        learning_rate: Adam's.
        batch_size: demonstrations per step.
        pad_id: the padding id.
        seed: the sampling generator's seed.
        eval_batch_size: demonstrations per likelihood pass.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        rows: Sequence[dict[str, Any]],
        clusters: int,
        steps: int,
        learning_rate: float,
        batch_size: int,
        pad_id: int,
        seed: int,
        eval_batch_size: int = 128,
    ) -> None:
        from seqil.algorithms.data import Collator

        self.rows = list(rows)
        self.steps, self.batch_size = int(steps), int(batch_size)
        self.collate = Collator(pad_id)
        self.device = next(model.parameters()).device
        self.models = [copy.deepcopy(model).train() for _ in range(clusters)]
        self.learning_rate = float(learning_rate)
        self.optimizers = [self._optimizer(m) for m in self.models]
        self.generator = torch.Generator().manual_seed(int(seed))
        self.steps_taken = 0
        # Length-sorted batches for the likelihood passes (less padding), and the way back.
        order = sorted(range(len(self.rows)), key=lambda i: len(self.rows[i]["labels"]))
        size = max(1, int(eval_batch_size))
        self._order = order
        self._eval_batches = [self._batch([self.rows[i] for i in order[s : s + size]])
                              for s in range(0, len(order), size)]  # fmt: skip
        lengths = [len(r["labels"]) for r in self.rows]
        # The weighted objective Σ_i z_ij Σ_t log π is a sum over tokens; the step's loss
        # divides it by one constant (the mean length) so its scale is BC's token mean.
        self.mean_length = float(np.mean(lengths)) if lengths else 1.0
        self._saved: list[tuple[dict, dict]] = []

    def _optimizer(self, model: torch.nn.Module) -> torch.optim.Optimizer:
        return torch.optim.Adam(model.parameters(), lr=self.learning_rate)

    def _batch(self, rows: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
        batch = self.collate([{"input_ids": r["input_ids"], "labels": r["labels"]} for r in rows])
        return {k: v.to(self.device) for k, v in batch.items()}

    def train_cluster(
        self, j: int, weights: torch.Tensor | None, steps: int, desc: str | None = None
    ) -> None:
        """``steps`` Adam steps of cluster j on batches drawn ∝ ``weights`` [n] (None:
        uniformly, each row once per pass)."""
        from tqdm.auto import tqdm

        model, optimizer = self.models[j], self.optimizers[j]
        model.train()
        n = len(self.rows)
        order: list[int] = []
        for _ in tqdm(range(steps), desc=desc or f"M-step (cluster {j})", leave=False):
            if weights is None:
                if len(order) < self.batch_size:
                    order += torch.randperm(n, generator=self.generator).tolist()
                chosen, order = order[: self.batch_size], order[self.batch_size :]
            else:
                mass = weights.double().clamp(min=0)
                chosen = torch.multinomial(
                    mass, self.batch_size, replacement=True, generator=self.generator
                ).tolist()
            batch = self._batch([self.rows[i] for i in chosen])
            logits = model(
                input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                decoder_input_ids=model.prepare_decoder_input_ids_from_labels(
                    labels=batch["labels"].clamp(min=0)),
            ).logits.float()  # fmt: skip
            token_nll = torch.nn.functional.cross_entropy(
                logits.transpose(1, 2), batch["labels"], ignore_index=-100, reduction="sum"
            )
            loss = token_nll / (len(chosen) * self.mean_length)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            self.steps_taken += 1

    def fit(self, responsibilities: torch.Tensor) -> None:
        for j in range(len(self.models)):
            mass = responsibilities[:, j]
            if float(mass.sum()) <= 0:
                continue  # an empty cluster has no demonstration to learn from
            self.train_cluster(j, mass, self.steps)

    def log_likelihoods(self) -> torch.Tensor:
        columns = []
        back = torch.empty(len(self._order), dtype=torch.long)
        back[torch.tensor(self._order, dtype=torch.long)] = torch.arange(len(self._order))
        for model in self.models:
            columns.append(sequence_log_likelihoods(model, self._eval_batches)[back])
        return torch.stack(columns, dim=1)

    def snapshot(self) -> None:
        self._saved = [({k: v.detach().clone() for k, v in m.state_dict().items()},
                        copy.deepcopy(o.state_dict()))
                       for m, o in zip(self.models, self.optimizers, strict=True)]  # fmt: skip

    def revert(self, cluster: int) -> None:
        weights, state = self._saved[cluster]
        self.models[cluster].load_state_dict(weights)
        self.optimizers[cluster].load_state_dict(state)


# ---------------------------------------------------------------------- initialisation
def kmeans_responsibilities(
    sources: Sequence[str], k: int, dims: int, seed: int, features: str = "char"
) -> torch.Tensor:
    """[n, K] one-hot: k-means (10 restarts) of the sources' L2-normalised TF-IDF vectors
    reduced by truncated SVD to ``dims`` (LSA), scikit-learn throughout. ``features``:
    ``char`` — character 1–3-grams within words, case kept (a domain shows in its casing,
    its @ / # / punctuation and its morphology as much as in its words); ``word`` — the
    lower-cased words."""
    from sklearn.cluster import KMeans
    from sklearn.decomposition import TruncatedSVD
    from sklearn.feature_extraction.text import TfidfVectorizer
    from sklearn.preprocessing import normalize

    if len(sources) < k:
        raise SeqilError(f"{len(sources)} demonstrations cannot fill {k} clusters")
    if features not in KMEANS_FEATURES:
        raise SeqilError(f"kmeans_features must be one of {', '.join(KMEANS_FEATURES)}, got "
                         f"{features!r}")  # fmt: skip
    if features == "char":
        vectorizer = TfidfVectorizer(analyzer="char_wb", ngram_range=(1, 3), lowercase=False,
                                     sublinear_tf=True)  # fmt: skip
    else:
        vectorizer = TfidfVectorizer(token_pattern=r"\S+", sublinear_tf=True)
    tfidf = vectorizer.fit_transform(sources)
    dims = min(dims, tfidf.shape[1] - 1, len(sources) - 1)
    points = tfidf
    if dims >= 1:
        points = normalize(TruncatedSVD(dims, random_state=seed).fit_transform(tfidf))
    labels = KMeans(k, n_init=10, random_state=seed).fit_predict(points)
    return torch.nn.functional.one_hot(torch.as_tensor(labels, dtype=torch.long), k).double()


# ---------------------------------------------------------------------- the learner
def _state_dir(config: EMMixtureConfig) -> Path:
    return Path(config.output_dir) / STATE_DIR


def _save_state(config: EMMixtureConfig, clusters: PolicyClusters, result: EMResult,
                steps: int) -> None:  # fmt: skip
    """Every cluster's weights and the EM record, written so a crash keeps the last whole
    iteration (weights first, the record that names them last)."""
    from safetensors.torch import save_model

    from seqil.runs import write_json_atomic

    folder = _state_dir(config)
    folder.mkdir(parents=True, exist_ok=True)
    iteration = len(result.log_likelihoods)
    for j, model in enumerate(clusters.models):
        tmp = folder / f"cluster-{j}.it{iteration}.safetensors.tmp"
        save_model(model, str(tmp))  # the tied embeddings once
        tmp.replace(folder / f"cluster-{j}.it{iteration}.safetensors")
    write_json_atomic(folder / "state.json", {
        "format": MIXTURE_FORMAT, "iteration": iteration, "train_steps": steps,
        "responsibilities": result.responsibilities.tolist(),
        "priors": result.priors.tolist(), "log_likelihoods": list(result.log_likelihoods),
        "kept": [list(k) for k in result.kept], "converged": result.converged,
    })  # fmt: skip
    for old in folder.glob("cluster-*.it*.safetensors"):
        if not old.name.endswith(f".it{iteration}.safetensors"):
            old.unlink()


def _load_state(config: EMMixtureConfig, clusters: PolicyClusters) -> tuple[EMResult, int] | None:
    from safetensors.torch import load_model

    state_file = _state_dir(config) / "state.json"
    if not (config.resume and state_file.is_file()):
        return None
    state = json.loads(state_file.read_text(encoding="utf-8"))
    if state.get("format") != MIXTURE_FORMAT:
        raise SeqilError(f"{state_file}: EM state format {state.get('format')!r}, expected "
                         f"{MIXTURE_FORMAT}")  # fmt: skip
    z = torch.tensor(state["responsibilities"], dtype=torch.float64)
    if z.shape != (len(clusters.rows), len(clusters.models)):
        raise SeqilError(f"{state_file}: responsibilities of shape {tuple(z.shape)}, but the "
                         f"run has {len(clusters.rows)} demonstrations and "
                         f"{len(clusters.models)} clusters")  # fmt: skip
    iteration = int(state["iteration"])
    for j, model in enumerate(clusters.models):
        path = _state_dir(config) / f"cluster-{j}.it{iteration}.safetensors"
        load_model(model, str(path), device=str(clusters.device))
    result = EMResult(z, torch.tensor(state["priors"], dtype=torch.float64),
                      tuple(state["log_likelihoods"]),
                      tuple(tuple(k) for k in state["kept"]), bool(state["converged"]))  # fmt: skip
    return result, int(state["train_steps"])


def train(config: EMMixtureConfig) -> dict[str, Any]:
    """Run EM over the pool; save the clusters, priors and responsibilities; return the
    routed mixture's dev metrics with the clusters' agreement with the hidden origins."""
    from tqdm.auto import tqdm

    from seqil.algorithms.setup import prepare
    from seqil.runs import check_not_clobbering
    from seqil.tasks.pooled import origins_of

    check_not_clobbering(config)
    prepared = prepare(config)
    device = torch.device("cpu" if config.use_cpu or not torch.cuda.is_available() else "cuda")
    prepared.model.to(device)
    torch.manual_seed(config.seed)
    rows = [{"input_ids": r["input_ids"], "labels": r["labels"]} for r in prepared.train]
    k = config.clusters
    base = PolicyClusters(prepared.model, rows, 1, config.m_step_steps, config.learning_rate,
                          config.per_device_train_batch_size, prepared.pad_id, config.seed,
                          config.per_device_eval_batch_size)  # fmt: skip
    clusters = None
    resumed = None
    state_file = _state_dir(config) / "state.json"
    if config.resume and state_file.is_file():
        clusters = PolicyClusters(prepared.model, rows, k, config.m_step_steps,
                                  config.learning_rate, config.per_device_train_batch_size,
                                  prepared.pad_id, config.seed + 1,
                                  config.per_device_eval_batch_size)  # fmt: skip
        resumed = _load_state(config, clusters)
    if resumed is None:
        base.train_cluster(0, None, config.init_steps, "BC start")  # every cluster's start
        clusters = PolicyClusters(base.models[0], rows, k, config.m_step_steps,
                                  config.learning_rate, config.per_device_train_batch_size,
                                  prepared.pad_id, config.seed + 1,
                                  config.per_device_eval_batch_size)  # fmt: skip
        if config.init == "kmeans":
            z0 = kmeans_responsibilities(list(prepared.train_raw["source"]), k,
                                         config.kmeans_dims, config.seed,
                                         config.kmeans_features)  # fmt: skip
        else:
            for j in range(k):
                clusters.train_cluster(j, None, config.m_step_steps)
            z0, _ = e_step(clusters.log_likelihoods(), torch.full((k,), -math.log(k)))
        start, steps_before = None, config.init_steps
    else:
        start, steps_before = resumed
        z0 = start.responsibilities
    assert clusters is not None
    taken_before = 0  # the clusters were made above: every step they took counts
    bar = tqdm(total=config.em_iterations, initial=len(start.log_likelihoods) if start else 0,
               desc="em iterations")  # fmt: skip

    def after(result: EMResult, _: torch.Tensor) -> None:
        steps = steps_before + clusters.steps_taken - taken_before
        _save_state(config, clusters, result, steps)
        bar.update(1)
        bar.set_postfix(ll_per_demo=f"{result.log_likelihoods[-1] / len(rows):.3f}",
                        priors=",".join(f"{p:.2f}" for p in result.priors.tolist()))  # fmt: skip

    if start is not None and (start.converged or len(start.log_likelihoods)
                              >= config.em_iterations):  # fmt: skip
        result = start
    else:
        result = run_em(clusters, z0, config.em_iterations, config.tolerance,
                        config.m_step_check, start, after)  # fmt: skip
    bar.close()
    steps = steps_before + clusters.steps_taken - taken_before
    origins = list(origins_of(prepared.train_raw))
    return finish_mixture(prepared, config, clusters.models, result, origins, steps)


def routed_dev_metrics(
    prepared: Any, models: Sequence[torch.nn.Module]
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """The routed mixture on the dev split: the task's metrics and the oracle loss of the
    routed outputs, how many inputs each cluster took, and (the dev split keeps its origin)
    the routes' agreement with the hidden origins and each origin's own metrics."""
    from seqil.mdp.batching import strip_reference
    from seqil.tasks.pooled import ORIGIN_COLUMN

    routes, outputs, _ = route_by_confidence(
        models, prepared.action_mask(), prepared.eval, max_length=prepared.task.max_target_length,
        eos_id=prepared.eos_id, pad_id=prepared.pad_id,
        batch_size=prepared.config.per_device_eval_batch_size,
    )  # fmt: skip
    task, raw = prepared.task, prepared.eval_raw
    predictions = [task.decode(o, prepared.tokenizer) for o in outputs]
    references = [list(r) for r in raw["references"]]
    metrics = dict(task.compute_metrics(predictions, references))
    refs = [strip_reference(x, prepared.eos_id, prepared.pad_id) for x in prepared.eval["labels"]]
    losses = [float(prepared.oracle.loss(o, r)) for o, r in zip(outputs, refs, strict=True)]
    metrics["oracle_loss"] = float(np.mean(losses)) if losses else 0.0
    metrics["examples"] = float(len(outputs))
    for j in range(len(models)):
        metrics[f"routed_to_{j}"] = float(sum(r == j for r in routes))
    if ORIGIN_COLUMN in raw.column_names:
        origins = list(raw[ORIGIN_COLUMN])
        metrics.update({f"routing_{k}": v for k, v in cluster_agreement(routes, origins).items()})
        for origin in sorted(set(origins)):
            mine = [i for i, o in enumerate(origins) if o == origin]
            scores = task.compute_metrics([predictions[i] for i in mine],
                                          [references[i] for i in mine])  # fmt: skip
            metrics.update({f"{origin}/{name}": float(v) for name, v in scores.items()})
    records = [
        {"source": src, "prediction": pred, "references": refs_, "oracle_loss": loss,
         "cluster": route}
        for src, pred, refs_, loss, route in zip(raw["source"], predictions, references, losses,
                                                 routes, strict=True)
    ]  # fmt: skip
    return metrics, records


def finish_mixture(
    prepared: Any,
    config: EMMixtureConfig,
    models: Sequence[torch.nn.Module],
    result: EMResult,
    origins: Sequence[str],
    steps: int,
) -> dict[str, Any]:
    """Save every cluster as a run folder, the mixture record and the responsibilities;
    evaluate the routed mixture on the dev split."""
    import dataclasses

    from seqil.algorithms.trainer import evaluate_policy
    from seqil.runs import CONFIG_FILE, TOKENIZER_DIR, save_run, write_json_atomic

    out = Path(config.output_dir)
    assignments = result.responsibilities.argmax(dim=1).tolist()
    agreement = cluster_agreement(assignments, origins)
    majority = cluster_origins(assignments, origins, len(models))
    for j, model in enumerate(models):
        model.eval()
        one = dataclasses.replace(prepared, model=model)
        metrics, records = evaluate_policy(one)
        metrics.update({"train_steps": float(steps), "total_steps": float(steps),
                        "cluster": float(j), "prior": float(result.priors[j])})  # fmt: skip
        save_run(one, out / "clusters" / f"cluster-{j}", metrics, records)
    metrics, records = routed_dev_metrics(prepared, models)
    metrics.update({f"train_{name}": value for name, value in agreement.items()})
    metrics.update({
        "train_steps": float(steps), "total_steps": float(steps),
        "em_iterations": float(len(result.log_likelihoods)),
        "log_likelihood": float(result.log_likelihoods[-1]),
        "log_likelihood_per_demonstration": float(result.log_likelihoods[-1]) / len(origins),
        "log_likelihood_falls": float(len(result.falls)),
        "converged": float(result.converged),
    })  # fmt: skip
    prepared.tokenizer.save_pretrained(out / TOKENIZER_DIR)
    prepared.tokenizer.save_pretrained(out)
    write_json_atomic(out / CONFIG_FILE, json.loads(prepared.config.to_json_string()))
    write_json_atomic(out / "responsibilities.json", {
        "format": MIXTURE_FORMAT,
        "note": "z of every training demonstration (train split order); origin is the "
                "hidden expert, read only to judge the clusters",
        "rows": [{"z": z, "origin": o} for z, o in
                 zip(result.responsibilities.tolist(), origins, strict=True)],
    })  # fmt: skip
    write_json_atomic(out / MIXTURE_FILE, {
        "format": MIXTURE_FORMAT, "clusters": len(models),
        "cluster_dirs": [f"clusters/cluster-{j}" for j in range(len(models))],
        "priors": result.priors.tolist(), "log_likelihoods": list(result.log_likelihoods),
        "kept": [list(k) for k in result.kept], "converged": result.converged,
        "init": config.init, "routing": config.routing,
        "train_agreement": agreement, "cluster_majority_origin": majority,
        "train_steps": steps,
    })  # fmt: skip
    if records:
        with (out / "predictions.jsonl.tmp").open("w", encoding="utf-8") as handle:
            for record in records:
                handle.write(json.dumps(record, ensure_ascii=False) + "\n")
        (out / "predictions.jsonl.tmp").replace(out / "predictions.jsonl")
    write_json_atomic(out / "metrics.json", metrics)
    return metrics


__all__ = [
    "ClusterModels",
    "EMMixtureConfig",
    "EMResult",
    "PolicyClusters",
    "e_step",
    "kmeans_responsibilities",
    "m_step_priors",
    "routed_dev_metrics",
    "run_em",
    "train",
    "weighted_log_likelihoods",
]
