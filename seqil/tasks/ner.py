"""Named-entity tagging as sequence generation: the output is one tag per source word.

- source: the sentence's words joined by spaces; target: their IOB2 tags joined by spaces;
  references: ``[target]``; extra columns ``words`` and ``tags`` (lists).
- Oracle (option ``oracle``): ``hamming`` (default; exact; DAgger and AggreVaTe coincide)
  or ``span`` (exact; FP + FN over entity spans, the loss ``span_f1`` scores). Metrics:
  ``span_f1``, ``token_accuracy``, ``exact_match``.
- Option ``iob2_constraints``: ``I-X`` only after ``B-X`` / ``I-X`` in the action mask.
- Tokenizer: word-level, and every tag of :attr:`NERTask.label_names` is exactly one id, so a
  correct output is exactly one action per source word; the action mask allows the tags while
  the prefix is shorter than the source and only EOS once it has one tag per word.

Data: CoNLL files (token first, tag last; IOB1 / IOB2 / BIOES converted to IOB2 on load; a
folder of split files such as ``train.conll`` or CoNLL-2003's ``eng.train`` /
``eng.testa`` / ``eng.testb``), the hub's ``wnut_17`` / ``conll2003`` layouts (``tokens`` +
integer ``ner_tags`` with a ClassLabel feature), or the embedded default — a small
**synthetic** sample generated from templates and gazetteers of the six WNUT-17 types (400
train / 100 validation / 100 test sentences by default), for smoke runs only: it is not
real data.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seqil.errors import DataFormatError, SeqilError
from seqil.tasks.base import Task, TaskOptions, make_dataset
from seqil.tasks.builtin_data import WNUT_LABELS, synthetic_ner
from seqil.tasks.io import read_conll, require_split_file

if TYPE_CHECKING:
    import datasets
    import torch

    from seqil.models.lattice import TagLattice

TAG_SCHEMES = ("iob2", "iob1", "bioes", "auto")
NER_ORACLES = ("hamming", "span")
#: What a source word outside the vocabulary becomes with ``unknown_shapes`` (``word_shape``).
UNKNOWN_SHAPES = ("<unk:Xx>", "<unk:X>", "<unk:x>", "<unk:d>", "<unk:p>")
_PREFIXES = {"iob1": ("B", "I"), "iob2": ("B", "I"), "bioes": ("B", "I", "E", "S")}
# BIOES -> IOB2 prefix map: a single-token chunk begins, an end continues.
_BIOES_TO_IOB2 = {"B": "B", "I": "I", "E": "I", "S": "B"}

# Hub data sets with the tokens / ner_tags layout: hub name -> (load_dataset path, config).
HUB_DATASETS: dict[str, tuple[str, str | None]] = {
    "wnut_17": ("wnut_17", None),
    "leondz/wnut_17": ("leondz/wnut_17", None),
    "conll2003": ("conll2003", None),
    "eriktks/conll2003": ("eriktks/conll2003", None),
}


@dataclass
class NEROptions(TaskOptions):
    """Options of the ``ner`` task."""

    max_source_length: int = field(
        default=128,
        metadata={
            "help": "most source tokens, EOS included: a longer sentence keeps its first "
            "min(max_source_length, max_target_length) - 1 words and their tags"
        },
    )
    max_target_length: int = field(
        default=128, metadata={"help": "most target tokens (one tag per word), EOS included"}
    )
    tag_scheme: str = field(
        default="iob2",
        metadata={
            "help": "tag scheme of the input files: iob2, iob1, bioes, or auto (bioes if any "
            "E-/S- tag appears, else iob); everything is converted to IOB2"
        },
    )
    label_names: Sequence[str] | None = field(
        default=None,
        metadata={
            "help": "the IOB2 label set; a tag outside it is an error. None: the labels seen "
            "in the data loaded so far (the default data: the 13 WNUT-17 labels)"
        },
    )
    words_field: str = field(
        default="tokens", metadata={"help": "hub data: the column holding each sentence's words"}
    )
    tags_field: str = field(
        default="ner_tags", metadata={"help": "hub data: the column holding each word's tag"}
    )
    oracle: str = field(
        default="hamming",
        metadata={
            "help": "the expert: hamming (wrong tags + length difference; per-tag agreement) "
            "or span (FP + FN over exact entity spans, read as the span_f1 metric reads "
            "them: the loss the task is scored by; docs/design.md §3.11)"
        },
    )
    iob2_constraints: bool = field(
        default=False,
        metadata={
            "help": "allow I-X only after B-X or I-X (valid IOB2 transitions), in roll-ins, "
            "evaluation and beam search; off: every tag anywhere, an I-X after O starts an "
            "entity (the lenient reading of span_f1)"
        },
    )
    entity_types: Sequence[str] | None = field(
        default=None,
        metadata={
            "help": "keep only these entity types (e.g. [PER]); every tag of another type "
            "becomes O, and the label set is O plus B-/I- of each kept type: one corpus "
            "split into entity-type tasks (a task family). None: every type"
        },
    )
    unknown_shapes: bool = field(
        default=True,
        metadata={
            "help": "a source word outside the trained vocabulary becomes one of "
            "UNKNOWN_SHAPES (capitalised, upper case, lower case, with a digit, no letter) "
            "instead of <unk>: case is the strongest cue NER has for a word never seen"
        },
    )
    synthetic_sizes: tuple[int, int, int] = field(
        default=(400, 100, 100),
        metadata={"help": "sentences in the synthetic default train / validation / test splits"},
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        self.tag_scheme = str(self.tag_scheme).lower()
        if self.tag_scheme not in TAG_SCHEMES:
            raise SeqilError(
                f"tag_scheme must be one of {', '.join(TAG_SCHEMES)}, got {self.tag_scheme!r}"
            )
        if self.label_names is not None:
            labels = list(self.label_names)
            for label in labels:
                if parse_tag(label, ("B", "I")) is None:
                    raise SeqilError(f"label_names: {label!r} is not an IOB2 tag (O, B-x, I-x)")
            self.label_names = tuple(labels)
        if self.oracle not in NER_ORACLES:
            raise SeqilError(f"oracle must be one of {', '.join(NER_ORACLES)}, got {self.oracle!r}")
        if not isinstance(self.iob2_constraints, bool):
            raise SeqilError(
                f"iob2_constraints must be true or false, got {self.iob2_constraints!r}"
            )
        if self.entity_types is not None:
            if isinstance(self.entity_types, str):
                raise SeqilError(
                    f"entity_types must be a list of type names, got the string "
                    f"{self.entity_types!r} (write [{self.entity_types}])"
                )
            kinds = [str(kind) for kind in self.entity_types]
            bad = [k for k in kinds if not k or "-" in k or " " in k or k == "O"]
            if not kinds or bad or len(set(kinds)) != len(kinds):
                raise SeqilError(
                    "entity_types must be distinct non-empty type names without '-' or "
                    f"spaces (PER, LOC …), got {list(self.entity_types)!r}"
                )
            self.entity_types = tuple(kinds)
            if self.label_names is not None:
                outside = [
                    label for label in self.label_names
                    if label != "O" and label.partition("-")[2] not in kinds
                ]  # fmt: skip
                if outside:
                    raise SeqilError(
                        f"label_names {outside} are of types outside entity_types {kinds}"
                    )
        sizes = tuple(self.synthetic_sizes)
        if len(sizes) != 3 or any(not isinstance(n, int) or n < 1 for n in sizes):
            raise SeqilError(f"synthetic_sizes must be three positive ints, got {sizes!r}")
        self.synthetic_sizes = sizes  # type: ignore[assignment]


# ---------------------------------------------------------------------------- tag schemes


def word_shape(word: str) -> str:
    """The ``UNKNOWN_SHAPES`` class of ``word``: ``<unk:d>`` with a digit, ``<unk:p>`` with
    no letter, ``<unk:X>`` two or more letters all upper case, ``<unk:Xx>`` a capital first,
    else ``<unk:x>`` — the coarse word features of Bikel et al. (1999, Table 3.1) that carry
    over to a word no training sentence had."""
    if any(c.isdigit() for c in word):
        return "<unk:d>"
    letters = [c for c in word if c.isalpha()]
    if not letters:
        return "<unk:p>"
    if len(letters) > 1 and all(c.isupper() for c in letters):
        return "<unk:X>"
    return "<unk:Xx>" if letters[0].isupper() else "<unk:x>"


def parse_tag(tag: str, prefixes: Sequence[str]) -> tuple[str, str] | None:
    """``(prefix, type)`` of a tag (``("O", "")`` for O), or None if it is malformed."""
    if tag == "O":
        return "O", ""
    prefix, dash, kind = tag.partition("-")
    if not dash or not kind or prefix not in prefixes:
        return None
    return prefix, kind


def detect_scheme(tags: Iterable[str]) -> str:
    """``bioes`` if any tag has an E- or S- prefix, else ``iob2`` (IOB1 needs no detection:
    it converts to IOB2 by the same rule that repairs IOB2, see :func:`to_iob2`)."""
    for tag in tags:
        if tag[:2] in ("E-", "S-"):
            return "bioes"
    return "iob2"


def to_iob2(
    tags: Sequence[str],
    scheme: str,
    where: Sequence[str] | None = None,
    path: str = "<data>",
) -> list[str]:
    """Tags of one sentence in IOB2.

    IOB1 and IOB2 share one rule: an ``I-X`` that does not continue an ``X`` chunk starts one
    and becomes ``B-X`` (in IOB1 that is the normal case; in IOB2 it is the usual lenient
    reading, as conlleval and seqeval do). BIOES maps ``S-`` to ``B-`` and ``E-`` to ``I-``
    first. A malformed tag raises DataFormatError at ``where[i]`` (e.g. ``"line 17"``).
    """
    prefixes = _PREFIXES[scheme]
    out: list[str] = []
    previous = "O"
    for i, tag in enumerate(tags):
        parsed = parse_tag(tag, prefixes)
        if parsed is None:
            hint = ""
            if scheme != "bioes" and parse_tag(tag, _PREFIXES["bioes"]) is not None:
                hint = " (a BIOES tag: set tag_scheme='bioes' or 'auto')"
            raise DataFormatError(
                path,
                where[i] if where else f"token {i + 1}",
                f"tag {tag!r} is not a valid {scheme.upper()} tag: expected 'O' or one of "
                f"{'/'.join(p + '-' for p in prefixes)} followed by an entity type{hint}",
            )
        prefix, kind = parsed
        if prefix == "O":
            converted = "O"
        else:
            if scheme == "bioes":
                prefix = _BIOES_TO_IOB2[prefix]
            if prefix == "I" and previous[2:] != kind:
                prefix = "B"
            converted = f"{prefix}-{kind}"
        out.append(converted)
        previous = converted
    return out


def iob2_label(label: str, scheme: str) -> str:
    """One label name of a label set in IOB2 (``S-X`` -> ``B-X``, ``E-X`` -> ``I-X``).

    Unlike :func:`to_iob2` there is no sequence here: ``I-X`` stays ``I-X``.
    """
    parsed = parse_tag(label, _PREFIXES[scheme])
    if parsed is None:
        raise SeqilError(f"label {label!r} is not a valid {scheme.upper()} tag")
    prefix, kind = parsed
    if prefix == "O":
        return "O"
    if scheme == "bioes":
        prefix = _BIOES_TO_IOB2[prefix]
    return f"{prefix}-{kind}"


def sort_labels(labels: Iterable[str]) -> list[str]:
    """``O`` first, then by entity type, ``B-`` before ``I-`` (a stable, readable order)."""

    def key(label: str) -> tuple[int, str, str]:
        if label == "O":
            return 0, "", ""
        prefix, _, kind = label.partition("-")
        return 1, kind, prefix

    return sorted(set(labels), key=key)


# ---------------------------------------------------------------------------- the task


class NERTask(Task):
    """Named-entity tagging; see the module docstring."""

    name = "ner"
    aligned_target = True  # one tag per word
    # Per-sentence TP − ½(FP + FN): moves with corpus span F1 (sentence F1 pays all-O).
    default_reward = "span_margin"
    metric_names = ("span_f1", "token_accuracy", "exact_match")
    Options = NEROptions
    split_suffixes = (".conll", ".txt", ".tsv", ".iob", ".iob2", ".bio", ".bioes", ".conllu", "")
    options: NEROptions

    def __init__(self, options: NEROptions | None = None, **kwargs: Any) -> None:
        super().__init__(options, **kwargs)
        labels = self.options.label_names
        if labels is None and self.options.entity_types is not None:
            labels = sort_labels(
                ["O", *(f"{p}-{kind}" for kind in self.options.entity_types for p in "BI")]
            )
        self._fixed_labels = labels is not None
        # A given label set keeps its order (it may mirror a model's id2label); a derived one
        # is sorted so that it does not depend on the order the data came in.
        self._labels: list[str] = list(labels) if labels is not None else []
        self._known_cache: tuple[tuple[int, int], frozenset[str] | None] | None = None

    @property
    def oracle_name(self) -> str:  # type: ignore[override]
        """``hamming`` or ``span``: the ``oracle`` option."""
        return self.options.oracle

    def oracle(self, tokenizer: Any = None) -> Any:
        """The expert the ``oracle`` option names; the span oracle knows every tag's id."""
        from seqil.oracles import get_oracle

        tokenizer = self._tok(tokenizer)
        eos = int(tokenizer.eos_token_id)
        if self.options.oracle == "hamming":
            return get_oracle("hamming", eos_id=eos)
        tags = dict(zip(self.tag_ids(tokenizer), self._labels, strict=True))
        return get_oracle("span", eos_id=eos, tags=tags)

    @property
    def label_names(self) -> list[str]:
        """The IOB2 tags: given by the ``label_names`` option, else every tag loaded so far."""
        return list(self._labels)

    def _observe(self, tags: Iterable[str]) -> None:
        """Add newly seen tags to the label set (or, with a fixed set, reject them)."""
        seen = set(tags) - set(self._labels)
        if not seen:
            return
        if self._fixed_labels:
            raise AssertionError("unchecked tags reached the fixed label set")  # pragma: no cover
        self._labels = sort_labels([*self._labels, *seen])

    def _check_fixed(self, tag: str, original: str, path: str, where: str) -> None:
        if tag not in self._labels:
            shown = f"{original!r}" + (f" (IOB2 {tag!r})" if tag != original else "")
            raise DataFormatError(
                path,
                where,
                f"tag {shown} is not in the label set: expected one of {', '.join(self._labels)}",
            )

    def _convert(
        self, sentences: Sequence[tuple[Sequence[str], Sequence[str], Sequence[str]]], path: str
    ) -> datasets.Dataset:
        """``(words, raw tags, where)`` sentences -> the common layout, tags in IOB2."""
        scheme = self.options.tag_scheme
        if scheme == "auto":
            scheme = detect_scheme(t for _, tags, _ in sentences for t in tags)
        words_col, tags_col = [], []
        kept = self.options.entity_types
        for words, raw, where in sentences:
            tags = to_iob2(raw, scheme, where, path)
            if kept is not None:
                tags = [t if t == "O" or t[2:] in kept else "O" for t in tags]
            if self._fixed_labels:
                for tag, original, at in zip(tags, raw, where, strict=True):
                    self._check_fixed(tag, original, path, at)
            words_col.append(list(words))
            tags_col.append(tags)
        self._observe(t for tags in tags_col for t in tags)
        return make_dataset(
            {
                "source": [" ".join(w) for w in words_col],
                "target": [" ".join(t) for t in tags_col],
                "references": [[" ".join(t)] for t in tags_col],
                "words": words_col,
                "tags": tags_col,
            },
            list_columns=("words", "tags"),
        )

    # ------------------------------------------------------------------ loaders
    def _load_default(self, split: str) -> datasets.Dataset:
        """The synthetic sample (IOB2 over the 13 WNUT-17 labels)."""
        sizes = dict(
            zip(("train", "validation", "test"), self.options.synthetic_sizes, strict=True)
        )
        size = sizes[split]
        sentences = synthetic_ner(split, size, self.options.seed)
        if not self._fixed_labels:
            self._labels = sort_labels([*self._labels, *WNUT_LABELS])
        rows = [(w, t, [f"sentence {i + 1}"] * len(w)) for i, (w, t) in enumerate(sentences)]
        return self._convert(rows, "<synthetic ner data>")

    def _load_local(self, paths: list[Path], split: str, encoding: str) -> datasets.Dataset:
        """CoNLL: a file (read whole, whatever ``split``), several files, or a directory of
        split files (``train.conll``, ``dev.conll`` / ``validation.conll``, ``test.conll``, or
        CoNLL-2003's ``eng.train``, ``eng.testa`` = validation, ``eng.testb`` = test)."""
        if len(paths) == 1 and paths[0].is_dir():
            files = [require_split_file(paths[0], split, self.split_suffixes)]
        else:
            files = paths
        pieces = []
        for file in files:
            if file.is_dir():
                raise SeqilError(f"{file}: a directory inside a list of CoNLL files")
            sentences = read_conll(file, encoding)
            if not sentences:
                raise DataFormatError(str(file), None, "no sentences: expected token/tag lines")
            rows = [(s.words, s.tags, [f"line {n}" for n in s.lines]) for s in sentences]
            pieces.append(self._convert(rows, str(file)))
        return pieces[0] if len(pieces) == 1 else _concatenate(pieces)

    def hub_spec(self, name: str) -> tuple[str, str | None]:
        return HUB_DATASETS.get(name, (name, None))

    def convert_hub_dataset(
        self, dataset: datasets.Dataset, name: str | None = None
    ) -> datasets.Dataset:
        """A hub split with a words column and a tags column (integers with a ClassLabel
        feature, as in ``wnut_17`` / ``conll2003``, or strings) -> the common layout."""
        words_field, tags_field = self.options.words_field, self.options.tags_field
        label = name or "hub data"
        for column in (words_field, tags_field):
            if column not in dataset.column_names:
                raise SeqilError(
                    f"{label}: no column {column!r} (columns: {dataset.column_names}); set the "
                    "words_field / tags_field options"
                )
        feature = dataset.features[tags_field]
        inner = getattr(feature, "feature", None)
        names = list(inner.names) if hasattr(inner, "names") else None
        rows = []
        for index, (words, tags) in enumerate(
            zip(dataset[words_field], dataset[tags_field], strict=True), start=1
        ):
            if len(words) != len(tags):
                raise DataFormatError(
                    label, f"row {index}", f"{len(words)} words but {len(tags)} tags"
                )
            if names is not None:
                try:
                    tags = [names[int(t)] for t in tags]
                except (IndexError, ValueError, TypeError):
                    raise DataFormatError(
                        label, f"row {index}", f"tag ids {tags} outside the ClassLabel {names}"
                    ) from None
            rows.append((list(words), [str(t) for t in tags], [f"row {index}"] * len(words)))
        if names is not None and not self._fixed_labels:
            # The ClassLabel's names are the data set's label set, seen in this split or not.
            scheme = self.options.tag_scheme
            if scheme == "auto":
                scheme = detect_scheme(names)
            converted = {iob2_label(n, scheme) for n in names}
            self._labels = sort_labels([*self._labels, *converted])
        return self._convert(rows, label)

    # ------------------------------------------------------------------ tokenizer & encoding
    def training_texts(self, dataset: datasets.Dataset) -> Iterable[str]:
        """Sources only: the tags are added as extra tokens whether or not they occur."""
        self._require_columns(dataset, ("source",))
        return dataset["source"]

    def build_tokenizer(
        self,
        dataset: datasets.Dataset,
        kind: str = "word",
        vocab_size: int = 8000,
        min_frequency: int = 1,
    ) -> Any:
        """A word-level tokenizer of the source words, every tag exactly one id.

        Only ``kind="word"``: the action mask counts one tag per source token, which a
        sub-word source would break.
        """
        if kind != "word":
            raise SeqilError(
                "the ner task needs a word-level tokenizer (kind='word'): its action mask "
                "allows one tag per source word, so every word must be one token"
            )
        if not self._labels:
            raise SeqilError("the ner task has no label set yet: load data first")
        from seqil.models.tokenizer import train_tokenizer

        tokenizer = train_tokenizer(
            self.training_texts(dataset),
            kind="word",
            vocab_size=vocab_size,
            min_frequency=min_frequency,
            extra_tokens=[*self._labels, *(UNKNOWN_SHAPES if self.options.unknown_shapes else ())],
        )
        self.tokenizer = tokenizer
        return tokenizer

    def _row_problem(self, source: str, target: str) -> str | None:
        words, tags = source.split(), target.split()
        if len(words) != len(tags):
            return f"{len(words)} words but {len(tags)} tags"
        bad = [t for t in tags if parse_tag(t, ("B", "I", "E", "S")) is None]
        return f"{bad[0]!r} is not a tag" if bad else None

    def _encode_batch(self, batch: dict[str, list], tokenizer: Any) -> dict[str, list]:
        # Cut words and tags together so that the source and the labels keep one tag per word
        # (what the action mask and the Hamming oracle assume).
        keep = min(self.max_source_length, self.max_target_length) - 1
        known = self._known_words(tokenizer)
        sources, targets = [], []
        for source, target in zip(batch["source"], batch["target"], strict=True):
            words, tags = source.split(), target.split()
            if len(words) != len(tags):
                raise SeqilError(f"{len(words)} words but {len(tags)} tags in {source!r}")
            if len(words) > keep:
                self._note_cut(1)
            words = words[:keep]
            if known is not None:
                words = [w if w in known else word_shape(w) for w in words]
            sources.append(" ".join(words))
            targets.append(" ".join(tags[:keep]))
        inputs = tokenizer(sources)
        labels = tokenizer(text_target=targets)
        return {
            "input_ids": inputs["input_ids"],
            "attention_mask": inputs["attention_mask"],
            "labels": labels["input_ids"],
        }

    def _known_words(self, tokenizer: Any) -> frozenset[str] | None:
        """The tokenizer's words when it has the ``UNKNOWN_SHAPES`` tokens (one built with
        ``unknown_shapes``, or a run saved with it), else None: encoding then maps every
        other word to its shape. Cached per tokenizer and size."""
        key = (id(tokenizer), len(tokenizer))
        if self._known_cache is not None and self._known_cache[0] == key:
            return self._known_cache[1]
        vocab = tokenizer.get_vocab()
        known = frozenset(vocab) if all(shape in vocab for shape in UNKNOWN_SHAPES) else None
        self._known_cache = (key, known)
        return known

    def tokenizer_problem(self, tokenizer: Any) -> str | None:
        """The first label that is not a single token of ``tokenizer`` (a tag the policy
        could never emit), or None."""
        for label in self._labels:
            encoded = tokenizer.convert_tokens_to_ids(label)
            if encoded is None or encoded == tokenizer.unk_token_id:
                return f"has no tag {label!r}"
        return None

    def tag_ids(self, tokenizer: Any = None) -> list[int]:
        """The token id of every label, in :attr:`label_names` order."""
        tokenizer = self._tok(tokenizer)
        ids = []
        for label in self._labels:
            encoded = tokenizer.convert_tokens_to_ids(label)
            if encoded is None or encoded == tokenizer.unk_token_id:
                raise SeqilError(
                    f"tag {label!r} is not a single token of this tokenizer; build it with "
                    "task.build_tokenizer(train)"
                )
            ids.append(int(encoded))
        return ids

    def lattice(self, tokenizer: Any = None) -> TagLattice:
        """One tag per source word: the tags of :attr:`label_names`; with
        ``iob2_constraints`` no ``I-X`` first and ``I-X`` only after ``B-X`` / ``I-X`` (the
        action mask's rule), else every start and transition."""
        import torch

        from seqil.models.lattice import TagLattice

        ids = tuple(self.tag_ids(tokenizer))
        if not self.options.iob2_constraints:
            return TagLattice(ids)
        parsed = [parse_tag(label, ("B", "I")) for label in self._labels]
        inside = torch.tensor([p is not None and p[0] == "I" for p in parsed])
        kinds = [None if p is None or p[0] == "O" else p[1] for p in parsed]
        pairs = torch.ones(len(ids), len(ids), dtype=torch.bool)
        for j, kind in enumerate(kinds):
            if inside[j]:
                pairs[:, j] = torch.tensor([kinds[i] == kind for i in range(len(ids))])
        return TagLattice(ids, start_allowed=~inside, pair_allowed=pairs)

    def _tags_key(self, what: str) -> str:
        """A ``_cached_row`` key that changes when the label set does."""
        return what + ":" + "\x00".join(self._labels)

    def _step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        tokenizer: Any,
        vocab: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        tags = self._cached_row(
            self._tags_key("ner-tags"),
            tokenizer,
            vocab,
            input_ids.device,
            lambda: self._ids_row(self.tag_ids(tokenizer), vocab),
        )
        pad, eos = tokenizer.pad_token_id, tokenizer.eos_token_id
        # NER sources are word-level: the number of words is the number of content tokens.
        words = ((input_ids != pad) & (input_ids != eos)).sum(dim=1)
        complete = length >= words
        allowed = tags.expand(input_ids.shape[0], vocab).clone()
        if self.options.iob2_constraints:
            inside, kinds = self._iob2_rows(tokenizer, vocab, input_ids.device)
            allowed &= self._iob2_ok(prefix, inside, kinds, kinds, tokenizer)
        return allowed, complete, complete

    def _iob2_rows(self, tokenizer: Any, size: int, device: Any) -> tuple[Any, Any]:
        """(is an I- tag, entity type index or -1) per token id ``< size``; built once."""
        import torch

        def build(want_inside: bool) -> torch.Tensor:
            row = torch.full((size,), -1, dtype=torch.long)
            parsed = [parse_tag(label, ("B", "I")) for label in self._labels]
            types = sorted({kind for prefix, kind in parsed if prefix != "O"})
            for token, (prefix, kind) in zip(self.tag_ids(tokenizer), parsed, strict=True):
                if prefix != "O":
                    row[token] = int(prefix == "I") if want_inside else types.index(kind)
            return row

        inside = self._cached_row(
            self._tags_key("ner-inside"), tokenizer, size, device, lambda: build(True) > 0
        )
        kinds = self._cached_row(
            self._tags_key("ner-types"), tokenizer, size, device, lambda: build(False)
        )
        return inside, kinds

    @staticmethod
    def _iob2_ok(
        prefix: torch.Tensor, inside: torch.Tensor, types: torch.Tensor,
        action_types: torch.Tensor, tokenizer: Any,
    ) -> torch.Tensor:  # fmt: skip
        """[B, W] bool: the action is not an I- tag, or it continues the prefix's last tag's
        entity type. ``inside`` / ``action_types`` are per action ([W] or [B, W]); ``types``
        is indexed by token id (the previous tag)."""
        import torch

        pad, eos = tokenizer.pad_token_id, tokenizer.eos_token_id
        # A leading pad column stands for "no tag yet", so an empty prefix needs no branch;
        # the last content token is found wherever pad sits (leading or trailing).
        padded = torch.nn.functional.pad(prefix, (1, 0), value=pad)
        content = (padded != pad) & (padded != eos)
        position = torch.arange(padded.shape[1], device=prefix.device)
        previous = padded.gather(1, (content.long() * position).amax(1, keepdim=True))
        known = (previous >= 0) & (previous < types.shape[0])
        previous_type = torch.where(known, types[previous.clamp(0, types.shape[0] - 1)], -1)
        continues = (previous_type >= 0) & (action_types == previous_type)
        return ~inside | continues

    def action_candidates(
        self, input_ids: torch.Tensor, tokenizer: Any = None
    ) -> torch.Tensor | None:
        import torch

        tokenizer = self._tok(tokenizer)
        input_ids = torch.as_tensor(input_ids)
        eos = int(tokenizer.eos_token_id)
        row = self._cached_row(
            self._tags_key("ner-candidates"),
            tokenizer,
            0,
            input_ids.device,
            lambda: torch.tensor([*self.tag_ids(tokenizer), eos], dtype=torch.long),
        )
        return row.expand(input_ids.shape[0], -1)

    def _candidate_step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        candidates: torch.Tensor,
        tokenizer: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        import torch

        # Built once per tokenizer and device: a roll-in asks at every step, and a fresh
        # tensor of Python ids would be a host-to-device copy each time.
        tags = self._cached_row(
            self._tags_key("ner-tag-ids"),
            tokenizer,
            0,
            candidates.device,
            lambda: torch.tensor(self.tag_ids(tokenizer), dtype=torch.long),
        )
        pad, eos = tokenizer.pad_token_id, tokenizer.eos_token_id
        words = ((input_ids != pad) & (input_ids != eos)).sum(dim=1)
        complete = length >= words
        allowed = (candidates[:, :, None] == tags).any(-1)
        if self.options.iob2_constraints:
            # Rows over the tokenizer plus a spare id: candidates are tags, EOS and pad.
            size = len(tokenizer) + 1
            inside, kinds = self._iob2_rows(tokenizer, size, candidates.device)
            index = candidates.clamp(0, size - 1)
            allowed &= self._iob2_ok(prefix, inside[index], kinds, kinds[index], tokenizer)
        return allowed, complete, complete


def _concatenate(pieces: list[datasets.Dataset]) -> datasets.Dataset:
    import datasets

    return datasets.concatenate_datasets(pieces)
