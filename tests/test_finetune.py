"""The fine-tuning recipe (tasks/finetune.py) and its launchers (tasks/<task>/finetune.py) on
the tiny default model (the offline path): the run folder is a ``seqil train`` folder, and
the library never depends on the recipe."""

from __future__ import annotations

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "tasks" / "finetune.py"
SMALL = ["--max-train-examples", "48", "--max-eval-examples", "16", "--exposure-examples", "8",
         "--epochs", "2", "--batch-size", "16", "--learning-rate", "0.003"]  # fmt: skip
# What save_run writes (besides the model's weights) — the shape of a `seqil train` folder.
RUN_FILES = ("config.json", "config.seqil.json", "metrics.json", "predictions.jsonl", "README.md")


def _env() -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)  # tasks/ must not reach sys.path by the environment
    return env


def _launcher(task: str):
    """The launcher's ``main``, loaded by path without running it as ``__main__``."""
    return runpy.run_path(str(REPO / "tasks" / task / "finetune.py"))["main"]


def _check_run_folder(out: Path, *, task: str, method: str, examples: int) -> dict:
    """The learners' run-folder files, each with what it should hold; returns the metrics."""
    for name in RUN_FILES:
        assert (out / name).is_file(), f"{name} missing from the run folder"
    assert (out / "tokenizer").is_dir()
    assert not (out / "finetune_config.json").exists()  # the recipe's old, own config file
    saved = json.loads((out / "config.seqil.json").read_text())
    assert saved["algo"] == method and saved["task"] == task
    assert saved["max_eval_examples"] == examples and saved["learning_rate"] == 0.003
    records = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
    assert len(records) == examples
    assert {"source", "prediction", "references", "oracle_loss"} <= set(records[0])
    metrics = json.loads((out / "metrics.json").read_text())
    # metrics.json is written last: its presence marks a finished run.
    newest = max(p.stat().st_mtime_ns for p in out.iterdir() if p.name != "metrics.json")
    assert (out / "metrics.json").stat().st_mtime_ns >= newest
    assert metrics["examples"] == examples and 0 <= metrics["fr_error"] <= 1
    assert metrics["oracle_loss"] == pytest.approx(
        sum(r["oracle_loss"] for r in records) / examples
    )
    return metrics


@pytest.mark.parametrize(
    ("task", "method"),
    [("ner", "dagger"), ("descramble", "scheduled_sampling"), ("summarize", "mixed")],
)
def test_launcher_writes_a_learners_run_folder(
    task: str, method: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert _launcher(task)(["--method", method, "--output-dir", str(out), *SMALL]) == 0
    metrics = _check_run_folder(out, task=task, method=method, examples=16)
    assert metrics["train_steps"] == 6  # 48 examples / 16 per batch × 2 epochs
    # The Trainer's log lines, the metrics JSON, then where the run is (it used to be unsaid).
    printed, where = capsys.readouterr().out.rstrip("\n").rsplit("\n", 1)
    assert json.loads(printed[printed.index('{\n  "') :]) == metrics
    assert where == f"run saved in {out} (seqil evaluate --model {out} reports on it)"
    card = (out / "README.md").read_text()
    assert f"trained with `{method}`" in card and f"tasks/{task}/finetune.py" in card
    from transformers import AutoModelForSeq2SeqLM, AutoTokenizer

    AutoModelForSeq2SeqLM.from_pretrained(out)
    AutoTokenizer.from_pretrained(out)


@pytest.fixture(scope="module")
def shared_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One run of the shared recipe as a user types it, from outside the repository."""
    cwd = tmp_path_factory.mktemp("elsewhere")
    done = subprocess.run(
        [sys.executable, str(RECIPE), "--task", "descramble", "--output-dir", "run", *SMALL],
        cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return cwd / "run"


def test_shared_recipe_writes_a_learners_run_folder(shared_run: Path) -> None:
    metrics = _check_run_folder(shared_run, task="descramble", method="bc", examples=16)
    assert metrics["train_steps"] == 6
    command = json.loads((shared_run / "config.seqil.json").read_text())["command"]
    assert command.startswith("python tasks/finetune.py --task descramble")


def test_seqil_evaluate_runs_on_a_finetuning_folder(
    shared_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from seqil.cli.main import main as seqil_main
    from seqil.evaluation import run_evaluation

    # The task, its options and the data come from the folder's config.seqil.json.
    report = run_evaluation(str(shared_run), max_examples=8, progress=False)
    assert report["task"] == "descramble" and report["split"] == "test"
    assert report["model"] == str(shared_run) and report["examples"] == 8
    assert 0 <= report["errors"]["fr_error"] <= 1
    code = seqil_main(
        ["evaluate", "--model", str(shared_run), "--max-examples", "8", "--output",
         str(tmp_path / "report")]
    )  # fmt: skip
    assert code == 0
    assert json.loads((tmp_path / "report" / "report.json").read_text())["task"] == "descramble"


def test_finished_run_is_not_clobbered(
    shared_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = runpy.run_path(str(RECIPE))["main"](
        ["--task", "descramble", "--output-dir", str(shared_run)]
    )
    assert code == 2
    assert "already holds a finished run" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["repo", "elsewhere"])
def test_launcher_help_from_any_directory(where: str, tmp_path: Path) -> None:
    cwd = REPO if where == "repo" else tmp_path
    script = "tasks/ner/finetune.py" if where == "repo" else str(REPO / "tasks/ner/finetune.py")
    done = subprocess.run(
        [sys.executable, script, "--help"], cwd=cwd, env=_env(), capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "tasks/ner/finetune.py" in done.stdout and "--method" in done.stdout
    assert "--task " not in done.stdout  # the launcher fixes the task


def test_bad_input_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = _launcher("ner")(["--data", str(tmp_path / "missing"), "--output-dir", str(tmp_path)])
    assert code == 2
    assert "missing" in capsys.readouterr().err
    code = runpy.run_path(str(RECIPE))["main"](["--task", "nope", "--output-dir", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "unknown task 'nope'" in err and "Traceback" not in err


def test_seqil_imports_without_the_recipes(tmp_path: Path) -> None:
    """Every seqil module imports with tasks/ off the path, and none loads a recipe."""
    probe = f"""
import importlib, pkgutil, sys
from pathlib import Path
tasks = Path({str(REPO / "tasks")!r})
assert not any(Path(p or ".").resolve() in (tasks, tasks.parent) for p in sys.path), sys.path
import seqil
names = [m.name for m in pkgutil.walk_packages(seqil.__path__, "seqil.")]
for name in names:
    importlib.import_module(name)
loaded = [n for n, m in sys.modules.items()
          if tasks in Path(getattr(m, "__file__", None) or "/").resolve().parents]
assert not loaded, loaded
assert "seqil.finetune" not in names
print(len(names))
"""
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, env=_env(), capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert int(done.stdout.split()[-1]) > 20  # the walk really found the package's modules


@pytest.mark.parametrize(
    ("task", "given", "expected"),
    [("ner", None, "span_margin"), ("summarize", None, "rougeL"), ("ner", "span_f1", "span_f1")],
)
def test_mixed_reward_defaults_to_the_tasks(
    task: str, given: str | None, expected: str, tmp_path: Path
) -> None:
    from seqil.algorithms.setup import prepare
    from seqil.callbacks import ExposureBiasCallback, RLLossCallback

    recipe = runpy.run_path(str(RECIPE))
    argv = ["--method", "mixed", "--output-dir", str(tmp_path), "--max-train-examples", "8",
            "--max-eval-examples", "4", *(["--reward", given] if given else [])]  # fmt: skip
    args = recipe["build_parser"](task).parse_args(argv)
    prepared = prepare(recipe["make_config"](args))
    rl, exposure = recipe["method_callbacks"](args, prepared, prepared.train)
    assert isinstance(rl, RLLossCallback) and rl.options.reward == expected
    assert isinstance(exposure, ExposureBiasCallback)


def test_prepare_passes_trust_remote_code_to_the_loaders(
    shared_run: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The recipe's --trust-remote-code reaches the hub loaders through prepare."""
    import seqil.models
    from seqil.algorithms.config import ImitationConfig
    from seqil.algorithms.setup import prepare

    seen: list[tuple[str, bool]] = []
    for name in ("load_model", "load_tokenizer"):
        original = getattr(seqil.models, name)

        def record(path, trust_remote_code=False, _name=name, _original=original):
            seen.append((_name, trust_remote_code))
            return _original(path, trust_remote_code=trust_remote_code)

        monkeypatch.setattr(seqil.models, name, record)
    config = ImitationConfig(
        task="descramble", model=str(shared_run), max_train_examples=4, max_eval_examples=4,
        output_dir=str(shared_run.parent / "unused"),
    )  # fmt: skip
    prepare(config)
    prepare(config, trust_remote_code=True)
    assert seen == [
        ("load_tokenizer", False), ("load_model", False),
        ("load_tokenizer", True), ("load_model", True),
    ]  # fmt: skip
