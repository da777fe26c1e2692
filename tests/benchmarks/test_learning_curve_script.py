"""benchmarks/learning_curve.py: BC's dev curve at the points asked, with its floors."""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import load_script


def test_the_curve_has_every_point_and_both_floors(tmp_path: Path, capsys) -> None:
    script = load_script("benchmarks/learning_curve.py")
    out = tmp_path / "curve"
    assert script.main(["--task", "descramble", "--points", "2,4", "--seeds", "0,1", "--out",
                        str(out), "--", "--max-eval-examples", "8"]) == 0  # fmt: skip
    report = json.loads((out / "curve.json").read_text(encoding="utf-8"))
    assert [(r["seed"], r["steps"]) for r in report["rows"]] == [(0, 2), (0, 4), (1, 2), (1, 4)]
    minutes = [r["minutes"] for r in report["rows"] if r["seed"] == 0]
    assert 0 < minutes[0] < minutes[1]
    assert report["floors"]["strongest"]["name"].startswith("position sort")
    assert report["floors"]["trivial"]["name"] == "source order copied"
    assert report["examples"] == 8 and (out / "curve.png").stat().st_size > 5000


def test_test_scores_a_rerun_skips_done_seeds_and_merge_joins(tmp_path: Path, capsys) -> None:
    script = load_script("benchmarks/learning_curve.py")
    common = ["--task", "descramble", "--points", "2", "--test"]
    options = ["--", "--max-eval-examples", "8", "--max-train-examples", "64"]
    for seed in ("0", "1"):
        out = str(tmp_path / f"s{seed}")
        assert script.main([*common, "--seeds", seed, "--out", out, *options]) == 0
    one = json.loads((tmp_path / "s0" / "curve.json").read_text(encoding="utf-8"))
    assert [(r["seed"], r["steps"]) for r in one["test_rows"]] == [(0, 2)]
    assert one["test_floors"]["split"] == "test"
    assert one["test_floors"]["examples"] == one["test_rows"][0]["examples"] > 8
    # A rerun with the same options measures nothing again; other options are refused.
    before = (tmp_path / "s0" / "curve.json").read_text(encoding="utf-8")
    out = str(tmp_path / "s0")
    assert script.main([*common, "--seeds", "0", "--out", out, *options]) == 0
    assert "seed 0: already in" in capsys.readouterr().out
    assert (tmp_path / "s0" / "curve.json").read_text(encoding="utf-8") == before
    import pytest

    with pytest.raises(SystemExit, match="other options"):
        script.main([*common, "--seeds", "0", "--out", out, "--", "--max-eval-examples", "4"])
    merged = tmp_path / "both"
    files = [str(tmp_path / s / "curve.json") for s in ("s0", "s1")]
    assert script.main(["--task", "descramble", "--out", str(merged), "--merge", *files]) == 0
    report = json.loads((merged / "curve.json").read_text(encoding="utf-8"))
    assert sorted(r["seed"] for r in report["test_rows"]) == [0, 1]
    capsys.readouterr()
    assert script.main(["--task", "descramble", "--out", str(merged), "--table"]) == 0
    printed = capsys.readouterr().out
    assert "| 2 | " in printed and "2 seeds]" in printed
    assert "test token_kendall_tau at 2 steps (2 seeds: " in printed
    assert "test − the strongest floor, paired over seeds: " in printed
    with pytest.raises(SystemExit, match="appears twice"):
        script.main(["--task", "descramble", "--out", str(merged), "--merge", files[0], files[0]])
