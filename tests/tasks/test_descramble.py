"""The descramble task: scrambling, text loaders and splits, hub text, the default corpus,
bag-preserving truncation and the bag-constrained action mask."""

from __future__ import annotations

import random
import subprocess
import sys
from collections import Counter

import datasets
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from seqil.errors import DataFormatError, SeqilError
from seqil.tasks import get_task
from seqil.tasks.builtin_data import pydoc_sentences
from seqil.tasks.descramble import scramble

SENTENCE = "the cat sat on the mat ."


# ---------------------------------------------------------------------------- scrambling
def test_scramble_is_fixed_across_processes() -> None:
    # A fixed expectation: the scramble must not depend on the process (no salted hash()).
    assert scramble(SENTENCE.split(), 0) == ["the", ".", "cat", "on", "the", "mat", "sat"]
    code = "from seqil.tasks.descramble import scramble; print(scramble('a b c d e'.split(), 7))"
    runs = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout
        for _ in range(2)
    }
    assert len(runs) == 1 and runs.pop().strip() == str(scramble("a b c d e".split(), 7))


@given(
    st.lists(st.sampled_from(["a", "b", "c", "the", "."]), min_size=0, max_size=9),
    st.integers(0, 50),
)
def test_scramble_is_a_different_permutation(words: list[str], seed: int) -> None:
    out = scramble(words, seed)
    assert Counter(out) == Counter(words)
    if len(set(words)) >= 2:
        assert out != words
    else:
        assert out == words
    assert scramble(words, seed) == out


# ---------------------------------------------------------------------------- loading
def test_text_file_split_is_deterministic_and_disjoint(write) -> None:
    lines = [f"sentence number {i} here" for i in range(50)]
    path = write("s.txt", "\n".join(lines) + "\n\n")
    task = get_task("descramble", dev_size=5, test_size=0.2)
    splits = {s: task.load(path, split=s) for s in ("train", "validation", "test")}
    assert {s: len(d) for s, d in splits.items()} == {"train": 35, "validation": 5, "test": 10}
    targets = [t for d in splits.values() for t in d["target"]]
    assert sorted(targets) == sorted(lines)
    assert task.load(path, split="test")["target"] == splits["test"]["target"]
    row = splits["train"][0]
    assert row["references"] == [row["target"]] and row["source"] != row["target"]
    assert sorted(row["source"].split()) == sorted(row["target"].split())


def test_directory_without_split_files_skips_readme(write, tmp_path) -> None:
    write("pol/rt-polarity.pos", "\n".join(f"good film {i}" for i in range(10)))
    write("pol/rt-polarity.neg", "\n".join(f"bad film {i}" for i in range(10)))
    write("pol/README.txt", "Sentence Polarity Dataset\nnot data at all\n")
    task = get_task("descramble")
    total = sum(len(task.load(tmp_path / "pol", split=s)) for s in ("train", "dev", "test"))
    assert total == 20
    files = [tmp_path / "pol" / "rt-polarity.pos", tmp_path / "pol" / "rt-polarity.neg"]
    listed = sum(len(task.load(files, split=s)) for s in ("train", "dev", "test"))
    assert listed == 20


def test_directory_with_split_files(write, tmp_path) -> None:
    write("full/train.txt", "a b c\nd e f\n")
    write("full/valid.txt", "g h\n")
    write("full/test.txt", "i j\nk l\n")
    task = get_task("descramble")
    assert task.load(tmp_path / "full", split="dev")["target"] == ["g h"]
    assert len(task.load(tmp_path / "full", split="train")) == 2
    # Only train.txt: the other splits are carved out of it and train keeps the rest.
    write("only/train.txt", "\n".join(f"w{i} x{i}" for i in range(30)))
    parts = {
        s: list(task.load(tmp_path / "only", split=s)["target"]) for s in ("train", "dev", "test")
    }
    assert [len(p) for p in parts.values()] == [24, 3, 3]
    assert len(set(sum(parts.values(), []))) == 30


def test_length_filters_and_options(write) -> None:
    path = write("s.txt", "one\ntwo words\nthree words here\n" + "x y z w v u\n" * 17)
    task = get_task("descramble", min_words=3, max_words=5, dev_size=0, test_size=0)
    assert task.load(path)["target"] == ["three words here"]
    raw = write("raw.txt", "Don&apos;t stop, it works.\n" * 3)
    tok = get_task("descramble", tokenize=True, html_unescape=True, dev_size=0, test_size=0)
    assert tok.load(raw)[0]["target"] == "Don't stop , it works ."
    kept = get_task("descramble", dev_size=0, test_size=0).load(raw)[0]["target"]
    assert kept == "Don&apos;t stop, it works."


def test_empty_file_is_an_error(write) -> None:
    path = write("empty.txt", "\n \n")
    with pytest.raises(DataFormatError, match=r"empty\.txt: no sentences"):
        get_task("descramble").load(path)


def test_hub_text_field_and_carving(monkeypatch: pytest.MonkeyPatch) -> None:
    train = datasets.Dataset.from_dict(
        {"sentence": [f"word{i} other{i} more" for i in range(20)], "label": [0] * 20}
    )
    monkeypatch.setattr(datasets, "load_dataset", lambda *a, **k: datasets.DatasetDict(train=train))
    with pytest.raises(SeqilError, match="text_field"):
        get_task("descramble").load("some/corpus")
    task = get_task("descramble", text_field="sentence")
    sizes = [len(task.load("some/corpus", split=s)) for s in ("train", "validation", "test")]
    assert sizes == [16, 2, 2]
    converted = task.convert_hub_dataset(train.select(range(3)), "some/corpus")
    assert converted["target"] == ["word0 other0 more", "word1 other1 more", "word2 other2 more"]


def test_default_corpus() -> None:
    sentences = pydoc_sentences()
    assert len(sentences) >= 300 and len(set(sentences)) == len(sentences)
    assert all(4 <= len(s.split()) <= 16 for s in sentences)
    assert all(not any(c in s for c in '_=[]{}"') for s in sentences)  # no code, no quotes
    task = get_task("descramble")
    parts = {s: task.load(split=s) for s in ("train", "validation", "test")}
    sizes = {s: len(d) for s, d in parts.items()}
    assert sum(sizes.values()) == len(sentences)
    assert abs(sizes["test"] - round(0.1 * len(sentences))) <= 1
    assert not set(parts["train"]["target"]) & set(parts["test"]["target"])


# ---------------------------------------------------------------------------- encoding & mask
@pytest.fixture(scope="module")
def trained():
    task = get_task("descramble", max_source_length=6, max_target_length=10)
    train = task.load(split="train")
    return task, train, task.build_tokenizer(train)


def test_truncation_keeps_the_bag(trained) -> None:
    task, train, tok = trained
    encoded = task.encode(train, tok)
    assert any(len(r["target"].split()) > 5 for r in train)
    for row in encoded:
        assert len(row["input_ids"]) <= 6 and len(row["labels"]) <= 6
        assert Counter(row["input_ids"]) == Counter(row["labels"])
        assert row["labels"][-1] == tok.eos_token_id
        assert row["attention_mask"] == [1] * len(row["input_ids"])
    cut = next(r for r in encoded if len(r["target"].split()) > 5)
    assert task.decode(cut["labels"], tok).split() == cut["target"].split()[:5]


def test_bag_mask(trained) -> None:
    task, _, tok = trained
    eos, pad = tok.eos_token_id, tok.pad_token_id
    a, b, c = (tok.convert_tokens_to_ids(w) for w in ("The", "is", "."))
    sources = torch.tensor([[a, b, a, eos], [c, eos, pad, pad]])
    mask = task.action_mask(sources, torch.tensor([[a, pad], [pad, pad]]), tok)
    assert mask[0].nonzero().flatten().tolist() == sorted([a, b])  # one "The" left
    assert mask[1].nonzero().flatten().tolist() == [c]
    mask = task.action_mask(sources, torch.tensor([[a, a], [c, pad]]), tok)
    assert mask[0].nonzero().flatten().tolist() == [b]
    assert mask[1].nonzero().flatten().tolist() == [eos]  # bag empty: only EOS
    mask = task.action_mask(sources, torch.tensor([[a, a, b], [c, eos, pad]]), tok)
    assert mask[:, eos].all() and (mask.sum(1) == 1).all()


def test_open_mask_and_length_cap() -> None:
    task = get_task("descramble", bag_constrained=False, max_target_length=3)
    tok = task.build_tokenizer(task.load(split="train"))
    sources = torch.tensor([[5, 6, 1]])
    mask = task.action_mask(sources, torch.tensor([[7]]), tok)
    assert mask[0, 3:].all() and mask[0, tok.eos_token_id] and not mask[0, [0, 2]].any()
    capped = task.action_mask(sources, torch.tensor([[7, 8]]), tok)  # 2 = max_target_length - 1
    assert capped[0].nonzero().flatten().tolist() == [tok.eos_token_id]


def test_mask_allows_the_oracle_and_metrics_work(trained) -> None:
    """Roll out π* under the mask (mostly from a wrong first token); score what it produced.

    The roll-out is optimal from its (wrong) start state, so its oracle loss is V* there,
    and the metrics must see that output, not the reference (they used to score the
    reference against itself).
    """
    task, train, tok = trained
    oracle = task.oracle(tok)
    encoded = task.encode(train.select(range(15)), tok)
    predictions, references, expected_tau, exact = [], [], [], []
    for index, row in enumerate(encoded):
        source = torch.tensor([row["input_ids"]])
        reference = row["labels"][:-1]
        # Most roll-outs start from a wrong token; every third one from the empty prefix.
        prefix = [reference[-1]] if len(reference) > 1 and index % 3 else []
        start = list(prefix)
        while True:
            mask = task.action_mask(source, torch.tensor([prefix], dtype=torch.long), tok)
            optimal = oracle.optimal_actions(prefix, reference)
            assert any(mask[0, a] for a in optimal)
            action = min(a for a in optimal if mask[0, a])
            if action == tok.eos_token_id:
                break
            prefix.append(action)
        assert Counter(prefix) == Counter(reference)
        # Following π* from the start state reaches V*(start) = min_a Q*(start, a).
        value = oracle.state_costs(start, reference).min_cost()
        assert oracle.loss(prefix, reference) == pytest.approx(value)
        n = len(reference)
        # A permutation of the bag: τ = 1 − 4·D / (n(n − 1)), D = the oracle loss.
        tau = 1 - 4 * oracle.loss(prefix, reference) / (n * (n - 1)) if n > 1 else 1.0
        expected_tau.append(tau)
        exact.append(prefix == reference)
        predictions.append(task.decode(prefix, tok))
        references.append([task.decode(row["labels"], tok)])
    # Only the roll-outs from the empty prefix are exact: the metrics see real errors.
    assert sum(exact) == len(range(0, len(encoded), 3))
    scores = task.compute_metrics(predictions, references)
    assert scores["exact_match"] == pytest.approx(sum(exact) / len(exact))
    assert scores["kendall_tau"] == pytest.approx(sum(expected_tau) / len(expected_tau))
    assert 0 < scores["bleu"] < 100.0


def test_bpe_keeps_the_bag_and_the_mask_follows_it() -> None:
    task = get_task("descramble")
    train = task.load(split="train")
    tok = task.build_tokenizer(train, kind="bpe", vocab_size=600)
    encoded = task.encode(train.select(range(30)), tok)
    for row in encoded:
        # Every word is encoded alone ("▁" on each), so a permutation of the words is a
        # permutation of the pieces.
        assert Counter(row["input_ids"]) == Counter(row["labels"])
        assert task.decode(row["labels"], tok) == row["target"]
    row = encoded[0]
    mask = task.action_mask(torch.tensor([row["input_ids"]]), torch.zeros(1, 0, dtype=int), tok)
    assert set(mask[0].nonzero().flatten().tolist()) == set(row["input_ids"][:-1])


def test_token_kendall_tau_matches_the_oracle_loss(trained) -> None:
    task, _, tok = trained
    oracle = task.oracle(tok)
    unk = tok.unk_token_id
    reference = [5, unk, 7, 8, unk, 9]
    rng = random.Random(0)
    outputs = [reference, reference[::-1]] + [rng.sample(reference, 6) for _ in range(20)]
    scores = task.token_scores(outputs, [reference] * len(outputs))["token_kendall_tau"]
    assert scores[0] == 1.0 and scores[1] < -0.3  # reversed (the two <unk> keep their order)
    n = len(reference)
    for output, score in zip(outputs, scores, strict=True):
        # For a permutation of the bag: τ = 1 − 4 D / (n (n − 1)), D = discordant pairs.
        assert score == pytest.approx(1 - 4 * oracle.loss(output, reference) / (n * (n - 1)))
