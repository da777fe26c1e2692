"""The study script's statistics and row options, by hand (the runs themselves are the
studies in the task READMEs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import load_script


@pytest.fixture(scope="module")
def quality():
    return load_script("benchmarks/quality.py")


def test_iqm_is_the_mean_of_the_middle_half(quality) -> None:
    # 5 seeds: the lowest and highest are cut (25 % of 5, rounded down, each side).
    assert quality.iqm([1.0, 2.0, 3.0, 4.0, 100.0]) == pytest.approx(3.0)
    # 8 seeds: two cut each side.
    assert quality.iqm([0, 10, 1, 2, 3, 4, -10, 20]) == pytest.approx(2.5)


def test_t_interval_by_hand(quality) -> None:
    values = [0.10, 0.12, 0.14, 0.16, 0.18]  # mean 0.14, sd 0.0316, t(0.975, 4) = 2.776
    low, high = quality.t_interval(values)
    half = 2.7764451 * np.std(values, ddof=1) / np.sqrt(5)
    assert (low, high) == pytest.approx((0.14 - half, 0.14 + half), abs=1e-6)


def test_variants_parse_into_rows(quality) -> None:
    rows = quality.parse_variants("dagger_k1=dagger:--rounds 2 --round-epochs 1; bc_e3=bc:")
    assert rows == {
        "dagger_k1": ("dagger", ["--rounds", "2", "--round-epochs", "1"]),
        "bc_e3": ("bc", []),
    }
    with pytest.raises(SystemExit, match="NAME=ALGO"):
        quality.parse_variants("dagger --rounds 2")


def test_ner_corpus_f1_from_per_sentence_counts(quality) -> None:
    records = [
        {"prediction": "B-PER I-PER O", "references": ["B-PER I-PER O"]},  # tp 1
        {"prediction": "O O", "references": ["B-LOC O"]},  # fn 1
        {"prediction": "B-ORG O", "references": ["O O"]},  # fp 1
    ]
    scores = quality.per_example_scores("ner", records)
    assert scores.tolist() == [[1, 1, 1], [0, 0, 1], [0, 1, 0]]
    assert quality.corpus_value("ner", scores) == pytest.approx(2 * 1 / (2 + 2))


def _summarize_run(folder: Path, test_examples: int):
    """The parts of a summarisation run folder the report reads (its config and tokenizer,
    on the embedded sample): (task, training split, tokenizer)."""
    import json

    from seqil.tasks import get_task

    task = get_task("summarize")
    train = task.load(split="train")
    tokenizer = task.build_tokenizer(train.select(range(40)))
    tokenizer.save_pretrained(folder / "tokenizer")
    config = {"task": "summarize", "data": None, "max_eval_examples": test_examples}
    (folder / "config.seqil.json").write_text(json.dumps(config), encoding="utf-8")
    return task, train, tokenizer


def test_summarisation_floors_are_lead_k_chosen_on_dev_beside_a_random_extract(
    quality, tmp_path: Path
) -> None:
    """The report's floors are the studies' (``seqil.study.baselines``): lead-k, k chosen on
    dev, first (the gate), the random extract beside it; lead-k scored here by hand."""
    from seqil.mdp.batching import strip_reference
    from seqil.metrics import get_metric

    task, _, tokenizer = _summarize_run(tmp_path, test_examples=10)
    floors = quality.run_floors(tmp_path)
    assert floors["trivial"]["name"].startswith("random extract")
    strongest = floors["strongest"]
    k = strongest["fit"]["k"]
    assert strongest["name"].startswith(f"lead-{k} ")
    assert strongest["fit"]["dev"][str(k)] == max(strongest["fit"]["dev"].values())
    test = task.load(split="test").select(range(10))
    encoded = task.encode(test, tokenizer)
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    leads = [strip_reference(x, eos, pad)[:k] for x in encoded["input_ids"]]
    metric = get_metric("rougeL")
    by_hand = np.mean([metric.score(task.decode(o, tokenizer), list(r))
                       for o, r in zip(leads, test["references"], strict=True)])  # fmt: skip
    assert strongest["metrics"]["rougeL"] == pytest.approx(by_hand)


def test_summarisation_degeneration_reads_the_predictions(quality, tmp_path: Path) -> None:
    """Repeat rate and length ratio of a run's test predictions, counted by hand: the first
    output repeats one word of three, the second copies its reference."""
    import json

    from seqil.mdp.batching import strip_reference

    task, _, tokenizer = _summarize_run(tmp_path, test_examples=2)
    test = task.load(split="test").select(range(2))
    word = tokenizer.convert_ids_to_tokens(
        tokenizer(test["references"][0][0], add_special_tokens=False).input_ids[0]
    )
    predictions = [f"{word} the {word}", test["references"][1][0]]
    (tmp_path / "predictions.jsonl").write_text(
        "".join(json.dumps({"prediction": p}) + "\n" for p in predictions), encoding="utf-8"
    )
    encoded = task.encode(test, tokenizer)
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    refs = [strip_reference(x, eos, pad) for x in encoded["labels"]]
    second = refs[1]
    stats = quality.degeneration_stats(tmp_path)
    repeats = 1 + sum(t in second[:i] for i, t in enumerate(second))
    assert stats["repeat_rate"] == pytest.approx(repeats / (3 + len(second)))
    assert stats["length_ratio"] == pytest.approx((3 + len(second)) / sum(map(len, refs)))
