"""Run folders: no finished or partial run is thrown away without being asked."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from seqil.cli.main import main
from seqil.errors import SeqilError
from seqil.runs import check_not_clobbering, partial_run_state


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
    check_not_clobbering(_config(tmp_path, resume=True))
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
