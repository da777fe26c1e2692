"""The shared real data sets load with the counts their README states (skipped without them)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from seqil.tasks import get_task
from seqil.tasks.builtin_data import WNUT_LABELS
from seqil.tasks.ner import sort_labels


def test_wnut17_counts(data_dir: Path) -> None:
    task = get_task("ner")
    sizes = {s: len(task.load(data_dir / "wnut17", split=s)) for s in ("train", "dev", "test")}
    assert sizes == {"train": 3394, "dev": 1009, "test": 1287}
    assert task.label_names == sort_labels(WNUT_LABELS)


def test_wnut17_with_a_fixed_label_set(data_dir: Path) -> None:
    task = get_task("ner", label_names=list(WNUT_LABELS))
    data = task.load(data_dir / "wnut17", split="validation")
    assert data[0]["words"] and len(data[0]["words"]) == len(data[0]["tags"])


def test_scitldr_counts_and_references(data_dir: Path) -> None:
    task = get_task("summarize")
    parts = {s: task.load(data_dir / "scitldr_a", split=s) for s in ("train", "dev", "test")}
    assert {s: len(d) for s, d in parts.items()} == {"train": 1992, "dev": 619, "test": 618}
    assert all(len(r) == 1 for r in parts["train"]["references"])
    assert max(len(r) for r in parts["test"]["references"]) > 1  # several TLDRs per paper


def test_sentence_polarity_lines(data_dir: Path) -> None:
    task = get_task("descramble", min_words=0)
    folder = data_dir / "sentence_polarity"  # README.txt in it is not data
    total = sum(len(task.load(folder, split=s)) for s in ("train", "validation", "test"))
    assert total == 10662


def test_opennmt_english(data_dir: Path) -> None:
    task = get_task("descramble", min_words=0, html_unescape=True)
    parts = [task.load(data_dir / "opennmt_en", split=s) for s in ("train", "validation", "test")]
    assert sum(len(p) for p in parts) == 9999  # 10,000 lines, one of them empty
    assert all("&apos;" not in t for t in parts[0]["target"])


@pytest.mark.slow
def test_real_data_end_to_end(data_dir: Path) -> None:
    """Tokenizer, encoding and one masked expert step on every real set."""
    cases = [
        ("ner", data_dir / "wnut17", {}),
        ("summarize", data_dir / "scitldr_a", {}),
        ("descramble", data_dir / "sentence_polarity", {}),
        ("descramble", data_dir / "opennmt_en", {}),
    ]
    for name, path, options in cases:
        task = get_task(name, **options)
        train = task.load(path, split="train")
        tok = task.build_tokenizer(train, vocab_size=8000)
        encoded = task.encode(task.load(path, split="validation"), tok).with_format("torch")
        oracle = task.oracle(tok)
        for row in encoded.select(range(50)):
            source = row["input_ids"][None]
            reference = row["labels"][:-1].tolist()
            mask = task.action_mask(source, torch.zeros(1, 0, dtype=torch.long), tok)
            optimal = oracle.optimal_actions([], reference)
            # NER and descrambling masks always admit the expert; summarisation bans <unk>.
            if name != "summarize" or tok.unk_token_id not in optimal:
                assert any(mask[0, a] for a in optimal), (name, path)
