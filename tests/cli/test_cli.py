"""The command line: instant help, clean errors, the sub-commands on real defaults."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from seqil.cli.main import main


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "seqil.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_help_does_not_import_torch() -> None:
    code = (
        "import sys; from seqil.cli.main import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "assert 'torch' not in sys.modules and 'transformers' not in sys.modules, 'heavy import'"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "demo" in result.stdout and "envs" in result.stdout


def test_malformed_conll_is_a_clean_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.conll"
    bad.write_text("Paris\tB-location\nis\tO\nlovely\n\n", encoding="utf-8")
    result = _run("data", "--task", "ner", "--data", str(bad))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "bad.conll" in result.stderr and "line 3" in result.stderr


def test_jsonl_row_missing_field_is_a_clean_error(tmp_path: Path) -> None:
    bad = tmp_path / "docs.jsonl"
    bad.write_text('{"source": "a b c", "target": "a"}\n{"source": "d e"}\n', encoding="utf-8")
    result = _run("data", "--task", "summarize", "--data", str(bad))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "docs.jsonl" in result.stderr and "target" in result.stderr
    assert "2" in result.stderr  # the row / line


def test_unknown_task_is_a_clean_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "--task", "parsing"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'parsing'" in err and "descramble" in err


def test_data_shows_examples(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "--task", "descramble", "--split", "test", "--show", "2"]) == 0
    out = capsys.readouterr().out
    assert "descramble / test:" in out and out.count("source:") == 2


def test_envs_lists_every_environment(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for env_id in ("seqil/NER-v0", "seqil/Descramble-v0", "seqil/Summarize-v0"):
        assert env_id in out
    assert "Discrete(" in out and "observation source" in out


def test_demo_expert_beats_random(capsys: pytest.CaptureFixture[str]) -> None:
    from seqil.cli.demo import run_demo

    results = run_demo(["descramble", "ner"], episodes=10)
    by = {(r.task, r.policy): r for r in results}
    for task in ("descramble", "ner"):
        assert by[task, "expert"].mean_loss == 0.0
        assert by[task, "random"].mean_loss > 0.0
    assert (
        by["descramble", "expert"].metrics["kendall_tau"]
        > by["descramble", "random"].metrics["kendall_tau"]
    )
    assert "oracle loss" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("flags", "field"),
    [
        (["--learning-rate", "-1"], "learning_rate"),
        (["--num-train-epochs", "0"], "num_train_epochs"),
        (["--per-device-train-batch-size", "0"], "per_device_train_batch_size"),
        (["--weight-decay", "-0.1"], "weight_decay"),
        (["--max-grad-norm", "-1"], "max_grad_norm"),
        (["--warmup-steps", "-5"], "warmup_steps"),
    ],
)
def test_bad_trainer_numbers_are_one_line_errors(
    flags: list[str], field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`seqil train --learning-rate -1` used to end in a torch traceback from AdamW."""
    code = main(["train", "--algo", "bc", *flags, "--output-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("seqil: error: " + field), err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # refused before anything was built


def test_an_empty_evaluation_split_is_refused_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Five sentences leave the default dev split (a tenth of them, rounded) empty: this
    used to train to the end, then fail in the final decode (`Column 'labels' doesn't
    exist`)."""
    data = tmp_path / "five.txt"
    data.write_text("".join(f"the cat sat on mat {i} .\n" for i in range(5)), encoding="utf-8")
    out = tmp_path / "run"
    code = main(["train", "--algo", "bc", "--data", str(data), "--output-dir", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "'validation' split of" in err and "five.txt has no examples" in err
    assert not out.exists()


def test_rollout_names_a_bad_episode_count(capsys: pytest.CaptureFixture[str]) -> None:
    """`--episodes 0` used to say "metric 'bleu': no examples to score"."""
    assert main(["rollout", "--episodes", "0"]) == 2
    assert capsys.readouterr().err.strip() == "seqil: error: --episodes must be >= 1, got 0"


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    import seqil

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"seqil {seqil.__version__}"


def test_train_help_puts_the_learners_options_first(capsys: pytest.CaptureFixture[str]) -> None:
    """It used to print ~700 lines of TrainingArguments with the seqil options last."""
    assert main(["train", "--algo", "dagger", "--help"]) == 0
    text = capsys.readouterr().out
    headings = ["dagger options:", "seqil options (every learner):", "Trainer options ("]
    where = [text.index(h) for h in headings]
    assert where == sorted(where)
    assert where[0] < text.index("--rounds ROUNDS") < where[1]
    assert where[1] < text.index("--task TASK") < where[2] < text.index("--learning_rate")
    assert "aggregation rounds N (default: 4)" in text


def _learners() -> list[str]:
    from seqil.algorithms import list_algorithms

    return list_algorithms()


@pytest.mark.parametrize("algo", _learners())
def test_every_learners_help_prints(algo: str, capsys: pytest.CaptureFixture[str]) -> None:
    """`--algo aggrevate / red / bc_red --help` crashed on a plain "%" in a help text."""
    assert main(["train", "--algo", algo, "--help"]) == 0
    text = capsys.readouterr().out
    assert f"usage: seqil train --algo {algo}" in text and "--output_dir" in text


def test_every_subcommands_help_prints(capsys: pytest.CaptureFixture[str]) -> None:
    from seqil.cli.main import _build_parser

    parser = _build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    assert main(["train", "--help"]) == 0  # the default learner's options (bc)
    assert "usage: seqil train --algo bc" in capsys.readouterr().out
    for name in set(commands) - {"train"}:
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        assert info.value.code == 0, name
        assert f"usage: seqil {name}" in capsys.readouterr().out, name


def test_max_eval_examples_has_one_truth(capsys: pytest.CaptureFixture[str]) -> None:
    """Its help said "(unset: all) (default: 500)"; 0 now means the whole split."""
    from seqil.algorithms.config import parse_config
    from seqil.algorithms.imitation.bc import BCConfig

    assert main(["train", "--algo", "bc", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "at most N examples of eval_split (0: all) (default: 500)" in text
    assert "unset: all) (default: 500" not in text
    assert parse_config(BCConfig, ["--max-eval-examples", "0"]).max_eval_examples is None


def test_rollout_defaults_to_the_single_tasks() -> None:
    """`seqil rollout --episodes 20` (the README's synopsis) failed on the pooled task."""
    from seqil.cli.main import _build_parser
    from seqil.tasks import FAMILY_TASKS

    args = _build_parser().parse_args(["rollout"])
    tasks = args.tasks.split(",")
    assert tasks == ["descramble", "ner", "summarize"] and not set(tasks) & FAMILY_TASKS


def test_evaluate_without_output_says_nothing_was_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "bc"
    assert main(["train", "--algo", "bc", "--max-steps", "2", "--max-eval-examples", "4",
                 "--disable-tqdm", "true", "--output-dir", str(run)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["evaluate", "--model", str(run), "--max-examples", "4"]) == 0
    out = capsys.readouterr().out
    assert "report printed only: add --output DIR" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bc"]
    assert main(["evaluate", "--model", str(run), "--max-examples", "4", "--output", "ev"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    written = sorted(p.name for p in (tmp_path / "ev").iterdir())
    assert last == f"report written to ev: {', '.join(written)}"
    assert "report.json" in written and "error_curves.png" in written
