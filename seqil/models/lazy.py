"""Lazy policies: act by the expert's actions at the nearest stored states (kNN and LWL).

A lazy learner does not fit weights: it stores the expert's (φ(s), a*) pairs of the
training demonstrations — every state of every reference under teacher forcing, the EOS
state included — and acts at a new state s by the actions of its k nearest stored states
(Cover and Hart 1967), each counted once (``knn``: majority vote) or weighted by a kernel of
its distance (``lwl``, locally weighted learning, Atkeson, Moore and Schaal 1997):

    w_i = K(‖φ(s) − φ(s_i)‖ / h),  K(u) = exp(−u² / 2) (Gaussian) or 1 (uniform, = kNN),
    v(a | s) = Σ_{i ∈ kNN(s), a_i = a} w_i / Σ_{i ∈ kNN(s)} w_i.

φ is the one state representation of ``seqil/models/features.py`` (the last decoder hidden
state of a frozen policy after [start] + prefix), from a frozen feature model — by default a
BC-trained policy. The bandwidth h is given, or the median distance from a stored state to
its k nearest other stored states (computed once when the store is built, saved with it).

The scores handed to the decoder are the log of a mixture of the vote with the frozen
policy's own distribution π_φ (softmax of its logits):

    score(a | s) = log((1 − ε) v(a | s) + ε π_φ(a | s)),  ε = ``tie_epsilon`` (default 1e-4).

Why: the decoder masks the scores with the task's allowed actions (docs/design.md §2.2) and
takes the argmax, so every state must rank *every* allowed action. The ε term decides only
among actions whose votes tie (for kNN, v takes values c / k and ε < 1 / (k + 1) keeps any
difference of one vote larger than any difference of ε π_φ) and at states where no
neighbour's action is allowed, which then get the frozen policy's own masked choice. It is
bounded (unlike adding ε log π_φ, which can reach −∞), every score is finite, and the
scores are a proper log-distribution, so the evaluation's teacher-forced NLL and a sampled
roll-in are meaningful too.

:class:`LazyPolicy` is what ``seqil evaluate`` and the learners' dev decode see: a
``torch.nn.Module`` that behaves like the encoder-decoder it wraps where the roll-in and the
evaluation call it (``config``, ``get_encoder``, ``forward`` with ``encoder_outputs`` and a
KV cache) and returns the scores above as its logits. It has no ``lm_head`` (so the roll-in
never swaps in a candidate-only output layer: the vote needs the full hidden state), cannot
be trained (``train()`` refuses) and has no beam search (``generate`` refuses). A run folder
holds the frozen model (``save_pretrained``), the store (``lazy_store.safetensors``: float32
features [N, d] and int64 actions [N]) and ``lazy.json`` (format version, settings, the
feature model's origin); ``seqil.models.load_model`` recognises it by ``lazy.json``.

The index (faiss: exact ``IndexFlatL2`` up to ``exact_max`` stored states, else an
``IndexIVFFlat`` trained on the store) is rebuilt when a policy is loaded, never saved; the
search runs once per decoding step for the whole batch, on the CPU.
"""

from __future__ import annotations

import inspect
import json
import math
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from seqil.errors import SeqilError
from seqil.models.features import decoder_pass

MANIFEST_FILE = "lazy.json"
STORE_FILE = "lazy_store.safetensors"
FORMAT_VERSION = 1
KINDS = ("knn", "lwl")
KERNELS = ("uniform", "gaussian")
INDEX_KINDS = ("auto", "flat", "ivf")
EXACT_MAX = 20_000
"""Default largest store searched exactly (``IndexFlatL2``); an IVF index above it.

Measured on one thread (d = 64, 128 queries, k = 16; a 2-core machine shared with other
jobs): exact search takes 12 ms at 10k stored states, 27 ms at 20k, 69 ms at 50k and
470–840 ms at 180k–200k (linear in N, once per decoding step), while the IVF index answers
in 2.5–12 ms over the same range and builds in 0.2 s (20k) to 10 s (200k). On WikiANN's
179,905 stored NER states the IVF index (1,697 cells, 16 probed) found 99.9 % of the exact
5 nearest neighbours of 9,184 dev states and the same majority action for every one."""
BANDWIDTH_SAMPLE = 2048
"""Stored states whose neighbour distances set the median bandwidth."""


@dataclass(frozen=True)
class LazySettings:
    """How a lazy policy votes and searches (saved in ``lazy.json``).

    Attributes:
        kind: ``knn`` or ``lwl`` (the learner that built it).
        k: neighbours per query.
        kernel: ``uniform`` (each neighbour one vote: kNN) or ``gaussian`` (LWL).
        bandwidth: h of the Gaussian kernel, in feature-space distance; None until resolved
            from the store (median neighbour distance).
        tie_epsilon: ε, the frozen policy's share of the scores (tie-breaker, see module).
        index: ``auto`` (exact up to ``exact_max`` states), ``flat`` or ``ivf``.
        exact_max: largest store searched exactly under ``auto``.
        nlist: IVF cells (0: 4 √N, at most N / 39 so each cell trains on ≥ 39 points).
        nprobe: IVF cells searched per query.
    """

    kind: str = "knn"
    k: int = 5
    kernel: str = "uniform"
    bandwidth: float | None = None
    tie_epsilon: float = 1e-4
    index: str = "auto"
    exact_max: int = EXACT_MAX
    nlist: int = 0
    nprobe: int = 16

    def __post_init__(self) -> None:
        check_settings(
            kind=self.kind, k=self.k, kernel=self.kernel, bandwidth=self.bandwidth,
            tie_epsilon=self.tie_epsilon, index=self.index, exact_max=self.exact_max,
            nlist=self.nlist, nprobe=self.nprobe,
        )  # fmt: skip


def check_settings(
    *,
    kind: str,
    k: int,
    kernel: str,
    bandwidth: float | None,
    tie_epsilon: float,
    index: str,
    exact_max: int,
    nlist: int,
    nprobe: int,
) -> None:
    """One-line SeqilErrors for bad lazy-policy settings (shared by the learners' configs)."""
    if kind not in KINDS:
        raise SeqilError(f"lazy policy kind must be one of {KINDS}, got {kind!r}")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise SeqilError(f"k must be an integer >= 1, got {k!r}")
    if kernel not in KERNELS:
        raise SeqilError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if bandwidth is not None and not (math.isfinite(bandwidth) and bandwidth > 0):
        raise SeqilError(f"bandwidth must be > 0 (or unset: the median rule), got {bandwidth}")
    if not (math.isfinite(tie_epsilon) and 0 < tie_epsilon * (k + 1) < 1):
        raise SeqilError(
            f"tie_epsilon must be in (0, 1 / (k + 1)) = (0, {1 / (k + 1):.3g}) so that it "
            f"only breaks ties between votes, got {tie_epsilon}"
        )
    if index not in INDEX_KINDS:
        raise SeqilError(f"index must be one of {INDEX_KINDS}, got {index!r}")
    if exact_max < 1:
        raise SeqilError(f"index_exact_max must be >= 1, got {exact_max}")
    if nlist < 0:
        raise SeqilError(f"index_nlist must be >= 0 (0: 4 sqrt(N)), got {nlist}")
    if nprobe < 1:
        raise SeqilError(f"index_nprobe must be >= 1, got {nprobe}")


class NeighbourIndex:
    """The k-nearest-neighbour search over a store of features (faiss, squared L2).

    Exact (``IndexFlatL2``) up to ``exact_max`` vectors; above it an inverted-file index
    (``IndexIVFFlat``: ``nlist`` k-means cells trained on the store, ``nprobe`` searched per
    query), whose answers may miss a true neighbour in a cell it did not probe.
    """

    def __init__(
        self,
        features: np.ndarray,
        *,
        kind: str = "auto",
        exact_max: int = EXACT_MAX,
        nlist: int = 0,
        nprobe: int = 16,
        seed: int = 0,
    ) -> None:
        import faiss  # lazily: `seqil --help` imports neither faiss nor torch

        data = np.ascontiguousarray(features, dtype=np.float32)
        if data.ndim != 2 or data.shape[0] == 0:
            raise SeqilError(f"the store must be a non-empty [N, d] array, got {data.shape}")
        size, dim = data.shape
        self.size, self.dim = size, dim
        self.kind = "flat" if kind == "flat" or (kind == "auto" and size <= exact_max) else "ivf"
        if self.kind == "flat":
            self.index = faiss.IndexFlatL2(dim)
            self.nlist = self.nprobe = 0
        else:
            self.nlist = nlist or max(1, min(round(4 * math.sqrt(size)), size // 39))
            self._quantizer = faiss.IndexFlatL2(dim)  # the IVF index borrows it: keep it alive
            self.index = faiss.IndexIVFFlat(self._quantizer, dim, self.nlist)
            self.index.cp.seed = seed
            sample = data
            if size > 256 * self.nlist:  # faiss's own cap on points per centroid
                rows = np.random.default_rng(seed).choice(size, 256 * self.nlist, replace=False)
                sample = data[np.sort(rows)]
            self.index.train(sample)
            self.nprobe = min(nprobe, self.nlist)
            self.index.nprobe = self.nprobe
        self.index.add(data)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(squared distances [Q, k] float32 ≥ 0, ids [Q, k] int64; −1 where fewer than k
        were found), nearest first."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        distances, ids = self.index.search(queries, k)
        return np.maximum(distances, 0.0), ids


def median_bandwidth(
    index: NeighbourIndex, features: np.ndarray, k: int, sample: int = BANDWIDTH_SAMPLE
) -> float:
    """The median distance from a stored state to its k nearest *other* stored states, over
    up to ``sample`` stored states (seeded): the scale on which the Gaussian kernel then
    weighs a typical neighbourhood. Falls back to the median positive distance when most
    neighbours are duplicates, and to 1 when every one is."""
    size = features.shape[0]
    rows = np.random.default_rng(0).choice(size, min(size, sample), replace=False)
    squared, ids = index.search(features[np.sort(rows)], k + 1)
    # The nearest hit is the state itself (or an identical one): drop it.
    distances = np.sqrt(squared[:, 1:][ids[:, 1:] >= 0])
    if distances.size == 0:
        return 1.0
    median = float(np.median(distances))
    if median > 0:
        return median
    positive = distances[distances > 0]
    return float(np.median(positive)) if positive.size else 1.0


def kernel_weights(
    squared_distances: torch.Tensor, valid: torch.Tensor, kernel: str, bandwidth: float | None
) -> torch.Tensor:
    """[Q, k] normalised neighbour weights w_i / Σ w (0 for missing neighbours; a row with
    none is all 0). Gaussian: w_i = exp(−d_i² / 2h²), normalised in log space so that far
    neighbourhoods do not underflow to 0 / 0."""
    if kernel == "uniform":
        log_w = torch.zeros_like(squared_distances)
    elif kernel == "gaussian":
        if bandwidth is None:
            raise SeqilError("the Gaussian kernel needs a bandwidth")
        log_w = -squared_distances.double() / (2.0 * bandwidth**2)
    else:
        raise SeqilError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    log_w = log_w.masked_fill(~valid, float("-inf"))
    any_valid = valid.any(dim=1, keepdim=True)
    weights = torch.softmax(log_w.masked_fill(~any_valid, 0.0), dim=1)
    return (weights * valid).to(squared_distances.dtype)


def vote_scores(
    neighbour_actions: torch.Tensor,
    weights: torch.Tensor,
    policy_logits: torch.Tensor,
    tie_epsilon: float,
) -> torch.Tensor:
    """[Q, V] log((1 − ε) v(a) + ε π_φ(a)) (the module's scores).

    Args:
        neighbour_actions: [Q, k] the stored actions of each query's neighbours (−1: none).
        weights: [Q, k] their normalised weights (``kernel_weights``); v(a) is the sum of the
            weights of the neighbours whose action is a.
        policy_logits: [Q, V] the frozen policy's logits at the same states.

    Only the ≤ k voted columns of a row differ from log ε + log π_φ, so no second [Q, V]
    tensor is built: each voted column is updated in place from its gathered value.
    """
    scores = torch.log_softmax(policy_logits.float(), dim=-1).add_(math.log(tie_epsilon))
    valid = neighbour_actions >= 0
    # Missing neighbours (weight 0) point at the row's nearest one, so that every write to
    # a column carries the same value; a row without neighbours rewrites column 0 unchanged.
    actions = torch.where(valid, neighbour_actions, neighbour_actions[:, :1]).clamp(min=0)
    actions = actions.to(scores.device)
    weights = (weights * valid).to(scores.device, torch.float64)
    same = actions[:, :, None] == actions[:, None, :]  # [Q, k, k]
    votes = (same * weights[:, None, :]).sum(dim=2)  # v(a_i) for each neighbour i
    current = scores.gather(1, actions).double()
    updated = torch.logaddexp(current, math.log1p(-tie_epsilon) + votes.log())
    return scores.scatter_(1, actions, updated.float())


class LazyPolicy(torch.nn.Module):
    """A kNN / LWL policy over a frozen encoder-decoder (see the module docstring).

    Args:
        model: the frozen feature model (any ``AutoModelForSeq2SeqLM``); put in eval mode and
            its parameters frozen here.
        features: [N, d] float32 φ of the stored expert states; actions: [N] int64 their
            expert actions (token ids < the model's vocabulary).
        settings: :class:`LazySettings`; a Gaussian kernel without a bandwidth gets the
            median rule's (``median_bandwidth``) here.
        feature_model: where the features come from (recorded in ``lazy.json``).
    """

    supports_beam_search = False
    """Read by ``seqil evaluate`` to refuse ``--beams`` > 1 before any decoding."""

    def __init__(
        self,
        model: torch.nn.Module,
        features: torch.Tensor,
        actions: torch.Tensor,
        settings: LazySettings,
        feature_model: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.training = False  # always: an nn.Module starts in training mode
        model.eval()
        model.requires_grad_(False)
        self.model = model
        features = torch.as_tensor(features).detach().to("cpu", torch.float32).contiguous()
        actions = torch.as_tensor(actions).detach().to("cpu", torch.int64).contiguous()
        if features.ndim != 2 or actions.shape != (features.shape[0],) or len(actions) == 0:
            raise SeqilError(
                f"a lazy store needs features [N, d] and actions [N] with N >= 1, got "
                f"{tuple(features.shape)} and {tuple(actions.shape)}"
            )
        vocab = int(model.config.vocab_size)
        if int(actions.min()) < 0 or int(actions.max()) >= vocab:
            raise SeqilError(f"stored actions must be token ids in [0, {vocab})")
        # Plain attributes, not buffers: the store stays on the CPU with faiss when the model
        # moves, and stays out of the model's state dict (it is saved on its own).
        self.store_features, self.store_actions = features, actions
        self.feature_model = dict(feature_model or {})
        self._index: NeighbourIndex | None = None
        if settings.kernel == "gaussian" and settings.bandwidth is None:
            settings = replace(
                settings,
                bandwidth=median_bandwidth(self.index_for(settings), features.numpy(), settings.k),
            )
        self.settings = settings
        # transformers 5 renamed ``past_key_values`` to ``cache``: pass it on under the
        # wrapped model's name (``forward`` below takes either).
        params = inspect.signature(model.forward).parameters
        self._cache_name = "cache" if "cache" in params else "past_key_values"

    # ---------------------------------------------------------------- the model's surface
    @property
    def config(self) -> Any:
        """The wrapped model's config (vocabulary, decoder start token)."""
        return self.model.config

    def get_encoder(self) -> torch.nn.Module:
        return self.model.get_encoder()

    def get_input_embeddings(self) -> torch.nn.Module:
        return self.model.get_input_embeddings()

    def train(self, mode: bool = True) -> LazyPolicy:
        if mode:
            raise SeqilError(
                f"a {self.settings.kind} policy is not trained by gradient steps: train its "
                "feature model (e.g. with --algo bc) and build a new store from it"
            )
        return super().train(False)

    def generate(self, *args: Any, **kwargs: Any) -> Any:
        raise SeqilError(
            f"a {self.settings.kind} policy has no beam search (its scores are neighbour "
            "votes, not a sequence model's): decode greedily (--beams 1)"
        )

    # ---------------------------------------------------------------- the store and votes
    def index_for(self, settings: LazySettings) -> NeighbourIndex:
        if self._index is None:
            self._index = NeighbourIndex(
                self.store_features.numpy(), kind=settings.index,
                exact_max=settings.exact_max, nlist=settings.nlist, nprobe=settings.nprobe,
            )  # fmt: skip
        return self._index

    @property
    def index(self) -> NeighbourIndex:
        """The faiss index over the store (built at the first query)."""
        return self.index_for(self.settings)

    @property
    def store_size(self) -> int:
        return int(self.store_actions.shape[0])

    def neighbours(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(squared distances [Q, k], stored actions [Q, k], −1 where none) of queries
        [Q, d], on the CPU."""
        squared, ids = self.index.search(features.detach().float().cpu().numpy(), self.settings.k)
        ids_t = torch.from_numpy(ids)
        actions = torch.where(ids_t >= 0, self.store_actions[ids_t.clamp(min=0)], -1)
        return torch.from_numpy(squared), actions

    def scores(self, features: torch.Tensor, policy_logits: torch.Tensor) -> torch.Tensor:
        """[..., V] the vote scores at states with φ ``features`` [..., d] and frozen-policy
        logits [..., V] (one search for all of them)."""
        lead = features.shape[:-1]
        flat = features.reshape(-1, features.shape[-1])
        squared, actions = self.neighbours(flat)
        weights = kernel_weights(
            squared, actions >= 0, self.settings.kernel, self.settings.bandwidth
        )
        logits = policy_logits.reshape(-1, policy_logits.shape[-1])
        out = vote_scores(actions, weights, logits, self.settings.tie_epsilon)
        return out.reshape(*lead, out.shape[-1])

    def forward(
        self,
        input_ids: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        decoder_input_ids: torch.Tensor | None = None,
        encoder_outputs: Any = None,
        cache: Any = None,
        past_key_values: Any = None,
        use_cache: bool | None = None,
        labels: torch.Tensor | None = None,
        **kwargs: Any,
    ) -> Any:
        """The wrapped model's forward with the vote scores as ``logits``: a teacher-forced
        pass (``input_ids``, ``decoder_input_ids`` [B, T]) or a cached decoder step
        (``encoder_outputs``, ``cache``), as the roll-in makes."""
        from transformers.modeling_outputs import Seq2SeqLMOutput

        if labels is not None:
            self.train(True)  # refuses, with the reason
        if decoder_input_ids is None:
            raise SeqilError("a lazy policy scores given decoder inputs: pass decoder_input_ids")
        inputs: dict[str, Any] = {
            "attention_mask": attention_mask,
            "decoder_input_ids": decoder_input_ids,
            **kwargs,
        }
        if encoder_outputs is not None:
            inputs["encoder_outputs"] = encoder_outputs
        else:
            inputs["input_ids"] = input_ids
        the_cache = cache if cache is not None else past_key_values
        if the_cache is not None:
            inputs[self._cache_name] = the_cache
        inputs["use_cache"] = bool(use_cache) if use_cache is not None else the_cache is not None
        with torch.no_grad():
            features, outputs = decoder_pass(self.model, **inputs)
            logits = self.scores(features, outputs.logits).to(outputs.logits.device)
        # The cache was filled in place; the roll-in reads only the logits.
        return Seq2SeqLMOutput(logits=logits)

    # ---------------------------------------------------------------- saving and loading
    def manifest(self) -> dict[str, Any]:
        """What ``lazy.json`` records."""
        return {
            "format_version": FORMAT_VERSION,
            "settings": asdict(self.settings),
            "store": {
                "file": STORE_FILE,
                "size": self.store_size,
                "dim": int(self.store_features.shape[1]),
            },
            "index": {
                "kind": self.index.kind,
                "nlist": self.index.nlist,
                "nprobe": self.index.nprobe,
            },
            "feature_model": {
                "state": "last decoder hidden state after [start] + prefix "
                "(seqil.models.features.decoder_states)",
                "model_type": getattr(self.model.config, "model_type", None),
                **self.feature_model,
            },
            "vocab_size": int(self.model.config.vocab_size),
        }

    def save_pretrained(self, save_directory: str | os.PathLike[str], **kwargs: Any) -> None:
        """The frozen model (``save_pretrained``), the store (safetensors) and ``lazy.json``
        (written last), each through a temporary name and a rename."""
        from safetensors.torch import save_file

        out = Path(save_directory)
        out.mkdir(parents=True, exist_ok=True)
        self.model.save_pretrained(out, **kwargs)
        tmp = out / (STORE_FILE + ".tmp")
        tensors = {"features": self.store_features, "actions": self.store_actions}
        save_file(tensors, str(tmp), metadata={"format_version": str(FORMAT_VERSION)})
        os.replace(tmp, out / STORE_FILE)
        tmp = out / (MANIFEST_FILE + ".tmp")
        tmp.write_text(json.dumps(self.manifest(), indent=2, sort_keys=True) + "\n", "utf-8")
        os.replace(tmp, out / MANIFEST_FILE)


def is_lazy_folder(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a folder saved by a :class:`LazyPolicy` (it has ``lazy.json``)."""
    return (Path(path) / MANIFEST_FILE).is_file()


def load_lazy_policy(folder: str | os.PathLike[str], trust_remote_code: bool = False) -> LazyPolicy:
    """The :class:`LazyPolicy` saved in ``folder`` (store read with safetensors: no pickle)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    from transformers import AutoModelForSeq2SeqLM

    folder = Path(folder)
    path = folder / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise SeqilError(f"{path}: not valid JSON ({error.msg}, line {error.lineno})") from None
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise SeqilError(
            f"{path}: lazy-policy format version {version!r}; this seqil reads {FORMAT_VERSION}"
        )
    try:
        settings = LazySettings(**manifest["settings"])
        store_file = folder / manifest["store"]["file"]
    except (KeyError, TypeError) as error:
        raise SeqilError(f"{path}: incomplete lazy-policy manifest ({error})") from None
    try:
        tensors = load_file(str(store_file))
    except (OSError, SafetensorError) as error:
        raise SeqilError(f"{store_file}: could not read the lazy store ({error})") from None
    if set(tensors) != {"features", "actions"}:
        raise SeqilError(f"{store_file}: expected tensors 'features' and 'actions'")
    try:
        model = AutoModelForSeq2SeqLM.from_pretrained(folder, trust_remote_code=trust_remote_code)
    except (OSError, ValueError, KeyError) as error:
        raise SeqilError(f"could not load the feature model of {str(folder)!r}: {error}") from error
    features = tensors["features"]
    hidden = features.shape[1] if features.ndim == 2 else None
    d_model = getattr(model.config, "d_model", getattr(model.config, "hidden_size", hidden))
    if hidden != d_model:
        raise SeqilError(
            f"{store_file}: stored features have {hidden} dimensions, the feature model {d_model}"
        )
    feature_model = {
        key: value
        for key, value in manifest.get("feature_model", {}).items()
        if key not in ("state", "model_type")
    }
    return LazyPolicy(model, features, tensors["actions"], settings, feature_model)
