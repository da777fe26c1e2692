"""tasks/summarize/oracle_probe.py on hand-made predictions of the embedded sample."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import load_script


@pytest.fixture(scope="module")
def probe_module():
    return load_script("tasks/summarize/oracle_probe.py")


def _run(folder: Path, predictions: list[str]) -> None:
    from seqil.tasks import get_task

    task = get_task("summarize")
    tokenizer = task.build_tokenizer(task.load(split="train"))
    tokenizer.save_pretrained(folder / "tokenizer")
    config = {"task": "summarize", "data": None, "eval_split": "validation"}
    (folder / "config.seqil.json").write_text(json.dumps(config), encoding="utf-8")
    (folder / "predictions.jsonl").write_text(
        "".join(json.dumps({"prediction": p}) + "\n" for p in predictions), encoding="utf-8"
    )


def test_the_reference_itself_ends_where_the_expert_stops(probe_module, tmp_path: Path) -> None:
    from seqil.tasks import get_task

    dev = get_task("summarize").load(split="validation").select(range(3))
    _run(tmp_path, [refs[0] for refs in dev["references"]])
    row = probe_module.probe(str(tmp_path), max_examples=3)
    assert row["examples"] == 3 and row["eos_optimal_at_end"] == 1.0
    assert row["mean_tokens_appended"] == 0.0
    assert row["output_length_ratio"] == pytest.approx(row["completed_length_ratio"])


def test_from_an_empty_output_the_expert_writes_the_whole_reference(
    probe_module, tmp_path: Path
) -> None:
    _run(tmp_path, ["", ""])
    row = probe_module.probe(str(tmp_path), max_examples=2)
    assert row["eos_optimal_at_end"] == 0.0 and row["states"] == 0
    assert row["completed_length_ratio"] == pytest.approx(1.0)  # exactly the reference
    assert "| 2 | 0.000 | 0.000 |" in probe_module.to_markdown([row])
