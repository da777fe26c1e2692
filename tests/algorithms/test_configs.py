"""Every task config validates; the parser applies defaults → YAML → command line."""

from __future__ import annotations

from pathlib import Path

import pytest

from seqil.algorithms import get_algorithm, list_algorithms
from seqil.algorithms.config import parse_config
from seqil.errors import SeqilError

REPO = Path(__file__).resolve().parents[2]
CONFIGS = sorted(REPO.glob("tasks/*/configs/*.yaml"))


def test_every_task_has_a_config_per_algorithm() -> None:
    for task in ("descramble", "ner", "summarize"):
        names = {p.stem for p in (REPO / "tasks" / task / "configs").glob("*.yaml")}
        assert set(list_algorithms()) <= names, task


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: f"{p.parent.parent.name}/{p.name}")
def test_task_config_validates(path: Path, tmp_path: Path) -> None:
    config_class, _ = get_algorithm(path.stem)
    config = parse_config(
        config_class, ["--output-dir", str(tmp_path)], yaml_file=str(path), algo=path.stem
    )
    assert config.task == path.parent.parent.name
    assert config.algo == path.stem


def test_command_line_overrides_yaml(tmp_path: Path) -> None:
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("task: ner\nrounds: 3\nlearning_rate: 0.01\n", encoding="utf-8")
    config_class, _ = get_algorithm("dagger")
    config = parse_config(
        config_class,
        ["--rounds", "5", "--output-dir", str(tmp_path / "run")],
        yaml_file=str(yaml_file),
    )
    assert (config.task, config.rounds, config.learning_rate) == ("ner", 5, 0.01)
    assert config.beta(0) == 1.0 and config.beta(2) == 0.25


def test_bad_configs_are_clear_errors(tmp_path: Path) -> None:
    config_class, _ = get_algorithm("dagger")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rounds: 2\nroundz: 3\n", encoding="utf-8")
    with pytest.raises(SeqilError, match=r"bad.yaml: unknown config field\(s\) roundz"):
        parse_config(config_class, [], yaml_file=str(bad))
    with pytest.raises(SeqilError, match="rounds must be >= 1"):
        parse_config(config_class, ["--rounds", "0", "--output-dir", str(tmp_path)])
    with pytest.raises(SeqilError, match="unknown task"):
        parse_config(config_class, ["--task", "parsing", "--output-dir", str(tmp_path)])
    with pytest.raises(SeqilError, match="unknown option"):
        parse_config(config_class, ["--no-such-option", "1"])
