"""benchmarks/sweep.py: variants parsed as NAME=OPTIONS, and the comparison table at the
last point and at equal minutes, computed by hand on two made-up curves."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import load_script


@pytest.fixture(scope="module")
def sweep():
    return load_script("benchmarks/sweep.py")


def _curve(folder: Path, options: list[str], rows: list[tuple[int, float, float]]) -> None:
    folder.mkdir(parents=True)
    strongest = {"name": "lookup tagger", "metrics": {"span_f1": 0.2}}
    record = {
        "points": [r[0] for r in rows],
        "options": options,
        "examples": 10,
        "floors": {"metric": "span_f1", "strongest": strongest},
        "rows": [{"steps": s, "minutes": m, "span_f1": v, "seed": 0} for s, m, v in rows],
    }
    (folder / "curve.json").write_text(json.dumps(record))


def test_variants_parse_as_name_and_shell_split_options(sweep) -> None:
    assert sweep.parse_variant("base=") == ("base", [])
    assert sweep.parse_variant("lr=--learning-rate 0.001 --task-options '{\"a\": 1}'") == (
        "lr", ["--learning-rate", "0.001", "--task-options", '{"a": 1}'])  # fmt: skip
    for bad in ("no-equals", "=--x 1", "a/b=--x 1"):
        with pytest.raises(ValueError, match="expected NAME=OPTIONS"):
            sweep.parse_variant(bad)


def test_the_table_compares_at_the_last_point_and_at_equal_minutes(sweep, tmp_path) -> None:
    shared = ["--max-eval-examples", "10"]
    _curve(tmp_path / "base", shared, [(100, 1.0, 0.40), (200, 2.0, 0.50)])
    # slower and better at the last point: at base's 2.0 minutes it is halfway between
    # its own points (1.0 → 0.30, 3.0 → 0.56): 0.43, so 0.07 behind base per minute
    _curve(tmp_path / "wide", [*shared, "--d-model", "256"], [(100, 1.0, 0.30), (200, 3.0, 0.56)])
    text = sweep.table(tmp_path)
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()
            if line.startswith("| ") and "---" not in line}  # fmt: skip
    assert "`the recipe`" in rows["base"]
    assert "`--d-model 256`" in rows["wide"]
    assert "| +0.060 |" in rows["wide"]
    assert "-0.070 (2.0 min)" in rows["wide"]
    assert "lookup tagger 0.200" in text


def test_the_table_needs_a_base(sweep, tmp_path) -> None:
    _curve(tmp_path / "wide", [], [(100, 1.0, 0.3)])
    with pytest.raises(SystemExit, match="no base/curve.json"):
        sweep.table(tmp_path)
