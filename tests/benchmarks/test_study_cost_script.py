"""benchmarks/study_cost.py: the cell commands and the ratio table (the runs are the study's)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from tests.conftest import load_script


@pytest.fixture(scope="module")
def cost():
    return load_script("benchmarks/study_cost.py")


def test_ratios_are_to_the_bc_cell(cost) -> None:
    rows = [
        {"learner": "bc", "seconds": 10.0, "train_steps": 40.0, "total_steps": 40.0},
        {"learner": "dril", "seconds": 35.0, "train_steps": 40.0, "total_steps": 120.0},
    ]
    text = cost.table(rows)
    assert "| bc | 10.0 | 1.00 | 40 | 40 |" in text
    assert "| dril | 35.0 | 3.50 | 40 | 120 |" in text


def test_a_cell_runs_its_recipe_from_the_init(cost, tmp_path: Path) -> None:
    args = argparse.Namespace(
        task="ner", data="../shared/data/wikiann_en", steps=40, eval_examples=50,
        max_train_examples=2000, seed=0,
    )  # fmt: skip
    cmd = cost.cell_command(args, "bc_gail", tmp_path / "bc_gail", tmp_path / "init-bc")
    joined = " ".join(cmd)
    assert "--config tasks/ner/configs/bc_gail.yaml" in joined
    assert "--max-steps 40" in joined and f"--model {tmp_path / 'init-bc'}" in joined
    # --resume only once the cell holds a run (it refuses an empty folder).
    assert "--max-train-examples 2000" in joined and "--resume" not in joined
    (tmp_path / "bc_gail" / "rounds").mkdir(parents=True)
    assert "--resume" in cost.cell_command(args, "bc_gail", tmp_path / "bc_gail", None)
