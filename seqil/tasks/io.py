"""Readers for the local data formats (docs/design.md §6.2) and the split conventions.

Every reader reports malformed input as :class:`seqil.errors.DataFormatError` naming the file
and the line (or row) and what was expected; the task modules turn what they read into
``datasets.Dataset`` objects. Files are decoded line by line so that even an encoding error
names its line.
"""

from __future__ import annotations

import csv
import io
import json
import random
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from seqil.errors import DataFormatError, SeqilError, UnknownNameError
from seqil.paths import PathLike

# ---------------------------------------------------------------------------- splits

SPLITS = ("train", "validation", "test")
SPLIT_ALIASES: dict[str, str] = {
    "train": "train",
    "training": "train",
    "validation": "validation",
    "valid": "validation",
    "val": "validation",
    "dev": "validation",
    "development": "validation",
    "test": "test",
    "testing": "test",
}
# File stems that hold a split inside a data directory, in order of preference.
SPLIT_FILE_STEMS: dict[str, tuple[str, ...]] = {
    "train": ("train", "training"),
    "validation": ("dev", "validation", "valid", "val", "development"),
    "test": ("test", "testing"),
}
# CoNLL-2002 / 2003's own names put the split in the extension after a language prefix
# (``eng.train``, ``eng.testa``, ``eng.testb``; ``deu.*``, ``esp.*``, ``ned.*``): testa is the
# development set and testb the test set. Tried after the stems above.
SPLIT_FILE_EXTENSIONS: dict[str, tuple[str, ...]] = {
    "train": ("train",),
    "validation": ("testa",),
    "test": ("testb",),
}


def normalize_split(split: str) -> str:
    """``train`` / ``validation`` / ``test`` for any accepted alias (``dev``, ``valid`` …)."""
    key = str(split).strip().lower()
    if key not in SPLIT_ALIASES:
        raise UnknownNameError("split", split, SPLIT_ALIASES)
    return SPLIT_ALIASES[key]


def find_split_file(directory: Path, split: str, suffixes: Sequence[str]) -> Path | None:
    """The file holding ``split`` in ``directory`` (``dev.conll``, ``train.jsonl`` …), if any.

    Names are compared case-insensitively: first ``<stem><suffix>`` for the stems of
    :data:`SPLIT_FILE_STEMS`, then CoNLL-2003's ``<prefix>.<ext><suffix>`` (``eng.train``,
    ``eng.testa`` = validation, ``eng.testb`` = test; :data:`SPLIT_FILE_EXTENSIONS`).

    Raises:
        SeqilError: several CoNLL-2003-style files match (``eng.train`` and ``deu.train``).
    """
    by_name = {p.name.lower(): p for p in directory.iterdir() if p.is_file()}
    for stem in SPLIT_FILE_STEMS[split]:
        for suffix in suffixes:
            hit = by_name.get(f"{stem}{suffix}")
            if hit is not None:
                return hit
    for extension in SPLIT_FILE_EXTENSIONS[split]:
        for suffix in suffixes:
            ending = f".{extension}{suffix}"
            hits = sorted(
                path
                for name, path in by_name.items()
                if name.endswith(ending) and len(name) > len(ending)
            )
            if len(hits) > 1:
                raise SeqilError(
                    f"{directory}: several files for split {split!r} "
                    f"({', '.join(p.name for p in hits)}); keep one language's files per folder"
                )
            if hits:
                return hits[0]
    return None


def split_files(directory: Path, suffixes: Sequence[str]) -> dict[str, Path]:
    """Every split file present in ``directory``: split name -> path."""
    found = {}
    for split in SPLITS:
        hit = find_split_file(directory, split, suffixes)
        if hit is not None:
            found[split] = hit
    return found


def require_split_file(directory: Path, split: str, suffixes: Sequence[str]) -> Path:
    hit = find_split_file(directory, split, suffixes)
    if hit is None:
        names = [f"{s}{x}" for s in SPLIT_FILE_STEMS[split] for x in suffixes[:2]]
        names += [f"*.{e}" for e in SPLIT_FILE_EXTENSIONS[split]]
        raise SeqilError(
            f"{directory}: no file for split {split!r} (looked for {', '.join(names)} …)"
        )
    return hit


# ---------------------------------------------------------------------------- deterministic split


def resolve_size(size: int | float, total: int, name: str) -> int:
    """A split size given as a count (int >= 0) or a fraction (0 <= float < 1) of ``total``."""
    if isinstance(size, bool) or not isinstance(size, (int, float)):
        raise SeqilError(f"{name} must be a count or a fraction, got {size!r}")
    if isinstance(size, float):
        if 0.0 <= size < 1.0:
            return int(round(size * total))
        if size.is_integer() and size >= 1:
            return int(size)
        raise SeqilError(f"{name} must be a count >= 0 or a fraction in [0, 1), got {size}")
    if size < 0:
        raise SeqilError(f"{name} must be >= 0, got {size}")
    return size


def carve_splits(
    total: int, dev_size: int | float, test_size: int | float, seed: int
) -> dict[str, list[int]]:
    """Deterministic train / validation / test indices of ``total`` items.

    A seeded permutation (``random.Random(seed)``: the same in every process) picks the test
    items first, then the validation items; each split keeps the items' original order, so a
    split reads like the file. Raises SeqilError when nothing would be left for training.
    """
    n_test = resolve_size(test_size, total, "test_size")
    n_dev = resolve_size(dev_size, total, "dev_size")
    if n_test + n_dev >= total:
        raise SeqilError(
            f"cannot split {total} sentences into test_size={test_size} ({n_test}), "
            f"dev_size={dev_size} ({n_dev}) and a non-empty training split"
        )
    order = list(range(total))
    random.Random(seed).shuffle(order)
    return {
        "test": sorted(order[:n_test]),
        "validation": sorted(order[n_test : n_test + n_dev]),
        "train": sorted(order[n_test + n_dev :]),
    }


# ---------------------------------------------------------------------------- raw lines


def read_lines(path: PathLike, encoding: str = "utf-8") -> Iterator[tuple[int, str]]:
    """``(line number, text)`` for every line of ``path``, without the line ending."""
    path = Path(path)
    if not path.is_file():
        raise SeqilError(f"{path}: no such file")
    with path.open("rb") as handle:
        for number, raw in enumerate(handle, start=1):
            try:
                text = raw.decode(encoding)
            except UnicodeDecodeError as error:
                raise DataFormatError(
                    str(path), f"line {number}", f"not valid {encoding} text ({error.reason})"
                ) from None
            if number == 1:
                text = text.lstrip("\ufeff")  # a UTF-8 byte-order mark is not data
            yield number, text.rstrip("\r\n")


# ---------------------------------------------------------------------------- CoNLL


@dataclass
class ConllSentence:
    """One sentence of a CoNLL file: words, their (raw) tags, and each token's line number."""

    words: list[str] = field(default_factory=list)
    tags: list[str] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)


def read_conll(path: PathLike, encoding: str = "utf-8") -> list[ConllSentence]:
    """Sentences of a CoNLL file: one token per line, the token first and the tag last.

    Columns are separated by spaces or tabs (2, 4 or any number >= 2); a blank (or
    whitespace-only) line ends a sentence; ``-DOCSTART-`` lines are document markers and are
    skipped (they also end a sentence). A line with one column raises DataFormatError.
    """
    sentences: list[ConllSentence] = []
    current = ConllSentence()
    for number, line in read_lines(path, encoding):
        columns = line.split()
        if not columns or columns[0] == "-DOCSTART-":
            if current.words:
                sentences.append(current)
                current = ConllSentence()
            continue
        if len(columns) < 2:
            raise DataFormatError(
                str(path),
                f"line {number}",
                f"expected a token and a tag separated by spaces or tabs, found one column "
                f"{line.strip()!r}",
            )
        current.words.append(columns[0])
        current.tags.append(columns[-1])
        current.lines.append(number)
    if current.words:
        sentences.append(current)
    return sentences


# ---------------------------------------------------------------------------- text


def read_sentences(path: PathLike, encoding: str = "utf-8") -> list[tuple[int, str]]:
    """``(line number, sentence)`` for every non-empty line of a one-sentence-per-line file.

    Lines that are empty after stripping are skipped; a file with no sentence at all raises
    DataFormatError (an empty file is almost always a mistake: a wrong path or a failed
    download).
    """
    out = [(n, line.strip()) for n, line in read_lines(path, encoding) if line.strip()]
    if not out:
        raise DataFormatError(str(path), None, "no sentences: every line is empty")
    _refuse_token_columns(path, out)
    return out


# A CoNLL line's last column: O, or a B- / I- / E- / S- / L- / U- tag.
_TAG = re.compile(r"^(O|[BIESLU]-\S+)$")


def _refuse_token_columns(path: PathLike, lines: list[tuple[int, str]]) -> None:
    """Refuse a CoNLL file (token and tag columns) read as sentences: each ``word  O`` line
    would otherwise become a two-word "sentence" (a WNUT-17 folder gave 10,186 of them)."""
    head = lines[:200]
    tagged = [
        (n, text)
        for n, text in head
        if 2 <= len(text.split()) <= 4 and _TAG.match(text.split()[-1])
    ]
    if len(tagged) >= 3 and len(tagged) >= 0.9 * len(head):
        n, text = tagged[0]
        raise DataFormatError(
            str(path),
            f"line {n}",
            f"{text!r} is a token / tag row of CoNLL named-entity data, not a sentence "
            "(this task reads one sentence per line); it is data for --task ner",
        )


# ---------------------------------------------------------------------------- JSON / CSV


def read_json_records(path: PathLike, encoding: str = "utf-8") -> Iterator[tuple[str, Any]]:
    """``(where, record)`` for each record of a JSONL file (or a JSON array file).

    ``where`` is ``"row R (line N)"`` for JSONL (rows count the non-blank lines, which are
    skipped) and ``"row R"`` for a JSON array.
    """
    path = Path(path)
    lines = list(read_lines(path, encoding))
    first = next((text for _, text in lines if text.strip()), "")
    if path.suffix.lower() == ".json" and first.lstrip().startswith("["):
        text = "\n".join(t for _, t in lines)
        try:
            records = json.loads(text)
        except json.JSONDecodeError as error:
            raise DataFormatError(
                str(path), f"line {error.lineno}", f"invalid JSON: {error.msg}"
            ) from None
        if not isinstance(records, list):
            raise DataFormatError(str(path), None, "expected a JSON array of objects")
        for index, record in enumerate(records, start=1):
            yield f"row {index}", record
        return
    row = 0
    for number, text in lines:
        if not text.strip():
            continue
        row += 1
        where = f"row {row} (line {number})"
        try:
            record = json.loads(text)
        except json.JSONDecodeError as error:
            raise DataFormatError(
                str(path), where, f"invalid JSON ({error.msg}); expected one object per line"
            ) from None
        yield where, record


def read_csv_records(
    path: PathLike, encoding: str = "utf-8", delimiter: str | None = None
) -> Iterator[tuple[str, dict[str, str]]]:
    """``(where, row)`` for each data row of a CSV / TSV file with a header line.

    ``where`` is ``"row N (line M)"``: rows count from 1 after the header, M is the line the
    row starts on (quoted cells may span lines). The delimiter is a tab for ``.tsv`` files and
    a comma otherwise unless given.
    """
    path = Path(path)
    if delimiter is None:
        delimiter = "\t" if path.suffix.lower() == ".tsv" else ","
    text = "\n".join(line for _, line in read_lines(path, encoding))
    reader = csv.reader(io.StringIO(text), delimiter=delimiter)
    try:
        header = next(reader)
    except StopIteration:
        raise DataFormatError(str(path), None, "empty file: expected a header line") from None
    header = [h.strip() for h in header]
    row_number = 0
    start_line = reader.line_num + 1
    for cells in reader:
        where = f"row {row_number + 1} (line {start_line})"
        start_line = reader.line_num + 1
        if not cells or all(not c.strip() for c in cells):
            continue
        row_number += 1
        if len(cells) > len(header):
            raise DataFormatError(
                str(path), where, f"{len(cells)} cells but the header has {len(header)} columns"
            )
        yield where, dict(zip(header, cells, strict=False))
