"""The benchmark script runs (tiny sizes, no decode) and checks its two paths agree."""

from __future__ import annotations

import pytest

from tests.conftest import load_script


def test_benchmark_runs(capsys: pytest.CaptureFixture[str]) -> None:
    module = load_script("benchmarks/oracles.py")
    module.main(["--batch", "3", "--length", "5", "--vocab", "12", "--repeats", "1", "--no-decode"])
    out = capsys.readouterr().out
    for name in ("edit_distance", "kendall_tau", "rouge_l", "hamming"):
        assert name in out
    assert "speed-up" in out
