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
