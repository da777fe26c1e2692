"""Tasks of one tag lattice seen through one frozen encoder, and a linear reward's policy on
them: the data side of lifelong IRL (``seqil.algorithms.multitask.elirl``; docs/design.md
§4.17), shared by the learner and ``seqil evaluate``.

Every task of a lifelong family (the members of a pool, ``seqil.tasks.pooled``) is one
``LatticeData`` on the union tag set: the frozen encoder's states of its source words, its
demonstrated tags and the task's own allowed tags. A reward θ (``linear_crf_size`` layout,
``seqil.models.lattice``) is decoded on a task by the mode (Viterbi) of its CRF over that
task's tags: the soft-optimal policy's most likely output.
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

    def coordinates(self, name: str) -> torch.Tensor:
        return task_coordinates(self.own[name], self.state_dim)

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
    "LatticeData",
    "LifelongTasks",
    "build_tasks",
    "concatenate",
    "decode_tags",
    "decoding_theta",
    "final_thetas",
    "lattice_rows",
    "split_rows",
    "task_coordinates",
]
