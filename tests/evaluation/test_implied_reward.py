"""The implied-reward measurements (Wulfmeier et al. 2024): distinct-n and Spearman by hand,
and both measurements of a short real run, reproducible for a seed."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from seqil.errors import SeqilError
from seqil.evaluation.implied_reward import distinct_n, main, measure, spearman


def test_distinct_n_and_spearman_by_hand() -> None:
    assert distinct_n([[1, 2, 3], [1, 2, 4]], 2) == pytest.approx(3 / 4)
    assert distinct_n([[1], [2]], 2) == 1.0  # no bigram at all
    assert spearman([1, 2, 3], [10, 30, 20]) == pytest.approx(0.5)
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3]))


def test_both_measurements_of_a_short_run(tmp_path: Path) -> None:
    from seqil.cli.main import main as seqil_main

    run = tmp_path / "iq"
    args = [
        "train", "--algo", "iqlearn", "--task", "descramble", "--output-dir", str(run),
        "--max-train-examples", "32", "--max-eval-examples", "8",
        "--per-device-train-batch-size", "8", "--max-steps", "3", "--disable-tqdm", "true",
    ]  # fmt: skip
    assert seqil_main(args) == 0
    result = measure(str(run), samples=3, temperatures=(0.5, 2.0), max_examples=8)
    assert result["task"] == "descramble" and result["examples"] == 8
    cold, hot = result["by_temperature"]
    for entry in (cold, hot):
        assert entry["metric"] == "token_kendall_tau"
        assert -1 <= entry["spearman"] <= 1 and 0 < entry["distinct_2"] <= 1
        assert math.isfinite(entry["mean_implied_reward"])
    # Hotter samples are less likely under the policy: a lower accumulated implied reward.
    assert hot["mean_implied_reward"] < cold["mean_implied_reward"]
    again = measure(str(run), samples=3, temperatures=(0.5, 2.0), max_examples=8)
    assert again == result  # the seed fixes the samples
    with pytest.raises(SeqilError, match="--samples must be >= 2"):
        measure(str(run), samples=1)
    assert main([str(tmp_path / "missing")]) == 2
