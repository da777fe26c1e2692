"""Demonstrations of several experts pooled without their origin (the survey seed's
unlabelled experts; Babeş-Vroman et al. 2011; docs/design.md §4.16).

``get_task("pooled", family="pool.yaml")`` reads a family file (``seqil.tasks.family``)
whose members are experts of ONE seqil task — WikiANN and WNUT-17 tagging (two annotation
schemes and two domains), or descrambling of two corpora — and serves them as one task:

- ``load`` concatenates the members' splits, each loaded by its own task with its own
  options and data, and keeps each row's member in an ``origin`` column: the hidden label
  a clustering is judged against. No learner may read it (there is no task prefix and the
  encoding ignores it); ``seqil.algorithms.multitask.em_mixture`` uses it only to score its
  clusters (purity, adjusted Rand index) and ``seqil evaluate`` only to report each origin's
  rows apart;
- one action space: the task of the members' kind, its options those every member shares,
  its lengths the members' largest, and for NER its tags every member's tags (WikiANN's
  ``B-PER`` … beside WNUT-17's ``B-person`` …): a policy may emit any expert's tag, since it
  is not told which expert it imitates;
- masks, oracle, metrics and decoding are that task's own.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from seqil.errors import SeqilError
from seqil.tasks.base import Task, TaskOptions
from seqil.tasks.family import FamilyMember, family_from_option

if TYPE_CHECKING:
    import datasets

POOLED_TASK = "pooled"
"""The registered name of the pooled task."""

ORIGIN_COLUMN = "origin"
"""The column of a pool's splits that names each row's expert (hidden from learners)."""

_LENGTHS = ("max_source_length", "max_target_length")


@dataclass
class PooledOptions(TaskOptions):
    """Options of the ``pooled`` task: the family file of the experts (every member of
    one seqil task). Lengths and the other options are the members' own."""

    family: Any = field(
        default=None,
        metadata={"help": "the family file whose members are the pooled experts (one seqil "
                  "task: their data, options and max_train_examples are used; weights are not)"},
    )  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.family is None:
            raise SeqilError(
                "the pooled task needs the family option: a family file of the experts "
                "(task_options: {family: tasks/multitask/families/pool_ner.yaml})"
            )
        if isinstance(self.family, os.PathLike):
            self.family = os.fspath(self.family)


class PooledTask(Task):
    """The experts of a family as one task whose rows do not say which expert made them."""

    name = POOLED_TASK
    Options = PooledOptions
    options: PooledOptions

    def __init__(self, options: PooledOptions | None = None, **kwargs: Any) -> None:
        super().__init__(options, **kwargs)
        from seqil.tasks import get_task

        self.family = family_from_option(self.options.family)
        kinds = sorted({m.task for m in self.family.members})
        if len(kinds) != 1:
            raise SeqilError(
                f"family {self.family.name!r}: a pool holds experts of one task (one action "
                f"space), got {', '.join(kinds)}"
            )
        self.kind = kinds[0]
        self.experts: list[Task] = [get_task(m.task, **m.options) for m in self.family.members]
        self._labels: list[str] = []
        self.inner: Task = self._make_inner()

    def __repr__(self) -> str:
        return f"PooledTask({self.family.name}: {', '.join(self.family.names)})"

    @property
    def members(self) -> tuple[FamilyMember, ...]:
        return self.family.members

    @property
    def origins(self) -> list[str]:
        """The experts' names, in family order (the values of the ``origin`` column)."""
        return list(self.family.names)

    # The task's tokenizer is the inner task's: set on one, seen by both.
    @property
    def tokenizer(self) -> Any:
        return self.__dict__.get("_tokenizer")

    @tokenizer.setter
    def tokenizer(self, value: Any) -> None:
        self.__dict__["_tokenizer"] = value
        if "inner" in self.__dict__:
            self.inner.tokenizer = value

    def _make_inner(self) -> Task:
        """The members' task with the options they all share, their largest lengths and
        (NER) every tag seen in any member so far."""
        from seqil.tasks import get_task, get_task_class

        known = {f.name for f in dataclasses.fields(get_task_class(self.kind).Options)}
        first, *rest = [dict(m.options) for m in self.members]
        shared = {k: v for k, v in first.items()
                  if k not in _LENGTHS and all(k in o and o[k] == v for o in rest)}  # fmt: skip
        for name in _LENGTHS:
            shared[name] = max(getattr(task, name) for task in self.experts)
        if "label_names" in known:
            shared.pop("entity_types", None)  # the members applied theirs while loading
            shared["label_names"] = list(self._labels) if self._labels else None
        inner = get_task(self.kind, **shared)
        inner.tokenizer = self.tokenizer
        return inner

    @property
    def oracle_name(self) -> str:  # type: ignore[override]
        return self.inner.oracle_name

    @property
    def metric_names(self) -> tuple[str, ...]:  # type: ignore[override]
        return self.inner.metric_names

    @property
    def default_reward(self) -> str:  # type: ignore[override]
        return self.inner.default_reward

    @property
    def max_source_length(self) -> int:
        return self.inner.max_source_length

    @property
    def max_target_length(self) -> int:
        return self.inner.max_target_length

    @property
    def label_names(self) -> list[str]:
        return list(getattr(self.inner, "label_names", []) or [])

    # ------------------------------------------------------------------ data
    def load(self, source: Any = None, split: str = "train", **kwargs: Any) -> datasets.Dataset:
        """Every expert's ``split`` from its own data, in family order, with an ``origin``
        column; ``source`` must be None (the family file names each expert's data)."""
        import datasets

        if source is not None or kwargs:
            raise SeqilError(
                "a pool's data are named in its family file, one entry per expert: give no "
                "--data / --dataset with the pooled task"
            )
        pieces = []
        for member, task in zip(self.members, self.experts, strict=True):
            try:
                raw = task.load(member.source, split=split)
            except SeqilError as error:
                raise SeqilError(f"expert {member.name!r} of pool {self.family.name!r}: "
                                 f"{error}") from None  # fmt: skip
            if split == "train" and member.max_train_examples is not None:
                raw = raw.select(range(min(member.max_train_examples, len(raw))))
            raw = raw.select_columns(["source", "target", "references"])
            pieces.append(raw.add_column(ORIGIN_COLUMN, [member.name] * len(raw)))
        labels = [t for task in self.experts for t in getattr(task, "label_names", []) or []]
        if any(label not in self._labels for label in labels):
            self._labels.extend(t for t in dict.fromkeys(labels) if t not in self._labels)
            self.inner = self._make_inner()
        return datasets.concatenate_datasets(pieces)

    def head(self, dataset: Any, n: int) -> Any:
        """The first ``n`` rows of each expert."""
        seen: dict[str, int] = {}
        keep = []
        for i, name in enumerate(dataset[ORIGIN_COLUMN]):
            if seen.get(name, 0) < n:
                seen[name] = seen.get(name, 0) + 1
                keep.append(i)
        return dataset.select(keep)

    def rows_of(self, dataset: Any, origin: str) -> Any:
        """The rows of expert ``origin`` (raw or encoded: both keep the ``origin`` column)."""
        return dataset.select([i for i, o in enumerate(dataset[ORIGIN_COLUMN]) if o == origin])

    def _load_default(self, split: str) -> datasets.Dataset:  # pragma: no cover — load overrides
        raise NotImplementedError

    def _load_local(
        self, paths: list, split: str, encoding: str
    ) -> datasets.Dataset:  # pragma: no cover
        raise NotImplementedError

    def convert_hub_dataset(self, dataset: Any, name: str | None = None) -> Any:
        raise SeqilError("a pool loads each expert's data through that expert's task")

    # ------------------------------------------------------------------ the inner task's
    def training_texts(self, dataset: Any) -> Iterable[str]:
        return self.inner.training_texts(dataset)

    def build_tokenizer(
        self, dataset: Any, kind: str = "word", vocab_size: int = 8000, min_frequency: int = 1
    ) -> Any:
        tokenizer = self.inner.build_tokenizer(dataset, kind, vocab_size, min_frequency)
        self.tokenizer = tokenizer
        return tokenizer

    def _tokenizer_options(self, kind: str) -> dict[str, Any]:
        return self.inner._tokenizer_options(kind)

    def tokenizer_problem(self, tokenizer: Any) -> str | None:
        return self.inner.tokenizer_problem(tokenizer)

    def encode(self, dataset: Any, tokenizer: Any = None) -> datasets.Dataset:
        return self.inner.encode(dataset, self._tok(tokenizer))

    def action_mask(self, input_ids, prefix, tokenizer=None, vocab_size=None):  # type: ignore[override]
        return self.inner.action_mask(input_ids, prefix, self._tok(tokenizer), vocab_size)

    def action_candidates(self, input_ids, tokenizer=None):  # type: ignore[override]
        return self.inner.action_candidates(input_ids, self._tok(tokenizer))

    def candidate_mask(self, input_ids, prefix, candidates, tokenizer=None):  # type: ignore[override]
        return self.inner.candidate_mask(input_ids, prefix, candidates, self._tok(tokenizer))

    def _step_mask(self, *args: Any) -> Any:  # pragma: no cover — action_mask delegates
        raise NotImplementedError

    def lattice(self, tokenizer: Any = None) -> Any:
        return self.inner.lattice(self._tok(tokenizer))

    def oracle(self, tokenizer: Any = None) -> Any:
        return self.inner.oracle(self._tok(tokenizer))

    def token_scores(self, outputs: Any, references: Any) -> dict[str, list[float]]:
        return self.inner.token_scores(outputs, references)

    def compute_metrics(self, predictions: list[str], references: list[list[str]]):
        return self.inner.compute_metrics(predictions, references)

    def decode(self, ids: Any, tokenizer: Any = None) -> str:
        return self.inner.decode(ids, self._tok(tokenizer))

    def batch_decode(self, ids: Any, tokenizer: Any = None) -> list[str]:
        return self.inner.batch_decode(ids, self._tok(tokenizer))


def origins_of(dataset: Any) -> Sequence[str]:
    """The ``origin`` column of a pooled split, with a clear error where there is none."""
    if ORIGIN_COLUMN not in dataset.column_names:
        raise SeqilError(
            f"the split has no {ORIGIN_COLUMN!r} column: it is not a pooled task's split "
            f"(columns: {', '.join(dataset.column_names)})"
        )
    return dataset[ORIGIN_COLUMN]
