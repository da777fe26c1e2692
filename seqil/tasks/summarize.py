"""Summarisation: generate a short summary of a document.

- source: the document (a field holding a list of sentences is joined with spaces);
  target: the first reference summary; references: every reference (SciTLDR has several).
- Oracle: ROUGE-L (exact, sentence-level LCS against one reference). Metrics: ``rouge1``,
  ``rouge2``, ``rougeL``, ``rougeLsum``.
- Action mask: every token except pad and ``<unk>`` (EOS at any step). With the option
  ``no_repeat_ngram_size = n > 0`` it also forbids every token that would complete an n-gram
  already in the prefix (transformers' ``no_repeat_ngram_size`` rule; Paulus et al. 2018,
  §2.5, block repeated trigrams at test time) — part of the task's action constraint, so
  greedy and sampled roll-ins, beam search and the teacher-forced / free-running errors all
  block the same tokens. EOS is never blocked.

The text is kept exactly as the data has it (case, punctuation). The word-level tokenizer
splits punctuation off words before the word model (``"learning."`` is ``learning`` + ``.``)
so that the vocabulary does not hold every word once per trailing mark; decoded text
therefore has spaces around punctuation, which the ROUGE metrics ignore. ``lowercase=True``
lower-cases in the tokenizer's normaliser (references stay as they are; ROUGE lower-cases).

Data: JSONL (or a JSON array) and CSV / TSV files with configurable ``source_field`` /
``target_field`` — a file, or a directory of split files (``train.jsonl``, ``dev.jsonl`` /
``validation.jsonl``, ``test.jsonl``, or ``.csv``); the SciTLDR layout (``source``: list of
sentences, ``target``: list of TLDRs) works with the defaults. Hub: ``allenai/scitldr``
(config ``Abstract``), CNN / DailyMail, XSum and any data set whose fields the options name.
The embedded default is a **constructed** sample: paragraphs of CPython 3.11's documentation
text (``pydoc_data.topics``) as documents and each paragraph's lead sentence as its summary —
real text but an artificial, extractive (lead-1) task, for smoke runs only: 607 documents
on Python 3.11, 485 train / 61 validation / 61 test with the default 10 % / 10 % split.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seqil.errors import DataFormatError, SeqilError
from seqil.tasks.base import Task, TaskOptions, make_dataset
from seqil.tasks.builtin_data import pydoc_documents
from seqil.tasks.io import (
    carve_splits,
    read_csv_records,
    read_json_records,
    require_split_file,
    resolve_size,
)

if TYPE_CHECKING:
    import datasets
    import torch

# Hub data sets: name -> (load_dataset path, config, source field, target field).
HUB_DATASETS: dict[str, tuple[str, str | None, str, str]] = {
    "allenai/scitldr": ("allenai/scitldr", "Abstract", "source", "target"),
    "scitldr": ("allenai/scitldr", "Abstract", "source", "target"),
    "cnn_dailymail": ("cnn_dailymail", "3.0.0", "article", "highlights"),
    "abisee/cnn_dailymail": ("abisee/cnn_dailymail", "3.0.0", "article", "highlights"),
    "xsum": ("xsum", None, "document", "summary"),
    "EdinburghNLP/xsum": ("EdinburghNLP/xsum", None, "document", "summary"),
    "samsum": ("samsum", None, "dialogue", "summary"),
}
# Field pairs tried, in order, when a hub data set has neither the configured fields nor an
# entry above.
_FIELD_PAIRS = (
    ("source", "target"),
    ("document", "summary"),
    ("article", "highlights"),
    ("article", "abstract"),
    ("text", "summary"),
    ("dialogue", "summary"),
)


@dataclass
class SummarizeOptions(TaskOptions):
    """Options of the ``summarize`` task."""

    max_source_length: int = field(
        default=256, metadata={"help": "most source tokens, EOS included (longer is cut)"}
    )
    max_target_length: int = field(
        default=64, metadata={"help": "most summary tokens, EOS included (longer is cut)"}
    )
    source_field: str = field(
        default="source",
        metadata={"help": "the field holding the document (a string or a list of sentences)"},
    )
    target_field: str = field(
        default="target",
        metadata={"help": "the field holding the summary (a string or a list of references)"},
    )
    lowercase: bool = field(
        default=False, metadata={"help": "lower-case in the tokenizer (not in the data)"}
    )
    dev_size: int | float = field(
        default=0.1,
        metadata={"help": "validation share of the embedded default sample (count or fraction)"},
    )
    test_size: int | float = field(
        default=0.1,
        metadata={"help": "test share of the embedded default sample (count or fraction)"},
    )

    no_repeat_ngram_size: int = field(
        default=0,
        metadata={
            "help": "n-gram blocking in the action mask: no token that would complete an "
            "n-gram already in the output (0: off; EOS is never blocked)"
        },
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.no_repeat_ngram_size
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise SeqilError(f"no_repeat_ngram_size must be an int >= 0 (0: off), got {n!r}")
        for name in ("dev_size", "test_size"):
            resolve_size(getattr(self, name), 100, name)
        for name in ("source_field", "target_field"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise SeqilError(f"{name} must be a non-empty string")


def _as_text(value: Any, what: str, path: str, where: str, *, join: bool) -> list[str]:
    """The strings of a field: ``[text]`` for a string, the items for a list of strings.

    ``join`` (sources) joins a list into one text; otherwise (targets) each item is one
    reference. Empty values raise DataFormatError.
    """
    if isinstance(value, str):
        items = [value]
    elif isinstance(value, (list, tuple)):
        if not all(isinstance(v, str) for v in value):
            raise DataFormatError(path, where, f"field {what!r} must be a list of strings")
        items = list(value)
    else:
        raise DataFormatError(
            path,
            where,
            f"field {what!r} is {type(value).__name__}; expected a string or a list of strings",
        )
    items = [" ".join(v.split()) for v in items]
    items = [v for v in items if v]
    if not items:
        raise DataFormatError(path, where, f"field {what!r} is empty")
    return [" ".join(items)] if join else items


class SummarizeTask(Task):
    """Summarisation; see the module docstring."""

    name = "summarize"
    oracle_name = "rouge_l"
    default_reward = "rougeL"
    metric_names = ("rouge1", "rouge2", "rougeL", "rougeLsum")
    Options = SummarizeOptions
    split_suffixes = (".jsonl", ".json", ".csv", ".tsv")
    options: SummarizeOptions

    def _rows(
        self,
        records: Iterable[tuple[str, Any]],
        path: str,
        source_field: str | None = None,
        target_field: str | None = None,
    ) -> datasets.Dataset:
        """``(where, record)`` pairs -> the common layout; a missing field is an error."""
        source_field = source_field or self.options.source_field
        target_field = target_field or self.options.target_field
        sources, targets, references = [], [], []
        for where, record in records:
            if not isinstance(record, dict):
                raise DataFormatError(
                    path, where, f"expected an object with fields, got {type(record).__name__}"
                )
            for name in (source_field, target_field):
                if name not in record or record[name] is None:
                    raise DataFormatError(
                        path,
                        where,
                        f"missing field {name!r} (fields: {sorted(record)}); set the "
                        "source_field / target_field options",
                    )
            sources.append(_as_text(record[source_field], source_field, path, where, join=True)[0])
            refs = _as_text(record[target_field], target_field, path, where, join=False)
            targets.append(refs[0])
            references.append(refs)
        if not sources:
            raise DataFormatError(path, None, "no rows: expected documents with summaries")
        return make_dataset({"source": sources, "target": targets, "references": references})

    # ------------------------------------------------------------------ loaders
    def _load_default(self, split: str) -> datasets.Dataset:
        """The constructed pydoc sample: documents and their lead sentences."""
        documents = pydoc_documents()
        indices = carve_splits(
            len(documents), self.options.dev_size, self.options.test_size, self.options.seed
        )[split]
        records = ((f"document {i + 1}", documents[i]) for i in indices)
        return self._rows(
            ((where, {"source": doc, "target": lead}) for where, (doc, lead) in records),
            "<constructed pydoc summaries>",
            "source",
            "target",
        )

    def _load_local(self, paths: list[Path], split: str, encoding: str) -> datasets.Dataset:
        """JSONL / JSON / CSV / TSV: a file (read whole, whatever ``split``), several files,
        or a directory of split files."""
        if len(paths) == 1 and paths[0].is_dir():
            files = [require_split_file(paths[0], split, self.split_suffixes)]
        else:
            files = paths
        pieces = [self._rows(self._records(file, encoding), str(file)) for file in files]
        if len(pieces) == 1:
            return pieces[0]
        import datasets

        return datasets.concatenate_datasets(pieces)

    @staticmethod
    def _records(path: Path, encoding: str) -> Iterator[tuple[str, Any]]:
        if path.is_dir():
            raise SeqilError(f"{path}: a directory inside a list of data files")
        suffix = path.suffix.lower()
        if suffix in (".csv", ".tsv"):
            for where, row in read_csv_records(path, encoding):
                # A CSV cell cannot hold a list; a JSON list of strings in a cell stands for
                # one (several references, or the sentences of a document).
                yield where, {k: _maybe_json_list(v) for k, v in row.items()}
        else:
            yield from read_json_records(path, encoding)

    def hub_spec(self, name: str) -> tuple[str, str | None]:
        path, config, _, _ = HUB_DATASETS.get(name, (name, None, "", ""))
        return path, config

    def _hub_fields(self, dataset: datasets.Dataset, name: str | None) -> tuple[str, str]:
        columns = set(dataset.column_names)
        options = self.options
        configured = (options.source_field, options.target_field)
        defaults = (SummarizeOptions.source_field, SummarizeOptions.target_field)
        candidates = []
        if configured != defaults:  # fields the user named win over everything
            candidates.append(configured)
        if name in HUB_DATASETS:
            candidates.append(HUB_DATASETS[name][2:])
        candidates.extend([configured, *_FIELD_PAIRS])
        for source, target in candidates:
            if source in columns and target in columns:
                return source, target
        raise SeqilError(
            f"{name or 'hub data'}: no document / summary columns among "
            f"{dataset.column_names}; set the source_field / target_field options"
        )

    def convert_hub_dataset(
        self, dataset: datasets.Dataset, name: str | None = None
    ) -> datasets.Dataset:
        """A hub split (SciTLDR, CNN / DailyMail, XSum … or the fields the options name) ->
        the common layout."""
        source, target = self._hub_fields(dataset, name)
        records = (
            (f"row {i}", {source: s, target: t})
            for i, (s, t) in enumerate(zip(dataset[source], dataset[target], strict=True), 1)
        )
        return self._rows(records, name or "hub data", source, target)

    # ------------------------------------------------------------------ tokenizer & mask
    def _tokenizer_options(self, kind: str) -> dict[str, Any]:
        # Raw text: split punctuation off words (see the module docstring).
        return {"split_punctuation": True, "lowercase": self.options.lowercase}

    def _step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        tokenizer: Any,
        vocab: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        import torch

        def build() -> torch.Tensor:
            banned = {tokenizer.pad_token_id, tokenizer.eos_token_id}
            if tokenizer.unk_token_id is not None:
                banned.add(tokenizer.unk_token_id)
            return ~self._ids_row(banned, vocab) & (torch.arange(vocab) < len(tokenizer))

        row = self._cached_row("summarize", tokenizer, vocab, input_ids.device, build)
        batch = input_ids.shape[0]
        allowed = row.expand(batch, vocab).clone()
        n = self.options.no_repeat_ngram_size
        if n > 0:
            # EOS may be marked here (a finished prefix); the caller overwrites its column.
            block_repeated_ngrams_(allowed, prefix, n, int(tokenizer.pad_token_id))
        always = torch.ones(batch, dtype=torch.bool, device=input_ids.device)
        return allowed, always, ~always


def block_repeated_ngrams_(
    allowed: torch.Tensor, prefix: torch.Tensor, n: int, pad_id: int
) -> torch.Tensor:
    """Set ``allowed[b, a] = False`` for each token a that would complete an n-gram already
    in row b of the prefix — the rule of transformers' ``no_repeat_ngram_size`` — in place,
    vectorised over the batch; returns ``allowed``.

    Args:
        allowed: ``[B, V]`` bool, written in place.
        prefix: ``[B, t]`` the tokens so far; pad ids anywhere in a row are ignored (the row
            is read as its non-pad tokens in order), as :meth:`Task.action_mask` ignores them.
        n: the n-gram size (≥ 1; n = 1 blocks every token already output).
        pad_id: the pad id; its column is written False as well (pad is never an
            action). Prefix ids outside ``[0, V)`` are never written.

    For the real tokens c_1..c_L of a row, token a is blocked when (c_{L-n+2}, …, c_L, a)
    equals some (c_j, …, c_{j+n-1}) with 1 ≤ j ≤ L − n + 1. O(B · t · n) per call and a
    fixed number of tensor ops, no Python loop over rows: the real tokens are moved to the
    right end of each row (a stable sort on "is real"), every window of n tokens is compared
    with the last n − 1 (``unfold``), and the tokens following the matching windows are
    written False (a sparse write, not a second [B, V] mask). The write has a fixed shape —
    windows that match nothing write the pad column, which is never an action — so nothing
    is read back to the host (the mask is built at every step of a roll-in on the policy's
    device).
    """
    import torch

    width = prefix.shape[1]
    if n < 1 or width < n:
        return allowed
    real = prefix != pad_id
    # Pads first, real tokens after them in their order: row b's L_b real tokens end the row.
    order = torch.sort(real.to(torch.uint8), dim=1, stable=True).indices
    tokens = prefix.gather(1, order)
    windows = tokens.unfold(1, n, 1)  # [B, W, n], W = width - n + 1; window j: j..j+n-1
    starts = torch.arange(width - n + 1, device=prefix.device)
    # Window j holds real tokens only iff it starts at or after the row's first real token.
    hit = starts[None, :] >= width - real.sum(dim=1, keepdim=True)
    if n > 1:
        suffix = tokens[:, width - n + 1 :]  # [B, n-1] the last n - 1 tokens
        hit &= (windows[..., :-1] == suffix[:, None, :]).all(dim=-1)
    following = windows[..., n - 1]  # [B, W] the token after each window
    hit &= (following >= 0) & (following < allowed.shape[1])
    return allowed.scatter_(1, torch.where(hit, following, pad_id), False)


def _maybe_json_list(cell: str) -> Any:
    text = cell.strip()
    if text.startswith("[") and text.endswith("]"):
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            return cell
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            return value
    return cell
