"""``seqil adapt``: k demonstrations of a task on any run; new tokens added and recorded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from safetensors.torch import load_file

from seqil.algorithms.multitask.adapt import AdaptConfig
from seqil.cli.main import main
from seqil.errors import SeqilError

from .conftest import SMOKE


def _weights(run: Path) -> dict:
    return load_file(str(run / "model.safetensors"))


def test_a_vanishing_step_reproduces_the_run(smoke_run: Path, tmp_path: Path) -> None:
    """k = 0 is refused (``seqil evaluate`` scores a run as it is); one SGD step at a
    vanishing rate changes no float32 weight, so adapt's own evaluation must reproduce the
    joint run's figures on the same dev rows."""
    out = tmp_path / "k1"
    argv = ["adapt", "--model", str(smoke_run), "--task", "ner_person", "--shots", "1",
            "--steps", "1", "--optimizer", "sgd", "--learning-rate", "1e-30",
            "--max-eval-examples", "12", "--output-dir", str(out)]  # fmt: skip
    assert main(argv) == 0
    before, after = _weights(smoke_run), _weights(out)
    assert before.keys() == after.keys()
    assert all((before[k] == after[k]).all() for k in before)
    config = json.loads((out / "config.seqil.json").read_text(encoding="utf-8"))
    assert config["added_tokens"] == [] and config["shots"] == 1
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    base = json.loads((smoke_run / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["train_steps"] == 1
    # The same policy on the same dev rows: the joint run's own figures for that task.
    assert metrics["ner_person/span_f1"] == base["ner_person/span_f1"]
    assert metrics["ner_person/fr_error"] == base["ner_person/fr_error"]
    with pytest.raises(SeqilError, match="shots must be an int >= 1"):
        AdaptConfig(model=str(smoke_run), task="ner_person", shots=0, output_dir=str(out))


def test_a_new_task_with_new_tags_adds_and_records_tokens(smoke_run: Path, tmp_path: Path):
    """The embedded NER sample over every WNUT-17 type: the smoke family knew person and
    location only, so the other types' tags and the new task's prefix are added."""
    out = tmp_path / "k5"
    assert main(["adapt", "--model", str(smoke_run), "--task", "ner", "--name", "ner_all",
                 "--shots", "5", "--steps", "3", "--max-eval-examples", "10",
                 "--output-dir", str(out)]) == 0  # fmt: skip
    config = json.loads((out / "config.seqil.json").read_text(encoding="utf-8"))
    added = config["added_tokens"]
    assert added[0] == "<task:ner_all>" and "B-corporation" in added and "B-person" not in added
    tokenizer = json.loads((out / "tokenizer" / "tokenizer.json").read_text(encoding="utf-8"))
    names = {t["content"] for t in tokenizer["added_tokens"]}
    assert set(added) <= names
    before, after = _weights(smoke_run), _weights(out)
    assert after["shared.weight"].shape[0] == before["shared.weight"].shape[0] + len(added)
    assert any(not (before[k] == after[k]).all() for k in before if k != "shared.weight")
    report = tmp_path / "eval"
    assert main(["evaluate", "--model", str(out), "--split", "test", "--max-examples", "6",
                 "--output", str(report)]) == 0  # fmt: skip
    family = json.loads((report / "report.json").read_text(encoding="utf-8"))
    assert [row["task"] for row in family["summary"]["tasks"]] == ["ner_all"]


def test_dagger_adaptation_and_a_family_task(smoke_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "dagger"
    assert main(["adapt", "--model", str(smoke_run), "--family", SMOKE, "--task",
                 "descramble_pydoc", "--shots", "6", "--steps", "4", "--learner", "dagger",
                 "--max-eval-examples", "8", "--output-dir", str(out)]) == 0  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["train_steps"] == 4 and metrics["added_tokens"] == 0
    assert metrics["init_steps"] == 12 and metrics["total_steps"] == 16


def test_adapt_errors(smoke_run: Path, tmp_path: Path) -> None:
    from seqil.algorithms.multitask.adapt import AdaptConfig, adapt

    with pytest.raises(SeqilError, match="only 400 examples"):
        adapt(AdaptConfig(model=str(smoke_run), task="ner_person", shots=401,
                          output_dir=str(tmp_path / "x")))  # fmt: skip
    with pytest.raises(SeqilError, match="no such run folder"):
        adapt(AdaptConfig(model=str(tmp_path / "none"), task="ner", output_dir=str(tmp_path)))
    with pytest.raises(SeqilError, match="optimizer must be one of sgd, adam"):
        AdaptConfig(model="m", task="ner", output_dir="o", optimizer="rmsprop")
