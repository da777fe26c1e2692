"""The task interface: data, tokenizer, encoding, the allowed-action mask, oracle and metrics.

A task turns one NLP problem into the token-level MDP of docs/design.md §2, §6.1. It knows

- where its data come from (:meth:`Task.load`: the embedded default, local files, or a hub
  data set converted to the common layout: columns ``source``, ``target``, ``references``);
- how to make a tokenizer from its training text (:meth:`Task.build_tokenizer`) and encode
  examples (:meth:`Task.encode`: ``input_ids``, ``attention_mask``, ``labels`` ending in EOS);
- which actions are allowed after a prefix (:meth:`Task.action_mask`, vectorised over the
  batch — it runs at every decoding step, so there is no Python loop over examples);
- its expert (:meth:`Task.oracle`) and its metrics (:meth:`Task.compute_metrics`).

Heavy libraries (torch, datasets, transformers) are imported inside the methods that use
them, so ``import seqil.tasks`` and ``list_tasks()`` stay cheap.
"""

from __future__ import annotations

import abc
import dataclasses
import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from seqil.errors import SeqilError
from seqil.paths import Source, as_local_paths
from seqil.tasks.io import normalize_split

if TYPE_CHECKING:
    import datasets
    import torch
    from transformers import PreTrainedTokenizerBase, PreTrainedTokenizerFast

    from seqil.models.lattice import TagLattice


PARQUET_REVISION = "refs/convert/parquet"
"""The hub branch with the automatic Parquet export of a data set (used for script data sets)."""


@dataclass
class TaskOptions:
    """Options every task has. Task-specific option classes extend this one."""

    max_source_length: int = field(
        default=128,
        metadata={"help": "most source tokens after encoding, EOS included (longer is cut)"},
    )
    max_target_length: int = field(
        default=128,
        metadata={
            "help": "most target tokens after encoding, EOS included; the action mask allows "
            "only EOS once a prefix has max_target_length - 1 tokens"
        },
    )
    seed: int = field(
        default=0,
        metadata={"help": "seed of every random choice the task makes in its data"},
    )

    def __post_init__(self) -> None:
        self._check_types()
        for name in ("max_source_length", "max_target_length"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 2:
                raise SeqilError(f"{name} must be an int >= 2 (one token and EOS), got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SeqilError(f"seed must be an int, got {self.seed!r}")

    def _check_types(self) -> None:
        """Every option against its annotation, so the Python API refuses
        ``bag_constrained="yes please"`` as YAML and the command line do."""
        import typing

        hints = typing.get_type_hints(type(self))
        for item in dataclasses.fields(self):
            value = getattr(self, item.name)
            if not _fits(value, hints.get(item.name, Any)):
                raise SeqilError(
                    f"task option {item.name}: expected {_describe(hints[item.name])}, "
                    f"got {value!r}"
                )


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` has the type ``hint`` (the annotation kinds task options use)."""
    import types
    import typing
    from collections.abc import Sequence as SequenceABC

    origin = typing.get_origin(hint)
    if hint is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, arg) for arg in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (tuple, list, SequenceABC):
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            return False
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        if origin is tuple and args and Ellipsis not in typing.get_args(hint):
            if len(args) != len(value):
                return False
            return all(_fits(v, a) for v, a in zip(value, args, strict=True))
        return all(_fits(v, args[0]) for v in value) if args else True
    return True  # an annotation kind no option uses: not checked


def _describe(hint: Any) -> str:
    import types
    import typing

    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(arg) for arg in typing.get_args(hint))
    if hint is type(None):
        return "None"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, str(hint).replace("collections.abc.", "")
    )


def option_help(options_class: type[TaskOptions]) -> dict[str, str]:
    """Option name -> help text, for CLIs and documentation."""
    return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(options_class)}


def make_dataset(
    columns: dict[str, list[Any]], list_columns: Sequence[str] = ()
) -> datasets.Dataset:
    """An in-memory ``datasets.Dataset`` with explicit string features.

    Explicit features keep an empty split well-typed (no inference from zero rows) and make
    every loader return the same schema: ``source`` / ``target`` strings and ``references`` a
    list of strings, plus any extra ``list_columns`` of strings (NER ``words`` / ``tags``).
    """
    import datasets

    features = {}
    for name in columns:
        if name == "references" or name in list_columns:
            features[name] = datasets.List(datasets.Value("string"))
        else:
            features[name] = datasets.Value("string")
    return datasets.Dataset.from_dict(columns, features=datasets.Features(features))


class Task(abc.ABC):
    """One NLP task as a token-level MDP. Build it with :func:`seqil.tasks.get_task`.

    Subclasses set ``name``, ``oracle_name``, ``metric_names``, ``default_reward``,
    ``Options`` and ``split_suffixes`` and implement the loaders and :meth:`_step_mask`.
    """

    name: ClassVar[str]
    oracle_name: ClassVar[str]
    metric_names: ClassVar[tuple[str, ...]]
    default_reward: ClassVar[str] = "neg_oracle_loss"
    """The RL reward spec (``seqil.algorithms.rl.rewards``) aligned with the task's headline
    metric: what the RL learners and the fine-tuning recipe use unless told otherwise."""
    Options: ClassVar[type[TaskOptions]] = TaskOptions
    aligned_target: ClassVar[bool] = False
    """Whether output token t belongs to source token t (a tag per word): the tasks where
    the aligned-input policy (``decoder_alignment auto``) applies."""
    split_suffixes: ClassVar[tuple[str, ...]] = ()
    """File extensions of the split files in a data directory (``train.conll`` …)."""

    def __init__(self, options: TaskOptions | None = None, **kwargs: Any) -> None:
        if options is not None and kwargs:
            raise SeqilError("give an options object or keyword options, not both")
        if options is None:
            options = self.make_options(**kwargs)
        elif not isinstance(options, self.Options):
            raise SeqilError(
                f"options for task {self.name!r} must be {self.Options.__name__}, "
                f"got {type(options).__name__}"
            )
        self.options = options
        self.tokenizer: PreTrainedTokenizerBase | None = None
        """The tokenizer of the last :meth:`build_tokenizer` (or set by hand): the default
        of every method that takes an optional tokenizer."""
        self._mask_cache: dict[tuple, tuple[Any, torch.Tensor]] = {}

    @classmethod
    def make_options(cls, **kwargs: Any) -> TaskOptions:
        """The task's options object; an unknown option name raises SeqilError."""
        known = {f.name for f in dataclasses.fields(cls.Options)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise SeqilError(
                f"unknown option(s) {', '.join(map(repr, unknown))} for task {cls.name!r}; "
                f"expected one of: {', '.join(sorted(known))}"
            )
        return cls.Options(**kwargs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.options!r})"

    @property
    def max_source_length(self) -> int:
        return self.options.max_source_length

    @property
    def max_target_length(self) -> int:
        return self.options.max_target_length

    # ------------------------------------------------------------------ data
    def load(
        self, source: Source | None = None, split: str = "train", **kwargs: Any
    ) -> datasets.Dataset:
        """One split as a ``datasets.Dataset`` with ``source``, ``target``, ``references``.

        Args:
            source: None for the embedded default data; a local file, a directory of split
                files (``train.*``, ``dev.*`` / ``validation.*``, ``test.*``) or a list of
                files; otherwise a Hugging Face hub name (loaded with
                ``datasets.load_dataset`` and converted to the common layout; a script data
                set, which datasets >= 4 refuses, is loaded from its Parquet export).
            split: ``train``, ``validation`` (alias ``dev``, ``valid``, ``val``) or ``test``.
            kwargs: for local files only ``encoding`` (default ``utf-8``); for hub names,
                passed on to ``datasets.load_dataset`` (``name=`` a config, ``revision=``,
                ``cache_dir=`` …).
        """
        split = normalize_split(split)
        if source is None:
            if kwargs:
                raise SeqilError(
                    f"load options {sorted(kwargs)} apply to files or hub data, not to the "
                    "embedded default data"
                )
            return self._load_default(split)
        paths = as_local_paths(source)
        if paths is not None:
            encoding = kwargs.pop("encoding", "utf-8")
            if kwargs:
                raise SeqilError(
                    f"unknown load option(s) {sorted(kwargs)} for local files; only "
                    "'encoding' applies"
                )
            return self._load_local(paths, split, encoding)
        return self._load_hub(os.fspath(source), split, **kwargs)

    def head(self, dataset: datasets.Dataset, n: int) -> datasets.Dataset:
        """The first ``n`` rows (a task family takes the first ``n`` of each task)."""
        return dataset.select(range(min(int(n), len(dataset))))

    @abc.abstractmethod
    def _load_default(self, split: str) -> datasets.Dataset:
        """The embedded default data's ``split``."""

    @abc.abstractmethod
    def _load_local(self, paths: list, split: str, encoding: str) -> datasets.Dataset:
        """``split`` of local files or a directory (``paths`` all exist)."""

    @abc.abstractmethod
    def convert_hub_dataset(self, dataset: datasets.Dataset, name: str | None = None):
        """A hub data set's split (its own columns) converted to the common layout."""

    def hub_spec(self, name: str) -> tuple[str, str | None]:
        """``(path, config)`` for ``datasets.load_dataset`` of hub data set ``name``."""
        return name, None

    def _load_hub_split(self, name: str, split: str | None, **kwargs: Any) -> Any:
        """``datasets.load_dataset`` of one split (or, with ``split=None``, the whole
        ``DatasetDict``); every failure becomes a SeqilError naming the data set."""
        import datasets

        path, config = self.hub_spec(name)
        config = kwargs.pop("name", config)
        try:
            try:
                return datasets.load_dataset(path, config, split=split, **kwargs)
            except RuntimeError as error:
                # datasets >= 4 no longer runs loading scripts, and wnut_17, conll2003 and
                # allenai/scitldr are script data sets; the hub keeps a Parquet export of each
                # on the refs/convert/parquet branch, which loads without the script.
                if "scripts are no longer supported" not in str(error) or "revision" in kwargs:
                    raise
                return datasets.load_dataset(
                    path, config, split=split, revision=PARQUET_REVISION, **kwargs
                )
        except Exception as error:  # noqa: BLE001 — hub / network / format errors all land here
            where = f"{path!r}" + (f" (config {config!r})" if config else "")
            what = f"split {split!r} of " if split else ""
            raise SeqilError(
                f"could not load {what}hub data set {where}: {type(error).__name__}: {error} "
                "(no local file or directory has that name either)"
            ) from error

    def _load_hub(self, name: str, split: str, **kwargs: Any) -> datasets.Dataset:
        return self.convert_hub_dataset(self._load_hub_split(name, split, **kwargs), name)

    # ------------------------------------------------------------------ tokenizer
    def training_texts(self, dataset: datasets.Dataset) -> Iterable[str]:
        """The text a tokenizer is trained on: every source and every target."""
        self._require_columns(dataset, ("source", "target"))
        yield from dataset["source"]
        yield from dataset["target"]

    def _tokenizer_options(self, kind: str) -> dict[str, Any]:
        """Extra keyword arguments of :func:`seqil.models.tokenizer.train_tokenizer`."""
        return {}

    def build_tokenizer(
        self,
        dataset: datasets.Dataset,
        kind: str = "word",
        vocab_size: int = 8000,
        min_frequency: int = 1,
    ) -> PreTrainedTokenizerFast:
        """A tokenizer trained on ``dataset`` (the training split): ``<pad>`` = 0,
        ``</s>`` = 1, ``<unk>`` = 2, EOS appended to every encoding. It becomes
        ``self.tokenizer``. Save it with ``save_pretrained``."""
        from seqil.models.tokenizer import train_tokenizer

        tokenizer = train_tokenizer(
            self.training_texts(dataset),
            kind=kind,
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            **self._tokenizer_options(kind),
        )
        self.tokenizer = tokenizer
        return tokenizer

    def _tok(self, tokenizer: PreTrainedTokenizerBase | None) -> PreTrainedTokenizerBase:
        tokenizer = tokenizer if tokenizer is not None else self.tokenizer
        if tokenizer is None:
            raise SeqilError(
                f"task {self.name!r} has no tokenizer: call build_tokenizer(train) or pass one"
            )
        if tokenizer.pad_token_id is None or tokenizer.eos_token_id is None:
            raise SeqilError("the tokenizer needs a pad token and an EOS token")
        return tokenizer

    # ------------------------------------------------------------------ encoding
    def encode(
        self, dataset: datasets.Dataset, tokenizer: PreTrainedTokenizerBase | None = None
    ) -> datasets.Dataset:
        """``dataset`` with ``input_ids``, ``attention_mask`` and ``labels`` added.

        Sources are cut to ``max_source_length`` and labels to ``max_target_length`` tokens,
        EOS included (truncation keeps the final EOS). Batched ``map``.
        """
        tokenizer = self._tok(tokenizer)
        self._require_columns(dataset, ("source", "target"))
        self._cut_rows = 0

        def encode_batch(batch: dict[str, list]) -> dict[str, list]:
            return self._encode_batch(batch, tokenizer)

        encoded = dataset.map(encode_batch, batched=True)
        if self._cut_rows:
            # One line per split, not one per example: a cut is silent data loss otherwise.
            warnings.warn(
                f"task {self.name!r}: {self._cut_rows} of {len(dataset)} examples were longer "
                f"than max_source_length {self.max_source_length} / max_target_length "
                f"{self.max_target_length} tokens and were cut (both are task options)",
                stacklevel=2,
            )
        return encoded

    def _note_cut(self, rows: int) -> None:
        """``rows`` examples of the batch being encoded were cut to the length limits."""
        self._cut_rows = getattr(self, "_cut_rows", 0) + int(rows)

    def _encode_batch(self, batch: dict[str, list], tokenizer: Any) -> dict[str, list]:
        inputs = tokenizer(batch["source"], max_length=self.max_source_length, truncation=True)
        labels = tokenizer(
            text_target=batch["target"], max_length=self.max_target_length, truncation=True
        )
        # A row at exactly a limit may have been cut: only those are measured again, whole.
        for texts, ids, limit, key in (
            (batch["source"], inputs["input_ids"], self.max_source_length, "text"),
            (batch["target"], labels["input_ids"], self.max_target_length, "text_target"),
        ):
            full = [texts[i] for i, row in enumerate(ids) if len(row) >= limit]
            if full:
                lengths = tokenizer(**{key: full})["input_ids"]
                self._note_cut(sum(len(row) > limit for row in lengths))
        return {
            "input_ids": inputs["input_ids"],
            "attention_mask": inputs["attention_mask"],
            "labels": labels["input_ids"],
        }

    def check_rows(self, dataset: Any, rows: int = 32) -> None:
        """Refuse a split that is not this task's (a NER split given to a descrambling
        task), judged on its first ``rows`` rows by :meth:`_row_problem`."""
        self._require_columns(dataset, ("source", "target"))
        for index in range(min(rows, len(dataset))):
            row = dataset[index]
            problem = self._row_problem(row["source"], row["target"])
            if problem:
                raise SeqilError(
                    f"row {index} is not a {self.name} example ({problem}): is the split "
                    f"from another task? source {row['source'][:60]!r}"
                )

    def _row_problem(self, source: str, target: str) -> str | None:
        """Why one (source, target) row cannot be this task's, or None."""
        return None

    @staticmethod
    def _require_columns(dataset: Any, names: Sequence[str]) -> None:
        missing = [n for n in names if n not in dataset.column_names]
        if missing:
            raise SeqilError(
                f"the dataset has no column(s) {missing}; it has {dataset.column_names} "
                "(load it with task.load)"
            )

    # ------------------------------------------------------------------ actions
    def action_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        tokenizer: PreTrainedTokenizerBase | None = None,
        vocab_size: int | None = None,
    ) -> torch.Tensor:
        """The actions allowed next: bool ``[B, V]`` for sources ``[B, S]`` and prefixes
        ``[B, t]``.

        ``prefix`` holds the tokens generated so far; pad ids in it are ignored (so padded
        batches, or decoder inputs that start with the pad / decoder-start token, work). A row
        whose prefix already holds EOS, or has ``max_target_length - 1`` tokens, allows only
        EOS; pad is never allowed. ``V`` is ``vocab_size`` (the model's output size, which
        may exceed the tokenizer's) or ``len(tokenizer)``.
        """
        import torch

        tokenizer = self._tok(tokenizer)
        input_ids = torch.as_tensor(input_ids)
        prefix = torch.as_tensor(prefix, device=input_ids.device)
        if input_ids.dim() != 2 or prefix.dim() != 2 or prefix.shape[0] != input_ids.shape[0]:
            raise SeqilError(
                f"action_mask needs input_ids [B, S] and prefix [B, t], got "
                f"{tuple(input_ids.shape)} and {tuple(prefix.shape)}"
            )
        input_ids = input_ids.long()
        prefix = prefix.long()
        vocab = int(vocab_size) if vocab_size is not None else len(tokenizer)
        if vocab < len(tokenizer):
            raise SeqilError(f"vocab_size {vocab} is smaller than the tokenizer ({len(tokenizer)})")
        pad, eos = int(tokenizer.pad_token_id), int(tokenizer.eos_token_id)
        length = ((prefix != pad) & (prefix != eos)).sum(dim=1)
        finished = (prefix == eos).any(dim=1) | (length >= self.max_target_length - 1)
        allowed, may_end, must_end = self._step_mask(input_ids, prefix, length, tokenizer, vocab)
        must_end = must_end | finished
        allowed = allowed & ~must_end[:, None]
        allowed[:, eos] = may_end | must_end
        allowed[:, pad] = False
        return allowed

    def lattice(self, tokenizer: PreTrainedTokenizerBase | None = None) -> TagLattice | None:
        """The task's outputs as a tag lattice — one of K tags per source word, then EOS —
        with its allowed starts and transitions, or ``None`` when its outputs are not (the
        default). Where it exists, a reward Markov in the previous tag has an exact MaxEnt
        distribution (``seqil.models.lattice``; ``maxent_irl``'s exact estimator)."""
        return None

    def action_candidates(
        self, input_ids: torch.Tensor, tokenizer: PreTrainedTokenizerBase | None = None
    ) -> torch.Tensor | None:
        """``[B, W]`` ids holding every action :meth:`action_mask` can allow for these
        sources at any step (each id once per row, padded with the pad id), or ``None`` when
        the task has no such small set.

        A decoder that knows the set up front scores only these W tokens at every step
        (NER: the tags and EOS; bag-constrained descrambling: the source's distinct tokens
        and EOS) and asks :meth:`candidate_mask` which of them are allowed.
        """
        return None

    def candidate_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        candidates: torch.Tensor,
        tokenizer: PreTrainedTokenizerBase | None = None,
    ) -> torch.Tensor:
        """``action_mask(input_ids, prefix).gather(1, candidates)`` (tested equal): bool
        ``[B, W]``, without building the ``[B, V]`` mask when the task knows how."""
        import torch

        tokenizer = self._tok(tokenizer)
        input_ids = torch.as_tensor(input_ids).long()
        prefix = torch.as_tensor(prefix, device=input_ids.device).long()
        candidates = torch.as_tensor(candidates, device=input_ids.device).long()
        pad, eos = int(tokenizer.pad_token_id), int(tokenizer.eos_token_id)
        length = ((prefix != pad) & (prefix != eos)).sum(dim=1)
        finished = (prefix == eos).any(dim=1) | (length >= self.max_target_length - 1)
        allowed, may_end, must_end = self._candidate_step_mask(
            input_ids, prefix, length, candidates, tokenizer
        )
        must_end = must_end | finished
        allowed = allowed & ~must_end[:, None]
        allowed = torch.where(candidates == eos, (may_end | must_end)[:, None], allowed)
        return allowed & (candidates != pad)

    def _candidate_step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        candidates: torch.Tensor,
        tokenizer: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`_step_mask` restricted to ``candidates`` [B, W]; override it to avoid V.

        Ids past the tokenizer are never allowed (a spare column takes them), so the
        width of the mask is known without reading the candidates back to the host.
        """
        vocab = len(tokenizer)
        allowed, may_end, must_end = self._step_mask(
            input_ids, prefix, length, tokenizer, vocab + 1
        )
        outside = candidates >= vocab
        allowed = allowed.gather(1, candidates.masked_fill(outside, vocab)) & ~outside
        return allowed, may_end, must_end

    @abc.abstractmethod
    def _step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        tokenizer: Any,
        vocab: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(allowed [B, V], may_end [B], must_end [B])`` for the task's own rule.

        ``allowed`` is a fresh tensor (the caller writes into it); its EOS and pad columns
        are overwritten. ``length`` counts the prefix's non-pad, non-EOS tokens.
        """

    def _cached_row(
        self,
        key: str,
        tokenizer: Any,
        vocab: int,
        device: torch.device,
        build: Callable[[], torch.Tensor],
    ) -> torch.Tensor:
        """A per-tokenizer constant ``[V]`` row (tag ids, non-special ids …), built once.

        Keyed by the tokenizer object's id; the entry keeps the tokenizer alive so that the id
        cannot be reused by another object while it is cached.
        """
        cache_key = (key, id(tokenizer), len(tokenizer), vocab, str(device))
        hit = self._mask_cache.get(cache_key)
        if hit is not None and hit[0] is tokenizer:
            return hit[1]
        if len(self._mask_cache) >= 32:
            self._mask_cache.clear()
        row = build().to(device)
        self._mask_cache[cache_key] = (tokenizer, row)
        return row

    @staticmethod
    def _ids_row(ids: Iterable[int], vocab: int) -> torch.Tensor:
        import torch

        row = torch.zeros(vocab, dtype=torch.bool)
        index = torch.tensor(sorted(set(int(i) for i in ids)), dtype=torch.long)
        if index.numel():
            row[index] = True
        return row

    def tokenizer_problem(self, tokenizer: PreTrainedTokenizerBase) -> str | None:
        """Why ``tokenizer`` cannot serve this task, as the end of a sentence ("has no tag
        'O'"), or None when it can. Any vocabulary serves text tasks; see ``NERTask``."""
        return None

    # ------------------------------------------------------------------ expert & metrics
    def oracle(self, tokenizer: PreTrainedTokenizerBase | None = None) -> Any:
        """The task's expert (``seqil.oracles.get_oracle(oracle_name, eos_id=…)``)."""
        from seqil.oracles import get_oracle

        tokenizer = self._tok(tokenizer)
        return get_oracle(self.oracle_name, eos_id=int(tokenizer.eos_token_id))

    def token_scores(
        self, outputs: Sequence[Sequence[int]], references: Sequence[Sequence[int]]
    ) -> dict[str, list[float]]:
        """Per-example scores on token ids against the *encoded* reference (as the policy
        sees it: truncated, ``<unk>`` equal to ``<unk>``), next to the text metrics of
        :meth:`compute_metrics`; EOS is stripped from both. None by default."""
        return {}

    def compute_metrics(
        self, predictions: list[str], references: list[list[str]]
    ) -> dict[str, float]:
        """Every metric of ``metric_names`` on decoded predictions, merged into one dict."""
        from seqil.metrics import get_metric

        if len(predictions) != len(references):
            raise SeqilError(
                f"{len(predictions)} predictions but {len(references)} reference lists"
            )
        scores: dict[str, float] = {}
        for name in self.metric_names:
            result = get_metric(name).compute(list(predictions), [list(r) for r in references])
            scores.update({key: float(value) for key, value in result.items()})
        return scores

    # ------------------------------------------------------------------ decoding
    def decode(self, ids: Any, tokenizer: PreTrainedTokenizerBase | None = None) -> str:
        """Text of one id sequence: pad ids dropped, cut at the first EOS.

        ``<unk>`` stays visible (as ``<unk>``): dropping it would shorten a tag sequence or a
        permutation and misalign it with its reference.
        """
        tokenizer = self._tok(tokenizer)
        if hasattr(ids, "tolist"):
            ids = ids.tolist()
        ids = list(ids)
        if ids and isinstance(ids[0], (list, tuple)):
            raise SeqilError("decode takes one sequence; use batch_decode for a batch")
        pad, eos = tokenizer.pad_token_id, tokenizer.eos_token_id
        kept: list[int] = []
        for i in ids:
            i = int(i)
            if i == eos:
                break
            if i != pad:
                kept.append(i)
        return tokenizer.decode(kept, skip_special_tokens=False)

    def batch_decode(self, ids: Any, tokenizer: PreTrainedTokenizerBase | None = None) -> list[str]:
        """:meth:`decode` for each row of a batch (a 2-D tensor or a list of lists)."""
        if hasattr(ids, "tolist"):
            ids = ids.tolist()
        return [self.decode(row, tokenizer) for row in ids]
