"""Word descrambling: put a shuffled sentence back in order.

- source: the sentence's words in a seeded random order (the "bag"), target: the sentence,
  references: ``[target]``.
- Oracle: Kendall-τ over the bag (exact). Metrics: ``bleu``, ``kendall_tau``, ``exact_match``.
- Action mask (``bag_constrained=True``, the default): the source tokens not yet used (counts
  of the source minus counts in the prefix), EOS only once the bag is empty; otherwise any
  non-special token and EOS.

The scramble of a sentence depends only on the ``seed`` option and the sentence itself (a
BLAKE2 digest seeds its shuffle — never Python's salted ``hash()``), so it is the same in
every process; whenever a sentence has two distinct words its scramble differs from it.

Data: text files with one (tokenised) sentence per line — a file, several files, or a
directory; a directory with split files (``train.txt``, ``dev.txt`` / ``valid.txt``,
``test.txt``) uses them, and any split missing there is carved out of the training file;
without split files everything is split deterministically by ``dev_size`` / ``test_size``
(default 10 % / 10 %: a seeded permutation; each split keeps the file order). Hub data sets:
the ``text_field`` column (``rotten_tomatoes``: ``text``). The embedded default is real
English: the 556 prose sentences of 4–16 tokens in CPython 3.11's documentation text
(``pydoc_data.topics``), 444 train / 56 validation / 56 test with the default sizes.
"""

from __future__ import annotations

import hashlib
import html
import random
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seqil.errors import SeqilError
from seqil.tasks.base import Task, TaskOptions, make_dataset
from seqil.tasks.builtin_data import pydoc_sentences
from seqil.tasks.io import carve_splits, read_sentences, resolve_size, split_files
from seqil.tasks.text import word_tokenize

if TYPE_CHECKING:
    import datasets
    import torch

# Files in a data directory that are documentation, not sentences.
_NOT_DATA_PREFIXES = ("readme", "license", "licence", "copying", "notice", "citation")
_NOT_DATA_SUFFIXES = (
    ".md", ".json", ".jsonl", ".csv", ".gz", ".zip", ".tar", ".bz2", ".xz", ".py", ".yaml",
    ".yml", ".html", ".pdf",
)  # fmt: skip

_MAX_SHUFFLES = 16


def scramble(words: Sequence[str], seed: int = 0) -> list[str]:
    """The words of a sentence in a reproducible random order, different from the original
    whenever there are at least two distinct words.

    The order depends only on ``seed`` and the words: a BLAKE2b digest of both seeds
    ``random.Random``. A shuffle that happens to restore the sentence is redrawn; after 16
    such draws (probability ≤ 2^-16) the words are rotated by one, which changes any sequence
    that is not constant.
    """
    words = list(words)
    if len(set(words)) < 2:
        return words
    digest = hashlib.blake2b(f"{seed}\x00{' '.join(words)}".encode(), digest_size=8).digest()
    rng = random.Random(int.from_bytes(digest, "big"))
    order = list(words)
    for _ in range(_MAX_SHUFFLES):
        rng.shuffle(order)
        if order != words:
            return order
    return words[1:] + words[:1]


@dataclass
class DescrambleOptions(TaskOptions):
    """Options of the ``descramble`` task."""

    max_source_length: int = field(
        default=64,
        metadata={
            "help": "most source tokens, EOS included; a longer example keeps the first "
            "min(max_source_length, max_target_length) - 1 target tokens and exactly those "
            "tokens of the source, so source and target stay the same bag"
        },
    )
    max_target_length: int = field(
        default=64, metadata={"help": "most target tokens, EOS included"}
    )
    bag_constrained: bool = field(
        default=True,
        metadata={
            "help": "action mask: only the source tokens not used yet (EOS once none is "
            "left); False: any non-special token and EOS"
        },
    )
    dev_size: int | float = field(
        default=0.1,
        metadata={"help": "validation split carved from unsplit text: a count or a fraction"},
    )
    test_size: int | float = field(
        default=0.1,
        metadata={"help": "test split carved from unsplit text: a count or a fraction"},
    )
    min_words: int = field(
        default=2,
        metadata={"help": "sentences with fewer words are dropped (after splitting)"},
    )
    max_words: int | None = field(
        default=None,
        metadata={
            "help": "sentences with more words are dropped (after splitting); None: no limit"
        },
    )
    text_field: str = field(
        default="text", metadata={"help": "hub data: the column holding the sentence"}
    )
    tokenize: bool = field(
        default=False,
        metadata={
            "help": "split words and punctuation with a simple regex (for raw text; the "
            "shared data sets are already tokenised)"
        },
    )
    html_unescape: bool = field(
        default=False,
        metadata={"help": "turn HTML entities (&apos; &quot; in OpenNMT data) into characters"},
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("dev_size", "test_size"):
            resolve_size(getattr(self, name), 100, name)  # validates the value's form
        if not isinstance(self.min_words, int) or self.min_words < 0:
            raise SeqilError(f"min_words must be an int >= 0, got {self.min_words!r}")
        if self.max_words is not None and (
            not isinstance(self.max_words, int) or self.max_words < max(1, self.min_words)
        ):
            raise SeqilError(
                f"max_words must be None or an int >= max(1, min_words), got {self.max_words!r}"
            )


class DescrambleTask(Task):
    """Word descrambling; see the module docstring."""

    name = "descramble"
    oracle_name = "kendall_tau"
    default_reward = "neg_oracle_loss"
    metric_names = ("bleu", "kendall_tau", "exact_match")
    Options = DescrambleOptions
    split_suffixes = (".txt", ".text", ".tok", "")
    options: DescrambleOptions

    # ------------------------------------------------------------------ building examples
    def _words(self, sentence: str) -> list[str]:
        if self.options.html_unescape:
            sentence = html.unescape(sentence)
        return word_tokenize(sentence) if self.options.tokenize else sentence.split()

    def _examples(self, sentences: Iterable[str]) -> datasets.Dataset:
        """The common layout for sentences of one split, after the length filters."""
        low, high = self.options.min_words, self.options.max_words
        sources, targets = [], []
        for sentence in sentences:
            words = self._words(sentence)
            if len(words) < low or (high is not None and len(words) > high) or not words:
                continue
            targets.append(" ".join(words))
            sources.append(" ".join(scramble(words, self.options.seed)))
        return make_dataset(
            {"source": sources, "target": targets, "references": [[t] for t in targets]}
        )

    def _carve(self, sentences: list[str], split: str) -> list[str]:
        indices = carve_splits(
            len(sentences), self.options.dev_size, self.options.test_size, self.options.seed
        )[split]
        return [sentences[i] for i in indices]

    # ------------------------------------------------------------------ loaders
    def _load_default(self, split: str) -> datasets.Dataset:
        """Sentences of CPython's documentation (``pydoc_data.topics``), carved into splits."""
        return self._examples(self._carve(list(pydoc_sentences()), split))

    def _load_local(self, paths: list[Path], split: str, encoding: str) -> datasets.Dataset:
        if len(paths) == 1 and paths[0].is_dir():
            directory = paths[0]
            present = split_files(directory, self.split_suffixes)
            if "train" in present:
                complete = {"validation", "test"} <= set(present)
                if split in present and (split != "train" or complete):
                    return self._examples(self._read(present[split], encoding))
                # A split without a file of its own is carved out of the training file, and
                # training keeps the rest (so no sentence is in two splits).
                pool = self._read(present["train"], encoding)
                return self._examples(self._carve_from_train(pool, split, set(present)))
            files = self._text_files(directory)
        else:
            files = []
            for path in paths:
                files.extend(self._text_files(path) if path.is_dir() else [path])
        sentences: list[str] = []
        for file in files:
            sentences.extend(self._read(file, encoding))
        return self._examples(self._carve(sentences, split))

    def _carve_from_train(self, pool: list[str], split: str, present: set[str]) -> list[str]:
        dev = self.options.dev_size if "validation" not in present else 0
        test = self.options.test_size if "test" not in present else 0
        indices = carve_splits(len(pool), dev, test, self.options.seed)[split]
        return [pool[i] for i in indices]

    @staticmethod
    def _read(path: Path, encoding: str) -> list[str]:
        return [text for _, text in read_sentences(path, encoding)]

    @staticmethod
    def _text_files(directory: Path) -> list[Path]:
        """The sentence files of a directory without split files, in name order."""
        files = []
        for path in sorted(directory.iterdir()):
            name = path.name.lower()
            if not path.is_file() or name.startswith("."):
                continue
            if name.startswith(_NOT_DATA_PREFIXES) or name.endswith(_NOT_DATA_SUFFIXES):
                continue
            files.append(path)
        if not files:
            raise SeqilError(f"{directory}: no text files (one sentence per line) in it")
        return files

    def _load_hub(self, name: str, split: str, **kwargs: Any) -> datasets.Dataset:
        # Many text corpora on the hub have only a train split: load every split and carve
        # the missing ones out of train, as for a local directory with only train.txt.
        splits = self._load_hub_split(name, None, **kwargs)
        complete = {"validation", "test"} <= set(splits)
        if split in splits and (split != "train" or complete):
            return self.convert_hub_dataset(splits[split], name)
        if "train" not in splits:
            raise SeqilError(
                f"hub data set {name!r} has no split {split!r} and no train split to carve it "
                f"from (splits: {sorted(splits)})"
            )
        text = self._hub_texts(splits["train"], name)
        present = {s for s in splits if s in ("train", "validation", "test")}
        return self._examples(self._carve_from_train(text, split, present))

    def _hub_texts(self, dataset: datasets.Dataset, name: str | None) -> list[str]:
        field_name = self.options.text_field
        if field_name not in dataset.column_names:
            raise SeqilError(
                f"{name or 'hub data'}: no column {field_name!r} (columns: "
                f"{dataset.column_names}); set the text_field option"
            )
        out = []
        for index, text in enumerate(dataset[field_name], start=1):
            if not isinstance(text, str):
                raise SeqilError(
                    f"{name or 'hub data'}, row {index}: {field_name!r} is "
                    f"{type(text).__name__}, expected a string"
                )
            if text.strip():
                out.append(text.strip())
        return out

    def convert_hub_dataset(
        self, dataset: datasets.Dataset, name: str | None = None
    ) -> datasets.Dataset:
        """A hub split with a ``text_field`` column of sentences -> the common layout."""
        return self._examples(self._hub_texts(dataset, name))

    # ------------------------------------------------------------------ tokenizer & encoding
    def training_texts(self, dataset: datasets.Dataset) -> Iterable[str]:
        """Targets only: a source is a permutation of its target, so adding it would only
        double every word count (and change what ``min_frequency`` means)."""
        self._require_columns(dataset, ("target",))
        return dataset["target"]

    def _row_problem(self, source: str, target: str) -> str | None:
        if sorted(source.split()) != sorted(target.split()):
            return "its source is not a reordering of its target's words"
        return None

    def _encode_batch(self, batch: dict[str, list], tokenizer: Any) -> dict[str, list]:
        # Plain truncation would cut the source (a permutation) and the target at different
        # words and break the bag. Keep the target's first `keep` tokens instead and, from the
        # source, exactly those tokens in their scrambled order.
        keep = min(self.max_source_length, self.max_target_length) - 1
        eos = tokenizer.eos_token_id
        sources = tokenizer(batch["source"])["input_ids"]
        targets = tokenizer(text_target=batch["target"])["input_ids"]
        input_ids, labels = [], []
        for source, target in zip(sources, targets, strict=True):
            if len(target) - 1 > keep or len(source) - 1 > keep:
                self._note_cut(1)
                target = target[:-1][:keep]
                budget = Counter(target)
                trimmed = []
                for token in source[:-1]:
                    if budget[token] > 0:
                        budget[token] -= 1
                        trimmed.append(token)
                source = trimmed + [eos]
                target = target + [eos]
            input_ids.append(source)
            labels.append(target)
        return {
            "input_ids": input_ids,
            "attention_mask": [[1] * len(ids) for ids in input_ids],
            "labels": labels,
        }

    def token_scores(
        self, outputs: Sequence[Sequence[int]], references: Sequence[Sequence[int]]
    ) -> dict[str, list[float]]:
        """``token_kendall_tau``: Kendall's τ of the token order against the encoded
        reference. The text metric ``kendall_tau`` counts every ``<unk>`` and every word cut
        by truncation as misplaced; on token ids only the ordering the policy chose counts
        (for bag-constrained outputs, τ = 1 − 4·D / (n(n − 1)) with D the oracle loss)."""
        from seqil.metrics.ordering import kendall_tau

        return {
            "token_kendall_tau": [
                kendall_tau(list(o), list(r)) for o, r in zip(outputs, references, strict=True)
            ]
        }

    def action_candidates(
        self, input_ids: torch.Tensor, tokenizer: Any = None
    ) -> torch.Tensor | None:
        if not self.options.bag_constrained:
            return None
        import torch

        tokenizer = self._tok(tokenizer)
        pad, eos = int(tokenizer.pad_token_id), int(tokenizer.eos_token_id)
        input_ids = torch.as_tensor(input_ids).long()
        ids = torch.cat([input_ids, torch.full_like(input_ids[:, :1], eos)], dim=1)
        ids, _ = ids.sort(dim=1)
        repeat = torch.zeros_like(ids, dtype=torch.bool)
        repeat[:, 1:] = ids[:, 1:] == ids[:, :-1]
        return ids.masked_fill(repeat, pad)

    def _candidate_step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        candidates: torch.Tensor,
        tokenizer: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not self.options.bag_constrained:
            return super()._candidate_step_mask(input_ids, prefix, length, candidates, tokenizer)
        pad, eos = tokenizer.pad_token_id, tokenizer.eos_token_id
        # Remaining count of each candidate: its count in the source minus in the prefix.
        # [B, W, S] and [B, W, t] comparisons: W and t are sentence lengths, not V.
        left = (candidates[:, :, None] == input_ids[:, None, :]).sum(-1)
        if prefix.shape[1]:
            left = left - (candidates[:, :, None] == prefix[:, None, :]).sum(-1)
        allowed = (left > 0) & (candidates != pad) & (candidates != eos)
        empty = ~allowed.any(dim=1)
        return allowed, empty, empty

    def _step_mask(
        self,
        input_ids: torch.Tensor,
        prefix: torch.Tensor,
        length: torch.Tensor,
        tokenizer: Any,
        vocab: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        import torch

        batch = input_ids.shape[0]
        pad, eos = tokenizer.pad_token_id, tokenizer.eos_token_id
        if not self.options.bag_constrained:
            row = self._cached_row(
                "descramble-open",
                tokenizer,
                vocab,
                input_ids.device,
                lambda: (
                    ~self._ids_row(tokenizer.all_special_ids, vocab)
                    & (torch.arange(vocab) < len(tokenizer))
                ),
            )
            allowed = row.expand(batch, vocab).clone()
            always = torch.ones(batch, dtype=torch.bool, device=input_ids.device)
            return allowed, always, ~always
        # Remaining bag = counts of the source tokens minus counts of the prefix tokens.
        counts = torch.zeros(batch, vocab, dtype=torch.long, device=input_ids.device)
        counts.scatter_add_(1, input_ids, torch.ones_like(input_ids))
        if prefix.shape[1]:
            counts.scatter_add_(1, prefix, -torch.ones_like(prefix))
        counts[:, pad] = 0
        counts[:, eos] = 0
        allowed = counts > 0
        empty = ~allowed.any(dim=1)
        return allowed, empty, empty
