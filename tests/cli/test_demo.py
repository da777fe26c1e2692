"""``seqil demo``: what the main job prints and writes (small settings)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def test_training_demo_prints_true_figures_and_writes_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from seqil.cli.demo import DEMO_SHOWN, run_training_demo

    out = tmp_path / "demo"
    results = run_training_demo(epochs=1, output_dir=str(out), eval_examples=16)
    captured = capsys.readouterr()
    printed = captured.out
    # The libraries' progress bars used to stand above the result (18 lines); seqil's stay.
    for noise in ("Map:", "Saving the dataset", "Writing model shards", "Loading weights"):
        assert noise not in captured.err, noise
    # The figures a newcomer reads first: token τ (0 = random order), BLEU, TF / FR / gap.
    for name in ("token_kendall_tau", "bleu", "tf_error", "fr_error", "error_gap"):
        assert name in DEMO_SHOWN and name in printed
    for algo in ("bc", "dagger"):
        metrics = results[algo]
        assert -1.0 <= metrics["token_kendall_tau"] <= 1.0
        assert metrics["error_gap"] == pytest.approx(metrics["fr_error"] - metrics["tf_error"])
        report = json.loads((out / "eval" / algo / "report.json").read_text())
        assert report["examples"] == 16 and report["split"] == "validation"
    # Where it wrote the exposure-bias reports and the comparison figure, and that they exist.
    assert (out / "eval" / "fr_error_curves.png").stat().st_size > 0
    assert (out / "eval" / "compare.md").read_text().count("|") > 10
    assert str(out / "eval" / "fr_error_curves.png") in printed
