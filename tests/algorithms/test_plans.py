"""What a run says before it starts: the phases ``--max-steps`` does not bound (DAgger's
and AggreVaTe's roll-ins, DRIL's ensemble), with the flags that shorten them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from seqil.cli.main import main

QUIET = ["--max-eval-examples", "4", "--disable-tqdm", "true", "--report-to", "none"]


def test_dagger_says_how_many_inputs_each_round_rolls_in(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README's DAgger command took 736 s at --max-steps 30: every round rolled in
    all 17.6k sentences, and nothing said so."""
    argv = ["train", "--algo", "dagger", "--rounds", "2", "--max-steps", "2",
            "--rollin-examples", "4", *QUIET, "--output-dir", str(tmp_path / "dagger")]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "dagger: 2 rounds; each rolls in 4 of 444 training inputs (--rollin-examples)" in err
    assert "trains 1, 1 steps" in err and "bound the steps, not the roll-ins" in err


def test_dril_states_its_ensemble_cost_and_that_max_steps_does_not_bound_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README's DRIL command ran 5 members × 12,500 steps even with --max-steps 30."""
    out = tmp_path / "dril"
    argv = ["train", "--algo", "dril", "--ensemble-size", "2", "--ensemble-epochs", "0.05",
            "--max-steps", "1", "--max-train-examples", "64", "--samples-per-source", "2",
            *QUIET, "--output-dir", str(out)]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    said = re.search(r"the ensemble: 2 members × about (\d+) BC steps", err)
    assert said, err
    assert "--ensemble-epochs or --ensemble-size" in err and "--max-steps 1 bounds" in err
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["ensemble_steps"] == 2 * int(said.group(1))  # what it said is what ran
