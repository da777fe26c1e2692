"""A task family: several tasks served by one policy (the survey seed; docs/design.md §4.15).

A family file (YAML) lists the tasks::

    name: wikiann-descramble
    tasks:
      - name: wikiann_per                    # the task's label: [a-z0-9_], unique
        task: ner                            # a seqil task
        data: data/wikiann_en                # its data (paths comma-separated, or a hub name)
        options: {entity_types: [PER]}       # its task options
        weight: 1.0                          # its sampling weight (default 1)
        max_train_examples: 4000             # the first N training examples (optional)
        metric: span_f1                      # its headline metric (default: the task's)

The multitask task (``get_task("multitask", family="family.yaml")``) turns a family into one
MDP for one policy:

- **a task prefix** — every source starts with its task's token ``<task:NAME>``, one id of a
  tokenizer trained on the family's training text with every task's action tokens (NER's
  tags) and every prefix token included; the policy reads its task there;
- **routing** — every row is scored by its own task's action mask (the mask of task i is
  computed on task i's rows only, with the prefix taken off the source, so a bag or a
  word count never sees it) and by its own task's oracle (:class:`RoutedOracle`), in
  roll-ins, in the TF / FR errors and in evaluation;
- **per-task splits** — ``load`` concatenates the members' splits with a ``task`` column,
  ``head`` takes the first N rows of each task, and :meth:`MultiTask.member_task` is one
  task alone, prefix included, for evaluating it (``seqil evaluate`` does so per task).

How batches are drawn from the tasks (one task per batch or mixed, proportional or
temperature-scaled) is the trainer's business: ``seqil.algorithms.data.task_schedule``.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seqil.errors import SeqilError
from seqil.tasks.base import Task, TaskOptions

if TYPE_CHECKING:
    import datasets
    import torch

FAMILY_TASK = "multitask"
"""The registered name of the multitask task."""

TASK_COLUMN = "task"
"""The column of a family's splits that names each row's task."""

_NAME = re.compile(r"^[a-z0-9][a-z0-9_]*$")
_TOP_FIELDS = {"name", "tasks"}
_MEMBER_FIELDS = {"name", "task", "data", "options", "weight", "max_train_examples", "metric"}

#: The headline metric of each task when a family member names none (as in the studies).
DEFAULT_METRICS = {"ner": "span_f1", "descramble": "token_kendall_tau", "summarize": "rougeL"}


def prefix_token(name: str) -> str:
    """The source token that names task ``name``."""
    return f"<task:{name}>"


@dataclass(frozen=True)
class FamilyMember:
    """One task of a family (a ``tasks:`` entry of the family file).

    Attributes:
        name: its label, ``[a-z0-9_]``, unique in the family (its prefix is ``<task:name>``).
        task: the seqil task (``ner``, ``descramble``, ``summarize``).
        data: its data — local path(s), comma-separated, or a hub name; None: the task's
            embedded default.
        options: its task options.
        weight: its sampling weight w_i > 0: task i is drawn with p_i ∝ (w_i n_i)^(1/T).
        max_train_examples: its first N training examples only (None: all).
        metric: its headline metric (the summary's column).
    """

    name: str
    task: str
    data: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    weight: float = 1.0
    max_train_examples: int | None = None
    metric: str = ""

    def __post_init__(self) -> None:
        from seqil.tasks import list_tasks

        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise SeqilError(f"name: expected [a-z0-9_] starting with a letter or digit, got "
                             f"{self.name!r}")  # fmt: skip
        tasks = [t for t in list_tasks() if t not in (FAMILY_TASK, "pooled")]
        if self.task not in tasks:
            raise SeqilError(f"task: expected one of {', '.join(tasks)}, got {self.task!r}")
        if self.data is not None and (not isinstance(self.data, str) or not self.data.strip()):
            raise SeqilError(f"data: expected a path or hub name, got {self.data!r}")
        if not isinstance(self.options, Mapping):
            raise SeqilError(f"options: expected a mapping of task options, got {self.options!r}")
        weight = self.weight
        if (
            isinstance(weight, bool)
            or not isinstance(weight, (int, float))
            or not (math.isfinite(weight) and weight > 0)
        ):
            raise SeqilError(f"weight: expected a number > 0, got {weight!r}")
        limit = self.max_train_examples
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int)
                                  or limit < 1):  # fmt: skip
            raise SeqilError(f"max_train_examples: expected an int >= 1, got {limit!r}")
        if not isinstance(self.metric, str):
            raise SeqilError(f"metric: expected a metric name, got {self.metric!r}")
        object.__setattr__(self, "weight", float(weight))
        object.__setattr__(self, "options", dict(self.options))
        if not self.metric:
            object.__setattr__(self, "metric", DEFAULT_METRICS.get(self.task, ""))

    @property
    def source(self) -> str | list[str] | None:
        """``data`` as ``Task.load`` takes it (a list when comma-separated)."""
        if self.data is None:
            return None
        parts = [p.strip() for p in self.data.split(",") if p.strip()]
        return parts if len(parts) > 1 else parts[0]

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "task": self.task, "data": self.data,
            "options": dict(self.options), "weight": self.weight,
            "max_train_examples": self.max_train_examples, "metric": self.metric,
        }  # fmt: skip


@dataclass(frozen=True)
class TaskFamily:
    """A validated family file: its name and its tasks, in order (task index = position)."""

    name: str
    members: tuple[FamilyMember, ...]
    path: str | None = None

    def __post_init__(self) -> None:
        if not self.members:
            raise SeqilError("tasks: a family needs at least one task")
        names = [m.name for m in self.members]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise SeqilError(f"tasks: the name(s) {repeated} appear more than once")

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.members]

    def member(self, name: str) -> FamilyMember:
        for member in self.members:
            if member.name == name:
                return member
        raise SeqilError(f"family {self.name!r} has no task {name!r}; it has {self.names}")

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "tasks": [m.as_dict() for m in self.members]}


def parse_family(spec: Mapping[str, Any], where: str = "<family>") -> TaskFamily:
    """A :class:`TaskFamily` from the parsed YAML; every mistake is a SeqilError naming the
    file and the field (``family.yaml: tasks[2].weight: …``)."""
    if not isinstance(spec, Mapping):
        raise SeqilError(f"{where}: expected a mapping with 'name' and 'tasks'")
    unknown = sorted(set(spec) - _TOP_FIELDS)
    if unknown:
        raise SeqilError(f"{where}: unknown field(s) {unknown}; expected {sorted(_TOP_FIELDS)}")
    name = spec.get("name", Path(where).stem if where != "<family>" else "family")
    if not isinstance(name, str) or not name:
        raise SeqilError(f"{where}: name: expected a string, got {name!r}")
    tasks = spec.get("tasks")
    if not isinstance(tasks, list) or not tasks:
        raise SeqilError(f"{where}: tasks: expected a list of tasks, got {tasks!r}")
    members = []
    for i, entry in enumerate(tasks):
        at = f"{where}: tasks[{i}]"
        if not isinstance(entry, Mapping):
            raise SeqilError(f"{at}: expected a mapping (name, task, data, options, weight)")
        unknown = sorted(set(entry) - _MEMBER_FIELDS)
        if unknown:
            raise SeqilError(f"{at}: unknown field(s) {unknown}; expected {sorted(_MEMBER_FIELDS)}")
        for required in ("name", "task"):
            if required not in entry:
                raise SeqilError(f"{at}: missing field {required!r}")
        try:
            member = FamilyMember(**dict(entry))
        except SeqilError as error:
            raise SeqilError(f"{at}.{error}") from None
        except TypeError as error:
            raise SeqilError(f"{at}: {error}") from None
        from seqil.tasks import get_task

        try:
            get_task(member.task, **member.options)  # unknown or invalid options fail here
        except SeqilError as error:
            raise SeqilError(f"{at}.options: {error}") from None
        members.append(member)
    try:
        return TaskFamily(name=name, members=tuple(members), path=None)
    except SeqilError as error:
        raise SeqilError(f"{where}: {error}") from None


def load_family(path: str | os.PathLike[str]) -> TaskFamily:
    """Read and validate a family file."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise SeqilError(f"{path}: no such family file")
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        raise SeqilError(f"{path}: not valid YAML ({error})") from None
    family = parse_family(spec, str(path))
    return TaskFamily(name=family.name, members=family.members, path=str(path))


def family_from_option(value: Any) -> TaskFamily:
    """The ``family`` task option: a family file's path, or the family itself as a mapping
    (as a run folder's config saves it)."""
    if isinstance(value, TaskFamily):
        return value
    if isinstance(value, (str, os.PathLike)):
        return load_family(value)
    if isinstance(value, Mapping):
        return parse_family(value)
    raise SeqilError(
        "the multitask task needs the family option: a family file (family: path.yaml)"
    )


# ---------------------------------------------------------------------------- one task


class PrefixedTask(Task):
    """One task of a family as the family's policy sees it: its sources start with the
    task's prefix token. Masks, candidates and the oracle are the task's own, computed on
    the source without the prefix; metrics and decoding are the task's own."""

    def __init__(self, inner: Task, token: str) -> None:  # noqa: D107 — no options of its own
        self.inner = inner
        self.token = token
        self.options = inner.options
        self.tokenizer = None
        self._mask_cache = {}
        self.name = inner.name  # type: ignore[misc]
        self.metric_names = inner.metric_names  # type: ignore[misc]
        self.default_reward = inner.default_reward  # type: ignore[misc]

    def __repr__(self) -> str:
        return f"PrefixedTask({self.token}, {self.inner!r})"

    @property
    def oracle_name(self) -> str:  # type: ignore[override]
        return self.inner.oracle_name

    @property
    def max_source_length(self) -> int:
        return self.inner.max_source_length + 1

    @property
    def max_target_length(self) -> int:
        return self.inner.max_target_length

    @property
    def label_names(self) -> list[str]:
        return list(getattr(self.inner, "label_names", []) or [])

    def prefix_id(self, tokenizer: Any = None) -> int:
        tokenizer = self._tok(tokenizer)
        token_id = tokenizer.convert_tokens_to_ids(self.token)
        if token_id is None or token_id == tokenizer.unk_token_id:
            raise SeqilError(f"the tokenizer has no task token {self.token!r}")
        return int(token_id)

    def _strip(self, input_ids: Any, tokenizer: Any) -> torch.Tensor:
        import torch

        input_ids = torch.as_tensor(input_ids)
        if input_ids.dim() != 2:
            raise SeqilError(f"input_ids must be [B, S], got shape {tuple(input_ids.shape)}")
        if input_ids.shape[0] and input_ids.shape[1]:
            wrong = (input_ids[:, 0] != self.prefix_id(tokenizer)).nonzero().flatten()
            if wrong.numel():
                raise SeqilError(
                    f"row {int(wrong[0])}'s source does not start with {self.token}: the "
                    f"{self.token[6:-1]!r} task's mask would be applied to another task's row"
                )
        return input_ids[:, 1:]

    # -- data: the task's own
    def load(self, source: Any = None, split: str = "train", **kwargs: Any) -> datasets.Dataset:
        return self.inner.load(source, split, **kwargs)

    def _load_default(self, split: str) -> datasets.Dataset:  # pragma: no cover — load delegates
        raise NotImplementedError

    def _load_local(
        self, paths: list, split: str, encoding: str
    ) -> datasets.Dataset:  # pragma: no cover
        raise NotImplementedError

    def convert_hub_dataset(self, dataset: Any, name: str | None = None) -> Any:
        return self.inner.convert_hub_dataset(dataset, name)

    def training_texts(self, dataset: Any) -> Iterable[str]:
        return self.inner.training_texts(dataset)

    def build_tokenizer(self, *args: Any, **kwargs: Any) -> Any:
        raise SeqilError("a family's tokenizer is built by the family (MultiTask.build_tokenizer)")

    def encode(self, dataset: Any, tokenizer: Any = None) -> datasets.Dataset:
        """The task's encoding with the prefix id put before every source."""
        tokenizer = self._tok(tokenizer)
        first = self.prefix_id(tokenizer)
        encoded = self.inner.encode(dataset, tokenizer)

        def prepend(batch: dict[str, list]) -> dict[str, list]:
            return {
                "input_ids": [[first, *ids] for ids in batch["input_ids"]],
                "attention_mask": [[1, *mask] for mask in batch["attention_mask"]],
            }

        return encoded.map(prepend, batched=True)

    # -- actions and expert: the task's own, on the source without its prefix
    def action_mask(self, input_ids, prefix, tokenizer=None, vocab_size=None):  # type: ignore[override]
        tokenizer = self._tok(tokenizer)
        return self.inner.action_mask(self._strip(input_ids, tokenizer), prefix, tokenizer,
                                      vocab_size)  # fmt: skip

    def action_candidates(self, input_ids, tokenizer=None):  # type: ignore[override]
        tokenizer = self._tok(tokenizer)
        return self.inner.action_candidates(self._strip(input_ids, tokenizer), tokenizer)

    def candidate_mask(self, input_ids, prefix, candidates, tokenizer=None):  # type: ignore[override]
        tokenizer = self._tok(tokenizer)
        return self.inner.candidate_mask(self._strip(input_ids, tokenizer), prefix, candidates,
                                         tokenizer)  # fmt: skip

    def _step_mask(self, *args: Any) -> Any:  # pragma: no cover — action_mask delegates
        raise NotImplementedError

    def oracle(self, tokenizer: Any = None) -> Any:
        return self.inner.oracle(self._tok(tokenizer))

    def tokenizer_problem(self, tokenizer: Any) -> str | None:
        problem = self.inner.tokenizer_problem(tokenizer)
        if problem:
            return problem
        token_id = tokenizer.convert_tokens_to_ids(self.token)
        if token_id is None or token_id == tokenizer.unk_token_id:
            return f"has no task token {self.token!r}"
        return None

    def token_scores(self, outputs: Any, references: Any) -> dict[str, list[float]]:
        return self.inner.token_scores(outputs, references)

    def compute_metrics(self, predictions: list[str], references: list[list[str]]):
        return self.inner.compute_metrics(predictions, references)

    def decode(self, ids: Any, tokenizer: Any = None) -> str:
        return self.inner.decode(ids, self._tok(tokenizer))


# ---------------------------------------------------------------------------- the family


@dataclass
class MultiTaskOptions(TaskOptions):
    """Options of the ``multitask`` task. The lengths are the members' own (each task
    keeps its options); the family's are derived from them."""

    family: Any = field(
        default=None,
        metadata={"help": "the family file (YAML: a list of tasks with data, options and "
                  "weights; seqil.tasks.family), or the family as a mapping"},
    )  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.family is None:
            raise SeqilError(
                "the multitask task needs the family option: a family file "
                "(task_options: {family: tasks/multitask/configs/family.yaml})"
            )
        if isinstance(self.family, os.PathLike):
            self.family = os.fspath(self.family)


class MultiTask(Task):
    """Every task of a family in one MDP: see the module docstring."""

    name = FAMILY_TASK
    oracle_name = "routed"  # type: ignore[assignment]
    metric_names = ()
    Options = MultiTaskOptions
    options: MultiTaskOptions

    def __init__(self, options: MultiTaskOptions | None = None, **kwargs: Any) -> None:
        super().__init__(options, **kwargs)
        from seqil.tasks import get_task

        self.family = family_from_option(self.options.family)
        self.tasks: list[PrefixedTask] = [
            PrefixedTask(get_task(m.task, **m.options), prefix_token(m.name))
            for m in self.family.members
        ]

    def __repr__(self) -> str:
        return f"MultiTask({self.family.name}: {', '.join(self.family.names)})"

    @property
    def members(self) -> tuple[FamilyMember, ...]:
        return self.family.members

    @property
    def max_source_length(self) -> int:
        return max(t.max_source_length for t in self.tasks)

    @property
    def max_target_length(self) -> int:
        return max(t.max_target_length for t in self.tasks)

    @property
    def label_names(self) -> list[str]:
        """Every token the family's policy must have as one id: the task prefixes, then
        every task's tags (what a pretrained tokenizer gains, ``setup._ensure_task_tokens``)."""
        out = [t.token for t in self.tasks]
        for task in self.tasks:
            out.extend(t for t in task.label_names if t not in out)
        return out

    def member_task(self, name: str) -> PrefixedTask:
        """Task ``name`` alone, prefix included (its tokenizer set to the family's)."""
        task = self.tasks[self.family.names.index(self.family.member(name).name)]
        task.tokenizer = self.tokenizer
        task.inner.tokenizer = self.tokenizer
        return task

    # ------------------------------------------------------------------ data
    def load(self, source: Any = None, split: str = "train", **kwargs: Any) -> datasets.Dataset:
        """Every member's ``split`` from its own data, in family order, with a ``task``
        column; ``source`` must be None (the family file names each task's data)."""
        import datasets

        if source is not None or kwargs:
            raise SeqilError(
                "a family's data are named in its family file, one entry per task: give no "
                "--data / --dataset with the multitask task"
            )
        pieces = []
        for member, task in zip(self.members, self.tasks, strict=True):
            try:
                raw = task.load(member.source, split=split)
            except SeqilError as error:
                raise SeqilError(f"task {member.name!r} of family {self.family.name!r}: "
                                 f"{error}") from None  # fmt: skip
            if split == "train" and member.max_train_examples is not None:
                raw = raw.select(range(min(member.max_train_examples, len(raw))))
            raw = raw.select_columns(["source", "target", "references"])
            pieces.append(raw.add_column(TASK_COLUMN, [member.name] * len(raw)))
        return datasets.concatenate_datasets(pieces)

    def head(self, dataset: Any, n: int) -> Any:
        """The first ``n`` rows of each task."""
        names = dataset[TASK_COLUMN]
        seen: dict[str, int] = {}
        keep = []
        for i, name in enumerate(names):
            if seen.get(name, 0) < n:
                seen[name] = seen.get(name, 0) + 1
                keep.append(i)
        return dataset.select(keep)

    def rows_of(self, dataset: Any, name: str) -> Any:
        """The rows of task ``name`` (raw or encoded: both keep the ``task`` column)."""
        names = dataset[TASK_COLUMN]
        return dataset.select([i for i, n in enumerate(names) if n == name])

    def _load_default(self, split: str) -> datasets.Dataset:  # pragma: no cover — load overrides
        raise NotImplementedError

    def _load_local(
        self, paths: list, split: str, encoding: str
    ) -> datasets.Dataset:  # pragma: no cover
        raise NotImplementedError

    def convert_hub_dataset(self, dataset: Any, name: str | None = None) -> Any:
        raise SeqilError("a family loads each task's data through that task")

    # ------------------------------------------------------------------ tokenizer
    def build_tokenizer(
        self, dataset: Any, kind: str = "word", vocab_size: int = 8000, min_frequency: int = 1
    ) -> Any:
        """One tokenizer over every task's training text (each through its own task's
        ``training_texts``; a text several tasks share counted once), with every task's
        tags and every prefix token as single ids."""
        from seqil.models.tokenizer import train_tokenizer

        texts: list[str] = []
        shared: set[str] = set()
        options: dict[str, Any] | None = None
        for member, task in zip(self.members, self.tasks, strict=True):
            if task.inner.name == "ner" and kind != "word":
                raise SeqilError(
                    f"task {member.name!r} is ner, which needs a word-level tokenizer "
                    "(tokenizer_kind: word)"
                )
            # A text two tasks share (the same sentences tagged for two entity types) is
            # counted once, so min_frequency means what it means for one task.
            own_texts = list(task.training_texts(self.rows_of(dataset, member.name)))
            texts.extend(text for text in own_texts if text not in shared)
            shared.update(own_texts)
            own = task.inner._tokenizer_options(kind)
            if options is not None and own != options:
                raise SeqilError(
                    f"the family's tasks want different tokenizers ({options} and {own} for "
                    f"{member.name!r}): one policy needs one tokenizer"
                )
            options = own
        tokenizer = train_tokenizer(
            texts, kind=kind, vocab_size=vocab_size, min_frequency=min_frequency,
            extra_tokens=self.label_names, **(options or {}),
        )  # fmt: skip
        self._set_tokenizer(tokenizer)
        return tokenizer

    def _set_tokenizer(self, tokenizer: Any) -> None:
        self.tokenizer = tokenizer
        for task in self.tasks:
            task.tokenizer = tokenizer
            task.inner.tokenizer = tokenizer

    def tokenizer_problem(self, tokenizer: Any) -> str | None:
        for member, task in zip(self.members, self.tasks, strict=True):
            problem = task.tokenizer_problem(tokenizer)
            if problem:
                return f"{problem} (task {member.name!r})"
        return None

    def encode(self, dataset: Any, tokenizer: Any = None) -> datasets.Dataset:
        """Each task's rows encoded by that task (prefix first), back in ``dataset``'s order."""
        import datasets

        tokenizer = self._tok(tokenizer)
        self._set_tokenizer(tokenizer)
        names = dataset[TASK_COLUMN]
        unknown = sorted(set(names) - set(self.family.names))
        if unknown:
            raise SeqilError(f"rows of task(s) {unknown}, which family {self.family.name!r} "
                             f"does not have ({self.family.names})")  # fmt: skip
        pieces, order = [], []
        for name, task in zip(self.family.names, self.tasks, strict=True):
            rows = [i for i, n in enumerate(names) if n == name]
            if rows:
                pieces.append(task.encode(dataset.select(rows), tokenizer))
                order.extend(rows)
        encoded = datasets.concatenate_datasets(pieces)
        position = {row: i for i, row in enumerate(order)}
        return encoded.select([position[i] for i in range(len(order))])

    # ------------------------------------------------------------------ routing
    def prefix_ids(self, tokenizer: Any = None) -> list[int]:
        tokenizer = self._tok(tokenizer)
        return [task.prefix_id(tokenizer) for task in self.tasks]

    def route(self, input_ids: Any, tokenizer: Any = None) -> torch.Tensor:
        """LongTensor[B]: each row's task index, read from its first source token."""
        import torch

        input_ids = torch.as_tensor(input_ids)
        if input_ids.dim() != 2:
            raise SeqilError(f"input_ids must be [B, S], got shape {tuple(input_ids.shape)}")
        if input_ids.shape[0] == 0:
            return torch.zeros(0, dtype=torch.long, device=input_ids.device)
        tokenizer = self._tok(tokenizer)
        # Built once per tokenizer and device: the mask asks at every decoding step.
        ids = self._cached_row(
            "family-prefix-ids", tokenizer, 0, input_ids.device,
            lambda: torch.tensor(self.prefix_ids(tokenizer), dtype=torch.long),
        )  # fmt: skip
        hits = input_ids[:, :1] == ids[None, :]
        missing = (~hits.any(dim=1)).nonzero().flatten()
        if missing.numel():
            row = int(missing[0])
            raise SeqilError(
                f"row {row}'s source starts with token id {int(input_ids[row, 0])}, no task "
                f"prefix of family {self.family.name!r}: encode the data with this family"
            )
        return hits.long().argmax(dim=1)

    def row_tasks(self, input_ids: Sequence[Sequence[int]], tokenizer: Any = None) -> list[int]:
        """Each encoded row's task index (rows as lists, e.g. a dataset's ``input_ids``)."""
        index = {token: i for i, token in enumerate(self.prefix_ids(tokenizer))}
        out = []
        for row, ids in enumerate(input_ids):
            if not len(ids) or int(ids[0]) not in index:
                raise SeqilError(f"row {row} has no task prefix of family {self.family.name!r}")
            out.append(index[int(ids[0])])
        return out

    def _parts(self, input_ids: torch.Tensor, tokenizer: Any):
        index = self.route(input_ids, tokenizer)
        for i, task in enumerate(self.tasks):
            rows = (index == i).nonzero().flatten()
            if rows.numel():
                yield task, rows

    def action_mask(self, input_ids, prefix, tokenizer=None, vocab_size=None):  # type: ignore[override]
        """Each row's mask from its own task (``PrefixedTask.action_mask`` on its rows)."""
        import torch

        tokenizer = self._tok(tokenizer)
        input_ids = torch.as_tensor(input_ids).long()
        prefix = torch.as_tensor(prefix, device=input_ids.device).long()
        vocab = int(vocab_size) if vocab_size is not None else len(tokenizer)
        allowed = torch.zeros(input_ids.shape[0], vocab, dtype=torch.bool,
                              device=input_ids.device)  # fmt: skip
        for task, rows in self._parts(input_ids, tokenizer):
            # Routed already: the task's own mask on its rows, prefix stripped (the view's
            # per-call check that every row is its own would repeat the routing each step).
            allowed[rows] = task.inner.action_mask(input_ids[rows, 1:], prefix[rows], tokenizer,
                                                   vocab)  # fmt: skip
        return allowed

    def action_candidates(self, input_ids, tokenizer=None):  # type: ignore[override]
        """Every row's own task's candidates, padded with the pad id to the widest; None
        when some task present has no candidate form."""
        import torch

        tokenizer = self._tok(tokenizer)
        input_ids = torch.as_tensor(input_ids).long()
        parts = []
        for task, rows in self._parts(input_ids, tokenizer):
            candidates = task.inner.action_candidates(input_ids[rows, 1:], tokenizer)
            if candidates is None:
                return None
            parts.append((rows, candidates))
        width = max((c.shape[1] for _, c in parts), default=1)
        out = torch.full((input_ids.shape[0], width), int(tokenizer.pad_token_id),
                         dtype=torch.long, device=input_ids.device)  # fmt: skip
        for rows, candidates in parts:
            out[rows, : candidates.shape[1]] = candidates
        return out

    def candidate_mask(self, input_ids, prefix, candidates, tokenizer=None):  # type: ignore[override]
        import torch

        tokenizer = self._tok(tokenizer)
        input_ids = torch.as_tensor(input_ids).long()
        prefix = torch.as_tensor(prefix, device=input_ids.device).long()
        candidates = torch.as_tensor(candidates, device=input_ids.device).long()
        out = torch.zeros(candidates.shape, dtype=torch.bool, device=input_ids.device)
        for task, rows in self._parts(input_ids, tokenizer):
            # Padding columns (the pad id) are never allowed by any task.
            out[rows] = task.inner.candidate_mask(input_ids[rows, 1:], prefix[rows],
                                                  candidates[rows], tokenizer)  # fmt: skip
        return out

    def _step_mask(self, *args: Any) -> Any:  # pragma: no cover — action_mask overrides
        raise NotImplementedError

    def oracle(self, tokenizer: Any = None) -> Any:
        """A :class:`RoutedOracle` over the tasks' own oracles."""
        from seqil.oracles.routed import RoutedOracle

        tokenizer = self._tok(tokenizer)
        return RoutedOracle(
            [task.oracle(tokenizer) for task in self.tasks],
            lambda sources: self.route(sources, tokenizer),
            self.family.names,
        )

    def compute_metrics(self, predictions: list[str], references: list[list[str]]):
        raise SeqilError(
            "a family's metrics are per task: score each task's rows with "
            "MultiTask.member_task(name).compute_metrics (seqil evaluate does)"
        )


def task_probabilities(
    counts: Sequence[int], weights: Sequence[float], temperature: float = 1.0
) -> list[float]:
    """p_i ∝ (w_i n_i)^(1/T): proportional sampling at T = 1, towards uniform as T grows
    (the temperature sampling of multilingual NMT, Arivazhagan et al. 2019, eq. 1). A task
    with no rows gets 0."""
    if len(counts) != len(weights):
        raise SeqilError(f"{len(counts)} task counts but {len(weights)} weights")
    if not temperature > 0:
        raise SeqilError(f"the sampling temperature must be > 0, got {temperature}")
    mass = [
        (w * n) ** (1.0 / temperature) if n > 0 else 0.0
        for n, w in zip(counts, weights, strict=True)
    ]
    total = sum(mass)
    if total <= 0:
        raise SeqilError("no task has any rows to sample")
    return [m / total for m in mass]
