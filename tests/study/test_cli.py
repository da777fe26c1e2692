"""`seqil study` end to end on the shipped tiny study: cells, anchors, report, resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def seqil(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "seqil.cli.main", *args], cwd=ROOT, env=env,
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip


def test_tiny_study_runs_reports_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "study"
    args = ("study", "--config", "studies/tiny.yaml", "--output-dir", str(out), "--no-progress")
    first = seqil(*args)
    assert first.returncode == 0, first.stdout + first.stderr
    cells = sorted(p.parent for p in out.glob("descramble/*/seed-*/score.json"))
    assert [str(c.relative_to(out)) for c in cells] == [
        "descramble/bc/seed-0", "descramble/bc/seed-1", "descramble/dagger/seed-0",
        "descramble/dagger/seed-1",
    ]  # fmt: skip
    for name in ("report.md", "report.json", "aggregates.png", "profiles.png",
                 "improvement.png", "anchors.json"):  # fmt: skip
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    (condition,) = report["conditions"]
    (task,) = condition["tasks"]
    assert task["anchors"]["oracle"] == 1.0  # token Kendall tau of the reference
    assert task["bc_check"] is not None
    score = json.loads((cells[0] / "score.json").read_text(encoding="utf-8"))
    assert score["score"] == task["learners"][0]["raw"][0]
    assert (cells[0] / "test" / "report.json").is_file()  # the cell's evaluation report
    assert "Has behaviour cloning learnt each task?" in (out / "report.md").read_text()

    # A second invocation runs nothing; --export copies the records without weights.
    stamps = {c: (c / "score.json").stat().st_mtime_ns for c in cells}
    records = tmp_path / "records"
    second = seqil(*args, "--export", str(records))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "4 finished, 0 to run" in second.stdout
    manifest = json.loads((records / "records.json").read_text(encoding="utf-8"))
    assert manifest["format"] == "seqil.study_records" and manifest["version"] == 1
    assert manifest["cells"] == [str(c.relative_to(out)) for c in cells]
    exported = {p.relative_to(records).as_posix() for p in records.rglob("*") if p.is_file()}
    assert "descramble/bc/seed-0/score.json" in exported and "study.yaml" in exported
    assert "descramble/dagger/seed-1/config.seqil.json" in exported
    assert not [p for p in exported if p.endswith((".safetensors", ".jsonl", "tokenizer.json"))]
    # The export is itself an output folder: its report rebuilds from the records alone
    # (cached anchors, the tokenizer digests score.json recorded) and nothing would rerun.
    (records / "report.json").unlink()
    rebuilt = seqil("study", "--config", "studies/tiny.yaml", "--output-dir", str(records),
                    "--report-only", "--no-progress")  # fmt: skip
    assert rebuilt.returncode == 0, rebuilt.stdout + rebuilt.stderr
    assert "measuring" not in rebuilt.stdout  # the anchors were not measured again
    again = json.loads((records / "report.json").read_text(encoding="utf-8"))
    assert again["conditions"] == report["conditions"]
    listed = seqil("study", "--config", "studies/tiny.yaml", "--output-dir", str(records),
                   "--dry-run")  # fmt: skip
    assert "(4 done)" in listed.stdout, listed.stdout
    assert {c: (c / "score.json").stat().st_mtime_ns for c in cells} == stamps

    # A cell killed while evaluating (run finished, no score.json) is evaluated again, not
    # retrained; one killed while training (no metrics.json) shows as started and resumes
    # with --resume (its files are put back before the rerun, to keep the test short).
    trained = (cells[0] / "model.safetensors").stat().st_mtime_ns
    (cells[0] / "score.json").unlink()
    for name in ("metrics.json", "score.json"):
        (cells[3] / name).rename(cells[3] / f"{name}.bak")
    dry = seqil("study", "--config", "studies/tiny.yaml", "--output-dir", str(out), "--dry-run")
    assert "  trained  descramble/bc/seed-0: seqil train" in dry.stdout
    assert "  started  descramble/dagger/seed-1" in dry.stdout
    for name in ("metrics.json", "score.json"):
        (cells[3] / f"{name}.bak").rename(cells[3] / name)
    third = seqil(*args)
    assert third.returncode == 0, third.stdout + third.stderr
    assert "3 finished, 1 to run" in third.stdout
    assert (cells[0] / "model.safetensors").stat().st_mtime_ns == trained
    assert all((c / "score.json").is_file() for c in cells)


def test_export_needs_a_report(tmp_path: Path) -> None:
    result = seqil("study", "--config", "studies/tiny.yaml", "--dry-run", "--export", "x")
    assert result.returncode == 2 and "--export needs a report" in result.stderr


def test_bad_config_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("output_dir: x\ntasks: [descramble]\nlearners: [bc]\nseeds: [0]\njobs: 0\n")
    result = seqil("study", "--config", str(bad), "--dry-run")
    assert result.returncode == 2
    assert "bad.yaml: jobs: expected an integer >= 1" in result.stderr
