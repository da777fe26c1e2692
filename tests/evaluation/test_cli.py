"""`seqil evaluate` and `seqil compare` on tiny policies trained with `seqil train`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from seqil.cli.main import main


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """BC and DAgger trained briefly on the embedded descrambling data, through the CLI."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for algo in ("bc", "dagger"):
        out[algo] = root / algo
        code = main(
            ["train", "--algo", algo, "--task", "descramble", "--output-dir", str(out[algo]),
             "--max-train-examples", "96", "--max-eval-examples", "8", "--max-steps", "12",
             "--rounds", "2", "--learning-rate", "0.003", "--seed", "0", "--disable-tqdm", "true"]
            if algo == "dagger" else
            ["train", "--algo", algo, "--task", "descramble", "--output-dir", str(out[algo]),
             "--max-train-examples", "96", "--max-eval-examples", "8", "--max-steps", "12",
             "--learning-rate", "0.003", "--seed", "0", "--disable-tqdm", "true"]
        )  # fmt: skip
        assert code == 0
    return out


KEYS = {
    "format", "version", "model", "task", "task_options", "split", "data", "teacher", "beams",
    "examples", "metrics", "errors", "curves", "cumulative_fit", "accumulation", "recovery",
    "regret", "degeneration", "seconds",
}  # fmt: skip


def test_evaluate_writes_the_report(runs, tmp_path: Path, capsys) -> None:
    out = tmp_path / "report"
    code = main(
        ["evaluate", "--model", str(runs["bc"]), "--split", "test", "--beams", "1,3",
         "--max-examples", "24", "--output", str(out)]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "# Exposure-bias report" in printed and "ExAccErr" in printed
    report = json.loads((out / "report.json").read_text())
    assert set(report) == KEYS
    assert report["task"] == "descramble" and report["examples"] == 24  # from the run's config
    assert set(report["metrics"]) == {"greedy", "beam_1", "beam_3"}
    assert 0 <= report["errors"]["tf_error"] <= 1 and 0 <= report["errors"]["fr_error"] <= 1
    assert report["errors"]["error_gap"] == pytest.approx(
        report["errors"]["fr_error"] - report["errors"]["tf_error"]
    )
    # Bag-constrained decoding never leaves the bag nor changes the length.
    assert report["degeneration"]["out_of_bag_rate"] == 0
    assert report["degeneration"]["length_ratio"] == pytest.approx(1.0)
    records = (out / "predictions.jsonl").read_text().splitlines()
    assert len(records) == 24
    # The per-example records add up to the corpus figures.
    rows = [json.loads(r) for r in records]
    fr = sum(r["fr_errors"] for r in rows) / sum(r["fr_states"] for r in rows)
    assert fr == pytest.approx(report["errors"]["fr_error"])
    assert report["regret"]["mean"] == pytest.approx(sum(r["regret"] for r in rows) / 24)
    for name in ("report.md", "error_curves.png", "ex_acc_err.png"):
        assert (out / name).stat().st_size > 0
    assert (out / "error_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_evaluate_matches_the_training_evaluation(runs, tmp_path: Path) -> None:
    """The report's TF / FR errors equal those the learner printed on the same examples."""
    metrics = json.loads((runs["bc"] / "metrics.json").read_text())
    code = main(
        ["evaluate", "--model", str(runs["bc"]), "--split", "validation", "--max-examples",
         "8", "--output", str(tmp_path / "val")]
    )  # fmt: skip
    assert code == 0
    report = json.loads((tmp_path / "val" / "report.json").read_text())
    for key in ("tf_error", "fr_error"):
        assert report["errors"][key] == pytest.approx(metrics[key]), key
    assert report["metrics"]["greedy"]["oracle_loss"] == pytest.approx(metrics["oracle_loss"])


def test_teacher_kl_and_compare(runs, tmp_path: Path, capsys) -> None:
    code = main(
        ["evaluate", "--model", str(runs["dagger"]), "--teacher", str(runs["bc"]),
         "--max-examples", "16", "--output", str(tmp_path / "dagger")]
    )  # fmt: skip
    assert code == 0
    dagger = json.loads((tmp_path / "dagger" / "report.json").read_text())
    assert dagger["accumulation"]["error"] == "kl"
    assert dagger["errors"]["tf_kl"] > 0 and dagger["errors"]["fr_kl"] > 0
    assert main(["evaluate", "--model", str(runs["bc"]), "--teacher", str(runs["bc"]),
                 "--max-examples", "16", "--output", str(tmp_path / "self")]) == 0  # fmt: skip
    itself = json.loads((tmp_path / "self" / "report.json").read_text())
    assert itself["errors"]["tf_kl"] == pytest.approx(0, abs=1e-6)  # KL of a model to itself
    capsys.readouterr()
    code = main(
        ["compare", str(tmp_path / "dagger"), str(tmp_path / "self"), "--names", "dagger,bc",
         "--output", str(tmp_path / "cmp")]
    )  # fmt: skip
    assert code == 0
    table = capsys.readouterr().out
    assert "| | dagger | bc |" in table and "FR error" in table and "ExAccErr_≤1" in table
    assert (tmp_path / "cmp" / "compare.md").read_text() == table.rstrip("\n") + "\n"
    assert (tmp_path / "cmp" / "fr_error_curves.png").read_bytes()[:4] == b"\x89PNG"


def test_clear_errors(runs, tmp_path: Path, capsys) -> None:
    assert main(["evaluate", "--model", str(runs["bc"]), "--beams", "0"]) == 2
    assert "--beams" in capsys.readouterr().err
    assert main(["evaluate", "--model", str(tmp_path / "missing"), "--task", "ner"]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["compare", str(tmp_path)]) == 2
    assert "report.json" in capsys.readouterr().err
    bad = tmp_path / "bad" / "report.json"
    bad.parent.mkdir()
    bad.write_text("{not json")
    assert main(["compare", str(bad)]) == 2
    assert "line 1" in capsys.readouterr().err


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_evaluate_says_what_the_path_is(runs, tmp_path: Path, capsys) -> None:
    """A missing path or a report folder used to get "not a seqil run folder … pass --task",
    and passing --task then failed differently."""
    missing = tmp_path / "runs" / "nope"
    for extra in ([], ["--task", "ner"]):
        assert main(["evaluate", "--model", str(missing), *extra]) == 2
        assert f"no such directory: {missing}" in _one_line_error(capsys)
    assert main(["evaluate", "--model", "t5-tiny-nowhere"]) == 2
    err = _one_line_error(capsys)
    assert "no such directory: t5-tiny-nowhere (a hub model name also needs --task)" in err
    report = tmp_path / "report"
    assert main(["evaluate", "--model", str(runs["bc"]), "--max-examples", "4",
                 "--output", str(report)]) == 0  # fmt: skip
    capsys.readouterr()
    for extra in ([], ["--task", "descramble"]):
        assert main(["evaluate", "--model", str(report), *extra]) == 2
        err = _one_line_error(capsys)
        assert f"{report} is an evaluation report, not a run (it evaluated {runs['bc']}" in err


def test_evaluate_names_the_task_a_tokenizer_was_trained_for(runs, capsys) -> None:
    """A descrambling run judged as NER used to fail mid-progress-bar with library advice."""
    assert main(["evaluate", "--model", str(runs["bc"]), "--task", "ner"]) == 2
    err = _one_line_error(capsys)
    assert f"the tokenizer of {runs['bc']} has no tag '" in err
    assert err.rstrip().endswith("it was trained for task 'descramble'")
