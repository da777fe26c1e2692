"""The few-shot study's adaptation settings and their choice on the validation split."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def few_shot():
    spec = importlib.util.spec_from_file_location(
        "few_shot", ROOT / "tasks" / "multitask" / "few_shot.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_setting_round_trips_through_its_folder_name(few_shot):
    for text in ("adam:1e-3:20", "sgd:0.1:3", "adam:1e-05:100"):
        setting = few_shot.parse_setting(text)
        assert few_shot.parse_setting(few_shot.setting_tag(setting)) == setting
    assert few_shot.parse_setting("adam:1e-3:20") == ("adam", 0.001, 20)


@pytest.mark.parametrize("text", ["adam:1e-3", "rmsprop:1e-3:20", "adam:x:20", "sgd:-1:3"])
def test_bad_setting_names_what_was_expected(few_shot, text):
    with pytest.raises(SystemExit, match="--adapt"):
        few_shot.parse_setting(text)


def _report(tmp_path, split, rows):
    path = tmp_path / "report.json"
    path.write_text(json.dumps({"split": split, "rows": rows}))
    return str(path)


def test_each_init_gets_its_best_mean_validation_setting(few_shot, tmp_path):
    def row(method, setting, score):
        return {"method": method, "setting": setting, "score": [score, 0, 0]}

    rows = [
        row("maml", "sgd_0.1_3", 0.4), row("maml", "sgd_0.1_3", 0.2),  # mean 0.3
        row("maml", "adam_0.001_20", 0.5), row("maml", "adam_0.001_20", 0.0),  # mean 0.25
        row("joint", "sgd_0.1_3", 0.1), row("joint", "adam_0.001_20", 0.2),
    ]  # fmt: skip
    chosen = few_shot.choose_settings(_report(tmp_path, "validation", rows))
    assert chosen == {"maml": "sgd_0.1_3", "joint": "adam_0.001_20"}
    with pytest.raises(SystemExit, match="test-split"):
        few_shot.choose_settings(_report(tmp_path, "test", rows))
