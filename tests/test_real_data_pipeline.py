"""A fast real-data path in the default tier (issue 10): NER on a few hundred real sentences.

The end-to-end check over every shared data set (``tests/tasks/test_real_data.py``) is
``slow``, so CI never ran real data through the learner. This module keeps one short path in
the default tier: tokenizer → encoding → action mask → oracle → a couple of DAgger gradient
steps of the tiny model through the engine, on WikiANN English (WNUT-17 where WikiANN is
absent), from ``../shared/data`` or ``$SEQIL_DATA_DIR``. Without the data it skips, and the
pytest summary (``-rs``) says why.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
import torch

from seqil.algorithms import get_algorithm
from seqil.algorithms.config import parse_config
from seqil.algorithms.setup import prepare
from seqil.models import load_model
from seqil.tasks import get_task

#: Preferred first: WikiANN is the NER study set; WNUT-17 the older, harder one.
NER_SETS = ("wikiann_en", "wnut17")
TRAIN_SENTENCES = 300
DEV_SENTENCES = 100


def _head(source: Path, target: Path, sentences: int) -> None:
    """Copy the first ``sentences`` blank-line-separated CoNLL sentences of ``source``."""
    blocks = [b for b in source.read_text(encoding="utf-8").split("\n\n") if b.strip()]
    assert len(blocks) >= sentences, source
    target.write_text("\n\n".join(blocks[:sentences]) + "\n", encoding="utf-8")


@pytest.fixture(scope="module")
def ner_data(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the first few hundred sentences of a real NER set (loading all of
    WikiANN's 20k training sentences alone would take seconds)."""
    for name in NER_SETS:
        folder = data_dir / name
        if (folder / "train.conll").is_file() and (folder / "dev.conll").is_file():
            out = tmp_path_factory.mktemp(name)
            _head(folder / "train.conll", out / "train.conll", TRAIN_SENTENCES)
            _head(folder / "dev.conll", out / "dev.conll", DEV_SENTENCES)
            return out
    pytest.skip(f"no real NER data ({' or '.join(NER_SETS)}) under {data_dir}")


@pytest.fixture(scope="module")
def pipeline(ner_data: Path):
    task = get_task("ner")
    train = task.load(ner_data, split="train")
    dev = task.load(ner_data, split="validation")
    assert (len(train), len(dev)) == (TRAIN_SENTENCES, DEV_SENTENCES)
    tokenizer = task.build_tokenizer(train)
    return task, train, dev, tokenizer


def test_tokenizer_encoding_mask_and_oracle(pipeline) -> None:
    task, train, dev, tok = pipeline
    # Real tags, several entity types, every one of them a single token of the tokenizer.
    tags = Counter(t for row in train for t in row["tags"])
    assert tags["O"] > 0 and sum(t.startswith("B-") for t in tags) >= 3
    oracle = task.oracle(tok)
    encoded = task.encode(dev, tok)
    outside = tok.convert_tokens_to_ids("O")
    all_o_outputs, gold_entities = [], 0
    for raw, row in zip(dev, encoded, strict=True):
        words, gold = raw["words"], raw["tags"]
        assert len(row["labels"]) == len(gold) + 1 and row["labels"][-1] == tok.eos_token_id
        assert task.decode(row["labels"], tok) == " ".join(gold)  # one id per tag, lossless
        reference = row["labels"][:-1]
        source = torch.tensor([row["input_ids"]])
        # Roll in the degenerate all-O policy: at every state the mask admits exactly the
        # tags until one tag per word is out, then only EOS, and the Hamming oracle names
        # y*_t (then EOS) whatever the prefix.
        prefix: list[int] = []
        for t in range(len(words) + 1):
            mask = task.action_mask(source, torch.tensor([prefix], dtype=torch.long), tok)[0]
            expected = reference[t] if t < len(words) else tok.eos_token_id
            assert oracle.optimal_actions(prefix, reference) == {expected}
            assert bool(mask[expected])
            assert bool(mask[tok.eos_token_id]) == (t == len(words))
            if t < len(words):
                assert bool(mask[outside])
                prefix.append(outside)
        wrong = sum(tag != "O" for tag in gold)
        assert oracle.loss(prefix, reference) == wrong
        all_o_outputs.append(task.decode(prefix, tok))
        gold_entities += sum(tag.startswith("B-") for tag in gold)
    assert gold_entities > 0
    scores = task.compute_metrics(all_o_outputs, dev["references"])
    total = sum(len(g) for g in dev["tags"])
    outside_count = sum(tag == "O" for g in dev["tags"] for tag in g)
    assert scores["token_accuracy"] == pytest.approx(outside_count / total)
    assert scores["span_f1"] == 0.0  # all-O finds no entity


def test_dagger_steps_on_real_sentences(ner_data: Path, tmp_path: Path) -> None:
    """Two DAgger rounds of one gradient step each: roll-in, oracle labels, the Trainer."""
    config_class, train = get_algorithm("dagger")
    args = [
        "--task", "ner", "--data", str(ner_data), "--output-dir", str(tmp_path / "run"),
        "--eval-split", "validation", "--max-eval-examples", "50",
        "--rounds", "2", "--max-steps", "2", "--per-device-train-batch-size", "16",
        "--d-model", "32", "--learning-rate", "0.01", "--logging-steps", "1",
        "--disable-tqdm", "true", "--seed", "0",
    ]  # fmt: skip
    config = parse_config(config_class, args, algo="dagger")
    initial = prepare(config).model.state_dict()  # same seed: the run's initial weights
    metrics = train(config)
    assert metrics["train_steps"] == 2
    for key in ("span_f1", "token_accuracy"):
        assert 0.0 <= metrics[key] <= 1.0
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text(encoding="utf-8"))
    assert saved["train_steps"] == 2
    trained = load_model(str(tmp_path / "run")).state_dict()
    moved = [name for name, value in initial.items() if not torch.equal(value, trained[name])]
    assert moved, "two gradient steps left every weight unchanged"
