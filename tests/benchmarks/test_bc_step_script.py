"""benchmarks/bc_step.py: both losses timed side by side on one policy, then profiled."""

from __future__ import annotations

from tests.conftest import load_script


def test_both_softmaxes_are_timed_and_profiled(capsys) -> None:
    script = load_script("benchmarks/bc_step.py")
    assert script.main(["--task", "descramble", "--steps", "2", "--repeats", "1", "--top", "3",
                        "--", "--max-train-examples", "64"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "full softmax" in printed and "x full)" in printed
    assert printed.count("top operators by self CPU time") == 2
