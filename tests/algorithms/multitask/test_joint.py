"""``seqil train --algo joint``: one policy over a task family, BC or DAgger, evaluated per
task (small real runs on the embedded smoke family, fixed seeds)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from seqil.algorithms import get_algorithm
from seqil.algorithms.config import parse_config
from seqil.cli.main import main
from seqil.errors import SeqilError

from .conftest import COMMON, NAMES, SMOKE


def test_joint_bc_trains_and_reports_every_task(smoke_run: Path) -> None:
    metrics = json.loads((smoke_run / "metrics.json").read_text(encoding="utf-8"))
    for name in NAMES:
        assert metrics[f"{name}/examples"] == 12
        assert 0.0 <= metrics[f"{name}/tf_error"] <= 1.0
    assert "ner_person/span_f1" in metrics and "descramble_pydoc/token_kendall_tau" in metrics
    assert metrics["score"] == pytest.approx(
        (metrics["ner_person/span_f1"] + metrics["ner_location/span_f1"]
         + metrics["descramble_pydoc/token_kendall_tau"]) / 3
    )  # fmt: skip
    assert metrics["train_steps"] == 12
    records = [json.loads(line) for line in (smoke_run / "predictions.jsonl").open()]
    assert [r["task"] for r in records] == [n for n in NAMES for _ in range(12)]
    config = json.loads((smoke_run / "config.seqil.json").read_text(encoding="utf-8"))
    assert config["task"] == "multitask" and json.loads(config["task_options"])["family"] == SMOKE


def test_seqil_evaluate_writes_one_report_per_task_and_a_summary(smoke_run: Path, tmp_path: Path):
    out = tmp_path / "eval"
    assert main(["evaluate", "--model", str(smoke_run), "--split", "test", "--max-examples", "7",
                 "--output", str(out)]) == 0  # fmt: skip
    family = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert family["format"] == "seqil.family_report" and set(family["tasks"]) == set(NAMES)
    assert [row["task"] for row in family["summary"]["tasks"]] == NAMES  # family order
    rows = {row["task"]: row for row in family["summary"]["tasks"]}
    for name in NAMES:
        own = json.loads((out / name / "report.json").read_text(encoding="utf-8"))
        assert own["examples"] == 7 and own["task"] == name
        assert rows[name]["score"] == own["metrics"]["greedy"][own["headline_metric"]]
        assert rows[name]["fr_error"] == own["errors"]["fr_error"]
    assert "| ner_person | span_f1 |" in (out / "report.md").read_text(encoding="utf-8")


def test_joint_dagger_labels_every_row_with_its_own_tasks_oracle(tmp_path: Path) -> None:
    """Round 1's roll-ins (β = 0.5) of a mixed family: each row's labels are what its own
    task's oracle says at every state of its roll-in."""
    from datasets import load_from_disk

    from seqil.models import load_tokenizer
    from seqil.tasks import get_task

    out = tmp_path / "dagger"
    assert main(["train", "--algo", "joint", "--learner", "dagger", *COMMON, "--max-steps", "8",
                 "--rounds", "2", "--seed", "1", "--output-dir", str(out),
                 "--rollin-examples", "40"]) == 0  # fmt: skip
    data = load_from_disk(str(out / "rounds" / "round-001" / "data"))
    tokenizer = load_tokenizer(str(out / "tokenizer"))
    family = get_task("multitask", family=SMOKE)
    family._set_tokenizer(tokenizer)
    tasks = family.row_tasks(data["input_ids"])
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    train = family.encode(family.load(split="train"), tokenizer)
    references = {tuple(r["input_ids"]): r["labels"] for r in train}
    seen = set()
    for row, task in zip(data, tasks, strict=True):
        seen.add(task)
        oracle = family.tasks[task].oracle(tokenizer)
        labels = row["labels"]
        prefix = row["decoder_input_ids"][1:]  # the roll-in's tokens before the last state
        reference = [t for t in references[tuple(row["input_ids"])] if t not in (eos, pad)]
        own = oracle.label(
            torch.tensor([prefix or [pad]]),
            torch.tensor([len(prefix)]),
            torch.tensor([reference or [pad]]),
            torch.tensor([len(reference)]),
        )
        assert own.targets(ignore_index=-100)[0, : len(labels)].tolist() == labels
    assert seen == {0, 1, 2}


def test_joint_config_errors(tmp_path: Path) -> None:
    config_class, _ = get_algorithm("joint")
    with pytest.raises(SeqilError, match="joint needs --family"):
        parse_config(config_class, ["--output-dir", str(tmp_path)])
    with pytest.raises(SeqilError, match="not --data"):
        parse_config(config_class, ["--family", SMOKE, "--data", "x.txt"])
    with pytest.raises(SeqilError, match="learner must be one of bc, dagger"):
        parse_config(config_class, ["--family", SMOKE, "--learner", "gail"])
    with pytest.raises(SeqilError, match="task_batching must be one of per_task, mixed"):
        parse_config(config_class, ["--family", SMOKE, "--task-batching", "some"])
    with pytest.raises(SeqilError, match="no such family file"):
        parse_config(config_class, ["--family", str(tmp_path / "none.yaml")])
