"""tasks/<task>/finetune.py on the tiny default model (the offline path)."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("task", "method"),
    [("ner", "dagger"), ("descramble", "scheduled_sampling"), ("summarize", "mixed")],
)
def test_finetune_script(task: str, method: str, tmp_path: Path) -> None:
    script = runpy.run_path(str(REPO / "tasks" / task / "finetune.py"))  # no __main__ run
    out = tmp_path / "run"
    code = script["main"](
        ["--method", method, "--output-dir", str(out), "--max-train-examples", "48",
         "--max-eval-examples", "16", "--exposure-examples", "8", "--epochs", "2",
         "--batch-size", "16", "--learning-rate", "0.003"],
        task=task,
    )  # fmt: skip
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_steps"] == 6 and 0 <= metrics["fr_error"] <= 1
    card = (out / "README.md").read_text()
    assert f"trained with `{method}`" in card and f"tasks/{task}/finetune.py" in card
    from transformers import AutoModelForSeq2SeqLM, AutoTokenizer

    AutoModelForSeq2SeqLM.from_pretrained(out)
    AutoTokenizer.from_pretrained(out)


def test_finetune_bad_input(tmp_path: Path, capsys) -> None:
    script = runpy.run_path(str(REPO / "tasks" / "ner" / "finetune.py"))
    code = script["main"](
        ["--data", str(tmp_path / "missing"), "--output-dir", str(tmp_path / "o")], task="ner"
    )
    assert code == 2
    assert "missing" in capsys.readouterr().err
