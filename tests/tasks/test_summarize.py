"""The summarize task: JSONL / CSV loaders and field options, the SciTLDR and other hub
layouts, the constructed default sample, the tokenizer and the action mask."""

from __future__ import annotations

import json

import datasets
import pytest
import torch

from seqil.errors import DataFormatError, SeqilError
from seqil.tasks import get_task
from seqil.tasks.builtin_data import pydoc_documents

SCITLDR_ROWS = [
    {
        "source": ["We study cats.", "Cats are great."],
        "target": ["Cats are studied.", "A study of cats."],
        "title": "Cats",
    },
    {"source": ["Dogs bark loudly."], "target": ["Dogs bark."], "title": "Dogs"},
]


def jsonl(rows: list[dict]) -> str:
    return "".join(json.dumps(r) + "\n" for r in rows)


def test_scitldr_layout_with_the_defaults(write) -> None:
    data = get_task("summarize").load(write("train.jsonl", jsonl(SCITLDR_ROWS)))
    assert data.column_names == ["source", "target", "references"]
    assert data[0]["source"] == "We study cats. Cats are great."
    assert data[0]["target"] == "Cats are studied."
    assert data[0]["references"] == ["Cats are studied.", "A study of cats."]
    assert data[1]["references"] == ["Dogs bark."]


def test_missing_field_names_file_and_row(write) -> None:
    rows = [{"document": "a b", "summary": "a"}, {"document": "c d"}]
    path = write("d.jsonl", "\n" + jsonl(rows))
    task = get_task("summarize", source_field="document", target_field="summary")
    with pytest.raises(DataFormatError) as info:
        task.load(path)
    message = str(info.value)
    assert f"{path}, row 2 (line 3)" in message and "missing field 'summary'" in message
    with pytest.raises(DataFormatError, match=r"row 1 \(line 2\): missing field 'source'"):
        get_task("summarize").load(path)


def test_bad_values(write) -> None:
    task = get_task("summarize")
    with pytest.raises(DataFormatError, match=r"row 1 \(line 1\): field 'target' is empty"):
        task.load(write("e.jsonl", jsonl([{"source": "x", "target": ["  "]}])))
    with pytest.raises(DataFormatError, match="field 'source' is int"):
        task.load(write("n.jsonl", jsonl([{"source": 3, "target": "x"}])))
    with pytest.raises(DataFormatError, match="expected an object"):
        task.load(write("l.jsonl", "[1, 2]\n"))
    with pytest.raises(DataFormatError, match="no rows"):
        task.load(write("z.jsonl", "\n"))


def test_csv_with_field_options_and_json_lists(write) -> None:
    path = write(
        "d.csv",
        'article,highlights\n"A long, long text.","[""One."", ""Two.""]"\nText two.,Sum two.\n',
    )
    task = get_task("summarize", source_field="article", target_field="highlights")
    data = task.load(path)
    assert data["source"] == ["A long, long text.", "Text two."]
    assert data["references"] == [["One.", "Two."], ["Sum two."]]
    with pytest.raises(DataFormatError, match=r"d\.csv, row 1 \(line 2\): missing field 'source'"):
        get_task("summarize").load(path)


def test_directory_of_split_files(write, tmp_path) -> None:
    write("s/train.jsonl", jsonl(SCITLDR_ROWS))
    write("s/dev.jsonl", jsonl(SCITLDR_ROWS[:1]))
    task = get_task("summarize")
    assert len(task.load(tmp_path / "s", split="validation")) == 1
    with pytest.raises(SeqilError, match="no file for split 'test'"):
        task.load(tmp_path / "s", split="test")


def test_hub_layouts(monkeypatch: pytest.MonkeyPatch) -> None:
    scitldr = datasets.Dataset.from_list(SCITLDR_ROWS)
    calls = []

    def fake(path, name=None, split=None, **kwargs):
        calls.append((path, name, split))
        return scitldr

    monkeypatch.setattr(datasets, "load_dataset", fake)
    data = get_task("summarize").load("allenai/scitldr", split="test")
    assert calls == [("allenai/scitldr", "Abstract", "test")]
    assert data[0]["references"] == ["Cats are studied.", "A study of cats."]
    xsum = datasets.Dataset.from_dict({"document": ["Doc one."], "summary": ["One."], "id": ["1"]})
    assert get_task("summarize").convert_hub_dataset(xsum, "some/xsum-like")["target"] == ["One."]
    odd = datasets.Dataset.from_dict({"body": ["Doc."], "tldr": ["D."]})
    with pytest.raises(SeqilError, match="source_field"):
        get_task("summarize").convert_hub_dataset(odd)
    named = get_task("summarize", source_field="body", target_field="tldr")
    assert named.convert_hub_dataset(odd)["target"] == ["D."]


def test_constructed_default() -> None:
    documents = pydoc_documents()
    assert len(documents) >= 200
    for document, lead in documents:
        assert document.startswith(lead) and len(document) > len(lead)
    task = get_task("summarize")
    parts = {s: task.load(split=s) for s in ("train", "validation", "test")}
    assert sum(len(p) for p in parts.values()) == len(documents)
    assert not set(parts["train"]["source"]) & set(parts["validation"]["source"])
    assert parts["test"]["source"] == get_task("summarize").load(split="test")["source"]


@pytest.fixture(scope="module")
def trained():
    task = get_task("summarize", max_source_length=32, max_target_length=12)
    train = task.load(split="train")
    return task, train, task.build_tokenizer(train)


def test_tokenizer_splits_punctuation(trained) -> None:
    task, _, tok = trained
    tokens = tok.convert_ids_to_tokens(tok("The statement, is executed.")["input_ids"])
    assert tokens == ["The", "statement", ",", "is", "executed", ".", "</s>"]
    lower = get_task("summarize", lowercase=True)
    ltok = lower.build_tokenizer(lower.load(split="train"))
    assert ltok.convert_ids_to_tokens(ltok("The")["input_ids"]) == ["the", "</s>"]


def test_encode_truncates_with_eos(trained) -> None:
    task, train, tok = trained
    encoded = task.encode(train, tok)
    assert max(len(r["input_ids"]) for r in encoded) == 32
    assert max(len(r["labels"]) for r in encoded) == 12
    assert all(r["input_ids"][-1] == r["labels"][-1] == tok.eos_token_id for r in encoded)


def test_mask(trained) -> None:
    task, _, tok = trained
    sources = torch.tensor([[5, 6, 1], [7, 1, 0]])
    mask = task.action_mask(sources, torch.tensor([[5], [0]]), tok)
    assert mask[:, 3:].all() and mask[:, tok.eos_token_id].all()
    assert not mask[:, tok.pad_token_id].any() and not mask[:, tok.unk_token_id].any()
    done = task.action_mask(sources, torch.tensor([[5, 1], [0, 0]]), tok)
    assert done[0].nonzero().flatten().tolist() == [tok.eos_token_id] and done[1, 3:].all()
    capped = task.action_mask(sources, torch.full((2, 11), 9), tok)  # 11 = max - 1
    assert (capped.nonzero()[:, 1] == tok.eos_token_id).all()


def test_oracle_and_metrics(trained) -> None:
    task, train, tok = trained
    oracle = task.oracle(tok)
    encoded = task.encode(train.select(range(10)), tok)
    predictions = []
    for row in encoded:
        reference = row["labels"][:-1]
        prefix: list[int] = []
        source = torch.tensor([row["input_ids"]])
        while True:
            optimal = oracle.optimal_actions(prefix, reference)
            mask = task.action_mask(source, torch.tensor([prefix], dtype=torch.long), tok)
            allowed = [a for a in optimal if mask[0, a]]
            assert allowed
            if min(allowed) == tok.eos_token_id:
                break
            prefix.append(min(allowed))
        predictions.append(task.decode(prefix, tok))
    references = [[task.decode(r["labels"], tok)] for r in encoded]
    scores = task.compute_metrics(predictions, references)
    assert {"rouge1", "rouge2", "rougeL", "rougeLsum"} <= set(scores)
    assert scores["rougeL"] == pytest.approx(1.0)


def test_bpe_tokenizer_round_trip(tmp_path) -> None:
    task = get_task("summarize")
    train = task.load(split="train")
    tok = task.build_tokenizer(train, kind="bpe", vocab_size=1500)
    text = train[0]["target"]
    ids = tok(text)["input_ids"]
    assert "▁" not in tok.convert_ids_to_tokens(ids)  # no stray word-boundary pieces
    assert task.decode(ids, tok).replace(" ", "") == text.replace(" ", "")
    tok.save_pretrained(tmp_path)
    from seqil.models import load_tokenizer

    assert load_tokenizer(tmp_path)(text)["input_ids"] == ids
