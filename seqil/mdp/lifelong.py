"""Tasks seen through one frozen policy, and a linear reward's policy on them: the data side
of lifelong IRL (``seqil.algorithms.multitask.elirl``; docs/design.md §4.17), shared by the
learner and ``seqil evaluate``. Two forms:

- **the lattice** (NER): every task of a lifelong family (the members of a pool,
  ``seqil.tasks.pooled``) is one ``LatticeData`` on the union tag set: the frozen encoder's
  states of its source words, its demonstrated tags and the task's own allowed tags. A
  reward θ (``linear_crf_size`` layout, ``seqil.models.lattice``) is decoded on a task by the
  mode (Viterbi) of its CRF over that task's tags: the soft-optimal policy's most likely
  output.
- **the sampled form** (every other task: descrambling): R_θ(ζ) = θᵀμ(ζ), μ(ζ) = Σ_t
  [φ(s_t, a_t); 1] the feature counts of the frozen policy's pair features
  (``seqil.algorithms.features.StateFeatures``) and the output's length. A task is one
  ``CountsData``: the counts and log q of its demonstrations and of ``k`` samples of the
  frozen policy per source (the proposal of the sampled MaxEnt estimator), and the
  frozen policy's greedy output. θ is decoded on a source by the candidate (greedy output
  first, then the samples) of highest R_θ: the mode of p_θ ∝ exp R_θ over the proposal's
  support, which stands in for the soft-optimal policy that no lattice gives exactly.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from seqil.errors import SeqilError
from seqil.models import lattice as crf

LIFELONG_FORMAT = 1
STATE_DIR = "elirl"
METHODS = ("elirl", "independent", "sequential", "joint")


@dataclass(frozen=True)
class LatticeData:
    """One task's demonstrations on the union lattice, over frozen states.

    Attributes:
        states: [n, T, D] the frozen encoder's states of each source word.
        lengths: [n] words per row (>= 1).
        tags: [n, T] each word's demonstrated tag (an index into the union tags).
        allowed: [n, T, K] the task's own tags (and the lattice's start rule).
    """

    states: torch.Tensor
    lengths: torch.Tensor
    tags: torch.Tensor
    allowed: torch.Tensor

    def __post_init__(self) -> None:
        n, steps = self.states.shape[:2]
        if (self.lengths.shape != (n,) or self.tags.shape != (n, steps)
                or self.allowed.shape[:2] != (n, steps)):  # fmt: skip
            raise SeqilError("states [n, T, D], lengths [n], tags [n, T] and allowed [n, T, K] "
                             "must agree")  # fmt: skip

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def head(self, n: int) -> LatticeData:
        rows = min(n, len(self))
        width = max(int(self.lengths[:rows].max()), 1) if rows else 1
        return LatticeData(self.states[:rows, :width], self.lengths[:rows],
                           self.tags[:rows, :width], self.allowed[:rows, :width])  # fmt: skip


def concatenate(parts: Sequence[LatticeData]) -> LatticeData:
    """The rows of several tasks' data as one (padded to the longest)."""
    width = max(int(p.states.shape[1]) for p in parts)

    def pad(x: torch.Tensor, value: Any = 0) -> torch.Tensor:
        extra = width - x.shape[1]
        if extra == 0:
            return x
        shape = (x.shape[0], extra, *x.shape[2:])
        return torch.cat([x, torch.full(shape, value, dtype=x.dtype)], dim=1)

    return LatticeData(torch.cat([pad(p.states) for p in parts]),
                       torch.cat([p.lengths for p in parts]),
                       torch.cat([pad(p.tags) for p in parts]),
                       torch.cat([pad(p.allowed, False) for p in parts]))  # fmt: skip


def task_coordinates(own: torch.Tensor, state_dim: int) -> torch.Tensor:
    """[d] bool: the coordinates of θ (``linear_crf_size`` layout) a task with tags ``own``
    [K] bool reads — its tags' unary rows and biases, the transitions among them, their
    start and end potentials."""
    tags = own.shape[0]
    unary = own.unsqueeze(1).expand(tags, state_dim).reshape(-1)
    pairs = (own.unsqueeze(1) & own.unsqueeze(0)).reshape(-1)
    return torch.cat([unary, own, pairs, own, own])


def decode_tags(
    theta: torch.Tensor, data: LatticeData, tags: int, pair_allowed: torch.Tensor | None
) -> torch.Tensor:
    """[n, T] the mode (Viterbi) of p_θ over each row's allowed tags: the task's policy."""
    with torch.no_grad():
        unary, transitions, start, end = crf.linear_crf_terms(theta.float(), data.states, tags)
        path, _ = crf.viterbi(unary, transitions, start, end, data.lengths, data.allowed,
                              pair_allowed)  # fmt: skip
    return path


def split_rows(
    task: Any,
    tokenizer: Any,
    encoder: torch.nn.Module,
    raw: Any,
    encoded: Any,
) -> tuple[dict[str, LatticeData], dict[str, list[list[str]]], dict[str, torch.Tensor]]:
    """Each member's rows of one split of a pool: ({name: LatticeData}, {name: references},
    {name: its own tags [K] bool})."""
    from seqil.tasks.pooled import ORIGIN_COLUMN

    lattice = task.lattice(tokenizer)
    if lattice is None:
        raise SeqilError(f"lifelong IRL needs tasks whose outputs are a tag lattice (ner); the "
                         f"family's members are {task.kind}")  # fmt: skip
    union = task.label_names
    vocab = int(encoder.config.vocab_size)
    rows, references, own = {}, {}, {}
    encoder.eval()
    origins = list(raw[ORIGIN_COLUMN])
    for name, expert in zip(task.origins, task.experts, strict=True):
        labels = set(expert.label_names)
        own[name] = torch.tensor([label in labels for label in union])
        mine = [i for i, o in enumerate(origins) if o == name]
        if not mine:
            raise SeqilError(f"task {name!r} has no rows in this split")
        rows[name] = lattice_rows(encoder, encoded.select(mine), lattice, vocab, own[name],
                                  int(tokenizer.pad_token_id))  # fmt: skip
        references[name] = [list(r) for r in raw.select(mine)["references"]]
    return rows, references, own


@dataclass
class LifelongTasks:
    """Every task's train and evaluation data on the union lattice, and how to score a θ.

    Built once per run: the frozen encoder's states are computed once per split.
    """

    form = "lattice"

    names: list[str]
    train: dict[str, LatticeData]
    evaluation: dict[str, LatticeData]
    own: dict[str, torch.Tensor]
    references: dict[str, list[list[str]]]
    tag_ids: tuple[int, ...]
    pair_allowed: torch.Tensor | None
    task: Any
    tokenizer: Any
    metric: str

    @property
    def tags(self) -> int:
        return len(self.tag_ids)

    @property
    def state_dim(self) -> int:
        return int(next(iter(self.train.values())).states.shape[-1])

    @property
    def size(self) -> int:
        """d, the length of θ."""
        return crf.linear_crf_size(self.state_dim, self.tags)

    def coordinates(self, name: str) -> torch.Tensor:
        return task_coordinates(self.own[name], self.state_dim)

    def joined(self, names: Sequence[str]) -> LatticeData:
        """Several tasks' training rows as one (the joint comparison's data)."""
        return concatenate([self.train[n] for n in names])

    def score(self, theta: torch.Tensor, name: str) -> dict[str, float]:
        """Task ``name``'s metrics of the Viterbi policy of θ on the evaluation split."""
        data = self.evaluation[name]
        path = decode_tags(theta, data, self.tags, self.pair_allowed)
        ids = torch.tensor(self.tag_ids)[path]
        outputs = [row[: int(n)].tolist() for row, n in zip(ids, data.lengths, strict=True)]
        predictions = [self.task.decode(o, self.tokenizer) for o in outputs]
        return {k: float(v) for k, v in
                self.task.compute_metrics(predictions, self.references[name]).items()}  # fmt: skip


def lattice_rows(
    encoder: torch.nn.Module, encoded: Any, lattice: Any, vocab: int, own: torch.Tensor,
    pad_id: int, batch_size: int = 128,
) -> LatticeData:  # fmt: skip
    """The frozen states, lengths, demonstrated tags and the task's allowed tags of every
    row of an encoded split (``input_ids``, ``labels``)."""
    from seqil.models.crf_tagger import CRFTagger

    tagger = CRFTagger(encoder, lattice, vocab)
    tagger.tag_index = tagger.tag_index.cpu()  # the labels are mapped on the host
    device = next(encoder.parameters()).device
    rows = list(zip(encoded["input_ids"], encoded["labels"], strict=True))
    if not rows:
        raise SeqilError("a task has no rows in this split")
    width = max(max(len(i) - 1, 1) for i, _ in rows)
    states, lengths, tags = [], [], []
    for begin in range(0, len(rows), batch_size):
        chunk = rows[begin : begin + batch_size]
        longest = max(len(i) for i, _ in chunk)
        ids = torch.full((len(chunk), longest), pad_id, dtype=torch.long)
        mask = torch.zeros((len(chunk), longest), dtype=torch.long)
        labels = torch.full((len(chunk), longest), -100, dtype=torch.long)
        for r, (i, lab) in enumerate(chunk):
            ids[r, : len(i)], mask[r, : len(i)] = torch.tensor(i), 1
            labels[r, : len(lab)] = torch.tensor(lab)[:longest]
        h, n = tagger.encode(ids.to(device), mask.to(device))
        h = h.cpu()[:, :width]
        if h.shape[1] < width:
            h = torch.nn.functional.pad(h, (0, 0, 0, width - h.shape[1]))
        states.append(h)
        lengths.append(n.cpu().clamp(min=1))
        tags.append(tagger.tags_of(labels, width))
    states_t, lengths_t, tags_t = torch.cat(states), torch.cat(lengths), torch.cat(tags)
    allowed = own.view(1, 1, -1).expand(states_t.shape[0], width, -1).clone()
    if lattice.start_allowed is not None:
        allowed[:, 0] &= lattice.start_allowed
    return LatticeData(states_t, lengths_t, tags_t, allowed)


def build_tasks(
    task: Any, tokenizer: Any, encoder: torch.nn.Module, train: tuple[Any, Any],
    evaluation: tuple[Any, Any], metric: str,
) -> LifelongTasks:  # fmt: skip
    """Each member's rows of a pool's training and evaluation splits (each ``(raw,
    encoded)``) on the union lattice, scored by ``metric``."""
    if metric not in task.metric_names:
        raise SeqilError(f"metric must be one of {', '.join(task.metric_names)}, got {metric!r}")
    train_rows, _, own = split_rows(task, tokenizer, encoder, *train)
    eval_rows, references, _ = split_rows(task, tokenizer, encoder, *evaluation)
    lattice = task.lattice(tokenizer)
    return LifelongTasks(list(task.origins), train_rows, eval_rows, own, references,
                         tuple(lattice.tag_ids), lattice.pair_allowed, task, tokenizer,
                         metric)  # fmt: skip


# ---------------------------------------------------------------------- the sampled form
@dataclass(frozen=True)
class CountsData:
    """One task's rows as feature counts μ(ζ) = Σ_t [φ(s_t, a_t); 1] over one frozen policy.

    Attributes:
        expert: [n, p] the demonstrations' counts.
        expert_log_q: [n] log q(ζ_D) of each demonstration under the frozen policy (masked).
        samples: [n, k, p] the counts of k samples of the frozen policy per source.
        log_q: [n, k] their log q (the proposal of the sampled estimator of log Z).
        greedy: [n, p] the counts of the frozen policy's greedy output.
        outputs: per row, the candidates' output ids (EOS stripped): greedy first, then
            the k samples, in the order of ``greedy`` and ``samples``.
        references: per row, the demonstration's ids (EOS stripped): what the task's token
            scores compare an output with.
    """

    expert: torch.Tensor
    expert_log_q: torch.Tensor
    samples: torch.Tensor
    log_q: torch.Tensor
    greedy: torch.Tensor
    outputs: tuple[tuple[tuple[int, ...], ...], ...]
    references: tuple[tuple[int, ...], ...]

    def __post_init__(self) -> None:
        n, p = self.expert.shape
        k = self.samples.shape[1] if self.samples.dim() == 3 else -1
        if (self.expert_log_q.shape != (n,) or self.samples.shape != (n, k, p)
                or self.log_q.shape != (n, k) or self.greedy.shape != (n, p)
                or len(self.outputs) != n or len(self.references) != n
                or any(len(row) != k + 1 for row in self.outputs)):  # fmt: skip
            raise SeqilError("expert [n, p], expert_log_q [n], samples [n, k, p], log_q [n, k], "
                             "greedy [n, p], n rows of k + 1 outputs and n references must "
                             "agree")  # fmt: skip
        finite = torch.isfinite(self.log_q).all() and torch.isfinite(self.expert_log_q).all()
        if not bool(finite):
            raise SeqilError(
                "a sample or demonstration the frozen policy cannot produce "
                "(log q = −inf): the sampled estimator has nothing to weigh"
            )

    def __len__(self) -> int:
        return int(self.expert.shape[0])

    def head(self, n: int) -> CountsData:
        rows = slice(0, min(n, len(self)))
        return CountsData(self.expert[rows], self.expert_log_q[rows], self.samples[rows],
                          self.log_q[rows], self.greedy[rows], self.outputs[rows],
                          self.references[rows])  # fmt: skip

    def candidates(self) -> torch.Tensor:
        """[n, k + 1, p] the decode's candidates: the greedy output, then the samples."""
        return torch.cat([self.greedy[:, None], self.samples], dim=1)


def concatenate_counts(parts: Sequence[CountsData]) -> CountsData:
    """The rows of several tasks' counts as one (every part has the same k)."""
    if len({int(p.samples.shape[1]) for p in parts}) != 1:
        raise SeqilError("the tasks' counts have different numbers of samples per source")
    return CountsData(*(torch.cat([getattr(p, f) for p in parts]) for f in
                        ("expert", "expert_log_q", "samples", "log_q", "greedy")),
                      tuple(row for p in parts for row in p.outputs),
                      tuple(row for p in parts for row in p.references))  # fmt: skip


def pair_rows(
    features: Any, input_ids: torch.Tensor, attention: torch.Tensor, tokens: torch.Tensor,
    live: torch.Tensor, pad_id: int,
) -> torch.Tensor:  # fmt: skip
    """[B, T, p] [φ(s_t, a_t); 1] along action sequences ``tokens`` [B, T] (EOS included),
    zero where ``live`` is off: R_θ(ζ) = Σ_t θᵀ(this)[t], and its sum over t is μ(ζ)."""
    tokens = torch.where(live, tokens, torch.full_like(tokens, pad_id))
    states = features.states(input_ids, attention, tokens)
    pairs = features.pairs(states, tokens).float()
    ones = live.float().unsqueeze(-1).to(pairs.device)
    return torch.cat([pairs * ones, ones], dim=-1)


def action_log_probs(
    model: torch.nn.Module, actions: Any, input_ids: torch.Tensor, attention: torch.Tensor,
    tokens: torch.Tensor, live: torch.Tensor, pad_id: int,
) -> torch.Tensor:  # fmt: skip
    """[B, T] log π(a_t | s_t) of ``tokens`` under the task mask (teacher-forced, with the
    gradient of ``model``), 0 where ``live`` is off."""
    from seqil.mdp.actions import state_masks

    tokens = torch.where(live, tokens, torch.full_like(tokens, pad_id))
    start = model.config.decoder_start_token_id
    start = pad_id if start is None else int(start)
    decoder = torch.cat([torch.full_like(tokens[:, :1], start), tokens[:, :-1]], dim=1)
    logits = model(input_ids=input_ids, attention_mask=attention,
                   decoder_input_ids=decoder).logits.float()  # fmt: skip
    allowed = state_masks(actions, input_ids, tokens, tokens.shape[1], logits.shape[-1])
    log_probs = torch.log_softmax(logits.masked_fill(~allowed.to(logits.device), float("-inf")), -1)
    picked = log_probs.gather(2, tokens[..., None])[..., 0]
    return torch.where(live, picked, torch.zeros_like(picked))


def _counts_and_log_q(
    model: torch.nn.Module, features: Any, actions: Any, input_ids: torch.Tensor,
    attention: torch.Tensor, tokens: torch.Tensor, live: torch.Tensor, pad_id: int,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """([B, p] μ over the live actions, [B] Σ_t log π(a_t | s_t)) of ``tokens`` [B, T]."""
    counts = pair_rows(features, input_ids, attention, tokens, live, pad_id).sum(1)
    log_q = action_log_probs(model, actions, input_ids, attention, tokens, live, pad_id).sum(1)
    return counts.cpu(), log_q.cpu()


def counts_rows(
    model: torch.nn.Module, features: Any, actions: Any, encoded: Any, *, samples: int,
    max_length: int, eos_id: int, pad_id: int, seed: int, batch_size: int = 32,
) -> CountsData:  # fmt: skip
    """The ``CountsData`` of every row of an encoded split (``input_ids``, ``labels``):
    the demonstrations, ``samples`` masked samples per source of the frozen ``model``
    (drawn from a generator seeded with ``seed``: the same rows give the same samples) and
    its greedy output. ``features``: the frozen pair features (``StateFeatures``)."""
    from seqil.mdp.batching import pad_batch
    from seqil.mdp.rollin import roll_in

    rows = list(zip(encoded["input_ids"], encoded["labels"], strict=True))
    if not rows:
        raise SeqilError("a task has no rows in this split")
    device = next(model.parameters()).device
    generator = torch.Generator(device=device).manual_seed(int(seed))
    parts: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("expert", "expert_q", "samples", "q", "greedy")
    }
    outputs: list[tuple[tuple[int, ...], ...]] = []
    references: list[tuple[int, ...]] = []
    model.eval()
    with torch.no_grad():
        for begin in range(0, len(rows), batch_size):
            chunk = rows[begin : begin + batch_size]
            ids = pad_batch([list(i) for i, _ in chunk], pad_id).to(device)
            mask = (ids != pad_id).long()
            labels = pad_batch([[t for t in lab if t >= 0] for _, lab in chunk], -100).to(device)
            live = labels >= 0
            counts, log_q = _counts_and_log_q(model, features, actions, ids, mask,
                                              labels.clamp(min=0), live, pad_id)  # fmt: skip
            parts["expert"].append(counts)
            parts["expert_q"].append(log_q)
            many, many_mask = ids.repeat_interleave(samples, 0), mask.repeat_interleave(samples, 0)
            drawn = roll_in(model, many, many_mask, max_length=max_length, eos_id=eos_id,
                            pad_id=pad_id, action_mask=actions, sample=True,
                            generator=generator)  # fmt: skip
            greedy = roll_in(model, ids, mask, max_length=max_length, eos_id=eos_id,
                             pad_id=pad_id, action_mask=actions)  # fmt: skip
            for rollin, src, src_mask, key, q_key in (
                (drawn, many, many_mask, "samples", "q"),
                (greedy, ids, mask, "greedy", None),
            ):
                tokens = rollin.tokens.to(device)
                steps = torch.arange(tokens.shape[1], device=device)[None, :]
                on = steps < rollin.lengths.to(device)[:, None]
                counts, log_q = _counts_and_log_q(model, features, actions, src, src_mask,
                                                  tokens, on, pad_id)  # fmt: skip
                if key == "samples":
                    counts = counts.view(len(chunk), samples, -1)
                    parts[q_key].append(log_q.view(len(chunk), samples))
                parts[key].append(counts)
            drawn_out, greedy_out = drawn.outputs(), greedy.outputs()
            for r in range(len(chunk)):
                mine = drawn_out[r * samples : (r + 1) * samples]
                outputs.append(tuple(tuple(o) for o in [greedy_out[r], *mine]))
                demonstrated = [int(t) for t in chunk[r][1] if t >= 0]
                if demonstrated and demonstrated[-1] == eos_id:
                    demonstrated = demonstrated[:-1]
                references.append(tuple(demonstrated))
    return CountsData(torch.cat(parts["expert"]), torch.cat(parts["expert_q"]),
                      torch.cat(parts["samples"]), torch.cat(parts["q"]),
                      torch.cat(parts["greedy"]), tuple(outputs), tuple(references))  # fmt: skip


def decode_counts(theta: torch.Tensor, data: CountsData) -> list[int]:
    """Each row's chosen candidate (0: the greedy output, j: sample j): argmax_j θᵀμ_j, the
    mode of p_θ over the candidates (ties: the first, so θ = 0 decodes the greedy output)."""
    with torch.no_grad():
        returns = data.candidates().double() @ theta.double()
    return returns.argmax(dim=1).tolist()


@dataclass
class SampledTasks:
    """Every task's train and evaluation counts over one frozen policy, and how to score a θ
    (the sampled form: no lattice; every task reads every coordinate of θ)."""

    names: list[str]
    train: dict[str, CountsData]
    evaluation: dict[str, CountsData]
    references: dict[str, list[list[str]]]
    task: Any
    tokenizer: Any
    metric: str

    form = "sampled"

    @property
    def size(self) -> int:
        return int(next(iter(self.train.values())).expert.shape[-1])

    def coordinates(self, name: str) -> torch.Tensor:
        return torch.ones(self.size, dtype=torch.bool)

    def joined(self, names: Sequence[str]) -> CountsData:
        return concatenate_counts([self.train[n] for n in names])

    def score(self, theta: torch.Tensor, name: str) -> dict[str, float]:
        """Task ``name``'s metrics of θ's decode (``decode_counts``) on the evaluation split."""
        data = self.evaluation[name]
        chosen = decode_counts(theta, data)
        return self.score_outputs(name, [list(r[j]) for r, j in zip(data.outputs, chosen,
                                                                    strict=True)])  # fmt: skip

    def score_outputs(self, name: str, outputs: Sequence[Sequence[int]]) -> dict[str, float]:
        """Task ``name``'s metrics of token-id ``outputs`` (one per evaluation row, EOS
        stripped): the text metrics and the means of the token scores (descrambling's
        ``token_kendall_tau``: the order on token ids, what the policy can reach)."""
        data = self.evaluation[name]
        outputs = [list(o) for o in outputs]
        if len(outputs) != len(data):
            raise SeqilError(f"task {name!r}: {len(outputs)} outputs for {len(data)} rows")
        predictions = [self.task.decode(o, self.tokenizer) for o in outputs]
        text = self.task.compute_metrics(predictions, self.references[name])
        scores = {k: float(v) for k, v in text.items()}
        tokens = self.task.token_scores(outputs, [list(r) for r in data.references])
        scores.update({k: sum(v) / len(v) for k, v in tokens.items() if v})
        return scores


def split_counts(
    task: Any, tokenizer: Any, model: torch.nn.Module, features: Any, raw: Any, encoded: Any,
    *, samples: int, seed: int,
) -> tuple[dict[str, CountsData], dict[str, list[list[str]]]]:  # fmt: skip
    """Each member's ``CountsData`` and references of one split of a pool (the member's
    rows drawn with ``seed`` + its index, so a task's samples do not depend on the others')."""
    from seqil.mdp.actions import TaskActions
    from seqil.tasks.pooled import ORIGIN_COLUMN

    actions = TaskActions(task, tokenizer, int(model.config.vocab_size))
    origins = list(raw[ORIGIN_COLUMN])
    rows, references = {}, {}
    for index, name in enumerate(task.origins):
        mine = [i for i, o in enumerate(origins) if o == name]
        if not mine:
            raise SeqilError(f"task {name!r} has no rows in this split")
        rows[name] = counts_rows(model, features, actions, encoded.select(mine), samples=samples,
                                 max_length=int(task.max_target_length),
                                 eos_id=int(tokenizer.eos_token_id),
                                 pad_id=int(tokenizer.pad_token_id), seed=seed + index)  # fmt: skip
        references[name] = [list(r) for r in raw.select(mine)["references"]]
    return rows, references


def build_sampled_tasks(
    task: Any, tokenizer: Any, model: torch.nn.Module, features: Any, train: tuple[Any, Any],
    evaluation: tuple[Any, Any], metric: str, *, samples: int, seed: int, eval_seed: int,
) -> SampledTasks:  # fmt: skip
    """Each member's counts of a pool's training and evaluation splits (each ``(raw,
    encoded)``, their samples drawn from ``seed`` and ``eval_seed``) over the frozen
    ``model`` and its pair ``features``, scored by ``metric``."""
    train_rows, _ = split_counts(task, tokenizer, model, features, *train, samples=samples,
                                 seed=seed)  # fmt: skip
    eval_rows, references = split_counts(task, tokenizer, model, features, *evaluation,
                                         samples=samples, seed=eval_seed)  # fmt: skip
    tasks = SampledTasks(list(task.origins), train_rows, eval_rows, references, task, tokenizer,
                         metric)  # fmt: skip
    names = tasks.score(torch.zeros(tasks.size), tasks.names[0])
    if metric not in names:
        raise SeqilError(f"metric must be one of {', '.join(names)}, got {metric!r}")
    return tasks


def decoding_theta(
    method: str, name: str, *, thetas: dict[str, torch.Tensor], current: torch.Tensor | None,
    basis: torch.Tensor | None, codes: dict[str, torch.Tensor],
) -> torch.Tensor:  # fmt: skip
    """[d] the reward a method decodes a task it has seen with: ELIRL's L s^(t), an
    independent fit's own θ^(t), sequential / joint's one θ."""
    if method in ("sequential", "joint"):
        if current is None:
            raise SeqilError(f"{method}: no reward fitted yet")
        return current.float()
    if method == "independent":
        return thetas[name].float()
    if basis is None:
        raise SeqilError("elirl: no basis yet")
    return (basis.double() @ codes[name].double()).float()


def final_thetas(run_dir: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(the run's lifelong record, each task's final θ: the one it is decoded with)."""
    from safetensors.torch import load_file

    from seqil.runs import LIFELONG_FILE

    run = Path(run_dir)
    if not (run / LIFELONG_FILE).is_file():
        raise SeqilError(f"{run} holds no finished lifelong run ({LIFELONG_FILE} missing)")
    record = json.loads((run / LIFELONG_FILE).read_text(encoding="utf-8"))
    saved = json.loads((run / record["state"]).read_text(encoding="utf-8"))
    tensors = load_file(str(run / STATE_DIR / saved["tensors"]))
    codes = {k.partition("/")[2]: v for k, v in tensors.items() if k.startswith("code/")}
    thetas = {k.partition("/")[2]: v for k, v in tensors.items() if k.startswith("theta/")}
    out = {name: decoding_theta(record["method"], name, thetas=thetas,
                                current=tensors.get("current"), basis=tensors.get("L"),
                                codes=codes)
           for name in record["order"]}  # fmt: skip
    return record, out


__all__ = [
    "LIFELONG_FORMAT",
    "METHODS",
    "STATE_DIR",
    "CountsData",
    "LatticeData",
    "LifelongTasks",
    "SampledTasks",
    "action_log_probs",
    "build_sampled_tasks",
    "build_tasks",
    "concatenate",
    "concatenate_counts",
    "counts_rows",
    "decode_counts",
    "decode_tags",
    "decoding_theta",
    "final_thetas",
    "lattice_rows",
    "pair_rows",
    "split_counts",
    "split_rows",
    "task_coordinates",
]
