"""The local readers: CoNLL, text, JSONL / JSON, CSV; deterministic splits; paths."""

from __future__ import annotations

from pathlib import Path

import pytest

from seqil.errors import DataFormatError, SeqilError
from seqil.paths import as_local_paths, looks_like_path
from seqil.tasks.io import (
    carve_splits,
    read_conll,
    read_csv_records,
    read_json_records,
    read_sentences,
    resolve_size,
)


def write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def test_conll_columns_separators_docstart_and_blank_lines(tmp_path: Path) -> None:
    path = write(
        tmp_path / "a.conll",
        "-DOCSTART- -X- -X- O\n\n"
        "EU NNP B-NP B-ORG\nrejects VBZ B-VP O\n\t\n"  # 4 columns; a tab-only line is blank
        "Peter\tB-PER\nBlackburn\tI-PER\n"  # tabs, 2 columns
        "\n\n"
        "x O\n",
    )
    sentences = read_conll(path)
    assert [s.words for s in sentences] == [["EU", "rejects"], ["Peter", "Blackburn"], ["x"]]
    assert [s.tags for s in sentences] == [["B-ORG", "O"], ["B-PER", "I-PER"], ["O"]]
    assert sentences[1].lines == [6, 7]


def test_conll_one_column_names_file_and_line(tmp_path: Path) -> None:
    path = write(tmp_path / "bad.conll", "a O\nb O\n\nlonely\n")
    with pytest.raises(DataFormatError) as info:
        read_conll(path)
    message = str(info.value)
    assert str(path) in message and "line 4" in message and "one column" in message
    assert info.value.where == "line 4"


def test_encoding_error_names_the_line(tmp_path: Path) -> None:
    path = write(tmp_path / "latin.txt", "fine\ncaf\xe9\n".encode("latin-1"))
    with pytest.raises(DataFormatError, match=r"latin\.txt, line 2: not valid utf-8"):
        read_sentences(path)
    assert read_sentences(path, encoding="latin-1")[1] == (2, "café")


def test_sentences_skip_blank_lines_and_reject_empty_files(tmp_path: Path) -> None:
    path = write(tmp_path / "s.txt", "\ufeffone two\n   \n\nthree four  \r\n")
    assert read_sentences(path) == [(1, "one two"), (4, "three four")]
    empty = write(tmp_path / "empty.txt", "\n  \n")
    with pytest.raises(DataFormatError, match=r"empty\.txt: no sentences"):
        read_sentences(empty)


def test_jsonl_rows_lines_and_errors(tmp_path: Path) -> None:
    path = write(tmp_path / "d.jsonl", '{"a": 1}\n\n{"a": 2}\n{oops\n')
    records = read_json_records(path)
    assert next(records) == ("row 1 (line 1)", {"a": 1})
    assert next(records) == ("row 2 (line 3)", {"a": 2})
    with pytest.raises(DataFormatError, match=r"d\.jsonl, row 3 \(line 4\): invalid JSON"):
        next(records)
    array = write(tmp_path / "d.json", '[{"a": 1},\n {"a": 2}]')
    assert [where for where, _ in read_json_records(array)] == ["row 1", "row 2"]


def test_csv_rows_and_multiline_cells(tmp_path: Path) -> None:
    path = write(tmp_path / "d.csv", 'doc,sum\n"two\nlines",s1\n\nthird,s3\n')
    rows = list(read_csv_records(path))
    assert rows == [
        ("row 1 (line 2)", {"doc": "two\nlines", "sum": "s1"}),
        ("row 2 (line 5)", {"doc": "third", "sum": "s3"}),
    ]
    tsv = write(tmp_path / "d.tsv", "doc\tsum\na\tb\n")
    assert list(read_csv_records(tsv)) == [("row 1 (line 2)", {"doc": "a", "sum": "b"})]
    bad = write(tmp_path / "bad.csv", "doc,sum\na,b,c\n")
    with pytest.raises(DataFormatError, match=r"bad\.csv, row 1 \(line 2\): 3 cells"):
        list(read_csv_records(bad))


def test_carve_splits_is_deterministic_disjoint_and_ordered() -> None:
    first = carve_splits(100, 0.1, 20, seed=0)
    assert first == carve_splits(100, 0.1, 20, seed=0)
    assert {k: len(v) for k, v in first.items()} == {"train": 70, "validation": 10, "test": 20}
    assert sorted(sum(first.values(), [])) == list(range(100))
    assert all(v == sorted(v) for v in first.values())
    assert carve_splits(100, 0.1, 20, seed=1) != first
    with pytest.raises(SeqilError, match="non-empty training split"):
        carve_splits(10, 5, 5, seed=0)


def test_resolve_size() -> None:
    assert resolve_size(0.1, 1066, "x") == 107
    assert resolve_size(1000, 5, "x") == 1000 and resolve_size(3.0, 5, "x") == 3
    for bad in (-1, 1.5, "10", True):
        with pytest.raises(SeqilError):
            resolve_size(bad, 10, "x")


def test_paths_and_hub_names(tmp_path: Path) -> None:
    assert not looks_like_path("wnut_17") and not looks_like_path("allenai/scitldr")
    for path in ("./x", "/abs/x", "~/x", "a/b/c", "train.conll", "c:\\data"):
        assert looks_like_path(path)
    assert as_local_paths("wnut_17") is None
    assert as_local_paths(tmp_path) == [tmp_path]
    with pytest.raises(SeqilError, match="no such file"):
        as_local_paths([tmp_path, tmp_path / "missing.txt"])
    with pytest.raises(SeqilError, match="empty list"):
        as_local_paths([])


def test_conll_columns_are_not_read_as_sentences(tmp_path: Path) -> None:
    """`seqil data --task descramble --data <a CoNLL folder>` used to make every `word\tO`
    row a two-word sentence."""
    conll = write(
        tmp_path / "train.conll",
        "-DOCSTART-\tO\n\nParis\tB-LOC\nis\tO\nlovely\tO\n\nJohn\tB-PER\nSmith\tI-PER\n",
    )
    with pytest.raises(DataFormatError, match=r"train.conll, line 1: .* is a token / tag row"):
        read_sentences(conll)
    # Sentences that happen to end in a tag-like word, and short lines, stay sentences.
    text = write(tmp_path / "s.txt", "Paris is lovely .\nSay O\nWe met in B-Hall today .\n")
    assert [line for _, line in read_sentences(text)][1] == "Say O"


def test_a_conll_folder_for_descrambling_is_refused(tmp_path: Path) -> None:
    from seqil.tasks import get_task

    rows = "".join(f"word{i}\tO\nName{i}\tB-PER\n\n" for i in range(20))
    for split in ("train", "dev", "test"):
        write(tmp_path / f"{split}.conll", rows)
    with pytest.raises(DataFormatError, match="it is data for --task ner"):
        get_task("descramble").load(str(tmp_path), split="train")
