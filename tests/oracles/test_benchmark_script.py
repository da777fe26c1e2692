"""The benchmark script runs (tiny sizes, no decode) and checks its two paths agree."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "oracles.py"


def test_benchmark_runs(capsys: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location("oracle_benchmark", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--batch", "3", "--length", "5", "--vocab", "12", "--repeats", "1", "--no-decode"])
    out = capsys.readouterr().out
    for name in ("edit_distance", "kendall_tau", "rouge_l", "hamming"):
        assert name in out
    assert "speed-up" in out
