"""Every gradient step a run spent is counted: its init's, DRIL's ensemble's, RED's pre-fit's."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

from seqil.algorithms.trainer import step_totals


def test_the_init_run_and_the_other_steps_add_up(tmp_path: Path) -> None:
    start = tmp_path / "bc"
    start.mkdir()
    (start / "metrics.json").write_text(json.dumps({"train_steps": 1500.0}), encoding="utf-8")
    metrics = {"train_steps": 200.0, "reward_prefit_steps": 30.0, "ensemble_steps": 12.0}
    totals = step_totals(SimpleNamespace(model=str(start)), metrics)
    assert totals == {"init_steps": 1500.0, "total_steps": 1742.0}
    # A start that counted its own init already is read through its total.
    (start / "metrics.json").write_text(
        json.dumps({"train_steps": 200.0, "total_steps": 1700.0}), encoding="utf-8"
    )
    assert step_totals(SimpleNamespace(model=str(start)), {"train_steps": 5.0}) == {
        "init_steps": 1700.0,
        "total_steps": 1705.0,
    }


def test_a_hub_model_or_no_model_adds_nothing() -> None:
    assert step_totals(SimpleNamespace(model=None), {"train_steps": 7.0}) == {"total_steps": 7.0}
    assert step_totals(SimpleNamespace(model="t5-small"), {"train_steps": 7.0}) == {
        "total_steps": 7.0
    }
