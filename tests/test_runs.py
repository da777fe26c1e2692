"""Run folders: no finished or partial run is thrown away without being asked."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from seqil.cli.main import main
from seqil.errors import SeqilError
from seqil.runs import RunFinished, check_not_clobbering, partial_run_state


def _config(out: Path, *, resume: bool = False, overwrite: bool = False) -> SimpleNamespace:
    return SimpleNamespace(output_dir=str(out), resume=resume, overwrite_output_dir=overwrite)


def test_a_fresh_or_empty_folder_is_free(tmp_path: Path) -> None:
    check_not_clobbering(_config(tmp_path / "new"))
    (tmp_path / "empty").mkdir()
    check_not_clobbering(_config(tmp_path / "empty"))


def test_a_finished_run_needs_resume_or_overwrite(tmp_path: Path) -> None:
    (tmp_path / "metrics.json").write_text("{}", encoding="utf-8")
    with pytest.raises(SeqilError, match="finished run; pass --resume"):
        check_not_clobbering(_config(tmp_path))
    with pytest.raises(RunFinished, match="nothing to resume") as finished:
        check_not_clobbering(_config(tmp_path, resume=True))
    assert finished.value.metrics == {}
    check_not_clobbering(_config(tmp_path, overwrite=True))


@pytest.mark.parametrize("mark", ["rounds", "ensemble", "checkpoint-40"])
def test_a_partial_run_needs_resume_or_overwrite(tmp_path: Path, mark: str) -> None:
    """A killed DAgger / DRIL / RL run used to be restarted from scratch, its rounds,
    ensemble or checkpoints silently discarded."""
    (tmp_path / mark).mkdir()
    assert partial_run_state(tmp_path) == [mark]
    with pytest.raises(SeqilError, match=rf"unfinished run \({mark}\); pass --resume"):
        check_not_clobbering(_config(tmp_path))
    check_not_clobbering(_config(tmp_path, resume=True))
    check_not_clobbering(_config(tmp_path, overwrite=True))


def test_resume_and_overwrite_together_are_refused(tmp_path: Path) -> None:
    with pytest.raises(SeqilError, match="not both"):
        check_not_clobbering(_config(tmp_path, resume=True, overwrite=True))


def test_cli_refuses_resume_with_overwrite_before_touching_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--resume --overwrite-output-dir` used to replace a finished 140-step run."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text('{"train_steps": 140}', encoding="utf-8")
    code = main(
        ["train", "--algo", "bc", "--output-dir", str(out), "--resume", "--overwrite-output-dir"]
    )
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "not both" in err
    assert (out / "metrics.json").read_text(encoding="utf-8") == '{"train_steps": 140}'
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]


# ---------------------------------------------------------------------- a real run, guarded
FLAGS = ["--max-steps", "3", "--max-eval-examples", "8", "--disable-tqdm", "true"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-step BC run on the embedded descrambling data (the model of the tests below)."""
    out = tmp_path_factory.mktemp("guard") / "bc"
    assert main(["train", "--algo", "bc", *FLAGS, "--output-dir", str(out)]) == 0
    return out


def _one_line_error(capsys: pytest.CaptureFixture[str], code: int) -> str:
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_resume_of_a_finished_run_with_a_changed_option_is_refused(
    finished_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """It used to retrain and rewrite config.seqil.json and the card to claim lr 0.01."""
    before = _snapshot(finished_run)
    code = main(["train", "--algo", "bc", *FLAGS, "--output-dir", str(finished_run),
                 "--resume", "--learning-rate", "0.01"])  # fmt: skip
    err = _one_line_error(capsys, code)
    assert "learning_rate: 0.001 → 0.01" in err
    assert _snapshot(finished_run) == before


def test_resume_of_a_finished_run_rewrites_nothing(
    finished_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _snapshot(finished_run)
    code = main(["train", "--algo", "bc", *FLAGS, "--output-dir", str(finished_run), "--resume"])
    out = capsys.readouterr().out
    assert code == 0 and "finished run: nothing to resume" in out
    assert _snapshot(finished_run) == before


def test_resume_needs_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["train", "--algo", "bc", *FLAGS, "--output-dir", str(tmp_path / "no"), "--resume"])
    assert "holds no run to continue" in _one_line_error(capsys, code)
    assert not (tmp_path / "no").exists()


def test_an_output_dir_that_is_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x", encoding="utf-8")
    code = main(["train", "--algo", "bc", *FLAGS, "--output-dir", str(tmp_path / "file")])
    assert "a file, not a folder" in _one_line_error(capsys, code)


def test_adapt_never_replaces_a_run(finished_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`seqil adapt --output-dir` used to replace all 10 files of a finished run."""
    before = _snapshot(finished_run)
    code = main(["adapt", "--model", str(finished_run), "--task", "descramble",
                 "--output-dir", str(finished_run)])  # fmt: skip
    assert "already holds a finished run" in _one_line_error(capsys, code)
    assert _snapshot(finished_run) == before


def test_adapt_refuses_what_adapts_nothing_or_is_not_a_run(
    finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for flag in ("--shots", "--steps"):
        code = main(["adapt", "--model", str(finished_run), "--task", "descramble", flag, "0",
                     "--output-dir", str(tmp_path / "k0")])  # fmt: skip
        assert "seqil evaluate" in _one_line_error(capsys, code)
    (tmp_path / "notes").mkdir()
    code = main(["adapt", "--model", str(tmp_path / "notes"), "--task", "descramble",
                 "--output-dir", str(tmp_path / "x")])  # fmt: skip
    assert "is not a run folder" in _one_line_error(capsys, code)
    assert not (tmp_path / "k0").exists() and not (tmp_path / "x").exists()


def test_an_evaluation_never_writes_into_a_run(
    finished_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`seqil evaluate --output RUN` used to overwrite the run's predictions.jsonl."""
    before = _snapshot(finished_run)
    code = main(["evaluate", "--model", str(finished_run), "--max-examples", "4",
                 "--output", str(finished_run)])  # fmt: skip
    assert "is a run folder" in _one_line_error(capsys, code)
    assert _snapshot(finished_run) == before


def test_a_run_of_another_task_is_refused_as_the_start(
    finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["train", "--algo", "bc", "--task", "summarize", *FLAGS, "--model",
                 str(finished_run), "--output-dir", str(tmp_path / "s")])  # fmt: skip
    err = _one_line_error(capsys, code)
    assert "run of the 'descramble' task, not 'summarize'" in err and "--allow-other-task" in err


def test_a_corrupt_weights_file_is_named(
    finished_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(finished_run, broken)
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:4000])  # cut off while saving
    code = main(["evaluate", "--model", str(broken), "--max-examples", "4"])
    err = _one_line_error(capsys, code)
    assert f"{weights}: not a valid safetensors weights file" in err


def _family_flags(algo: str) -> list[str]:
    from seqil.algorithms import FAMILY_ALGORITHMS

    root = Path(__file__).resolve().parents[1] / "tasks" / "multitask" / "families"
    if algo == "em_mixture":
        return ["--family", str(root / "pool_smoke.yaml")]
    if algo == "elirl":
        return ["--family", str(root / "lifelong_smoke.yaml")]
    return ["--family", str(root / "smoke.yaml")] if algo in FAMILY_ALGORITHMS else []


def _all_learners() -> list[str]:
    from seqil.algorithms import list_algorithms

    return list_algorithms()


@pytest.mark.parametrize("algo", _all_learners())
def test_every_learner_is_guarded(
    algo: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The guard is one function every learner calls before any work: `--resume` with
    nothing to resume is refused at once, by every learner, and nothing is written."""
    out = tmp_path / "none"
    code = main(["train", "--algo", algo, *_family_flags(algo), "--output-dir", str(out),
                 "--resume"])  # fmt: skip
    assert "holds no run to continue" in _one_line_error(capsys, code)
    assert not out.exists()
