"""Cell planning, resume (finished cells are skipped), init order and failure records."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import pytest

from seqil.errors import SeqilError
from seqil.study import runner
from seqil.study.config import parse_study
from seqil.study.runner import FAILED_FILE, SCORE_FILE, plan, run_cells

ROOT = Path(__file__).resolve().parents[2]


def study(tmp_path: Path, **changes):
    raw = {
        "output_dir": str(tmp_path / "out"),
        "tasks": {"descramble": {"options": {"max_steps": 7, "learning_rate": 0.01}},
                  "ner": {"data": "../shared/data/wikiann_en",
                          "task_options": {"max_source_length": 9}}},
        "learners": ["bc", {"name": "knn", "init": "bc", "options": {"max_steps": 3}}],
        "seeds": [0, 1],
        "options": {"max_steps": 100, "max_eval_examples": 16, "disable_tqdm": False,
                    "report_to": ["none"]},
    }  # fmt: skip
    raw.update(changes)
    return parse_study(raw, source="s.yaml")


def test_plan_order_folders_and_commands(tmp_path: Path) -> None:
    config = study(tmp_path)
    cells = plan(config, check=False)
    assert [c.name for c in cells] == [
        "descramble/bc/seed-0", "descramble/bc/seed-1", "descramble/knn/seed-0",
        "descramble/knn/seed-1", "ner/bc/seed-0", "ner/bc/seed-1", "ner/knn/seed-0",
        "ner/knn/seed-1",
    ]  # fmt: skip
    out = tmp_path / "out"
    assert all(c.directory == out / c.name for c in cells)
    knn = cells[2]
    assert knn.init_dir == out / "descramble" / "bc" / "seed-0"
    assert knn.config_file == "tasks/descramble/configs/knn.yaml"
    argv = knn.train_argv()

    def value(flag: str) -> str:
        assert argv.count(flag) == 1, flag
        return argv[argv.index(flag) + 1]

    # Precedence: the learner's options over the task's over the study's.
    assert value("--max-steps") == "3" and value("--learning-rate") == "0.01"
    assert value("--max-eval-examples") == "16" and value("--disable-tqdm") == "false"
    assert argv[argv.index("--report-to") + 1] == "none"
    assert value("--model") == str(knn.init_dir) and value("--seed") == "0"
    # --resume only where the cell holds a run to continue (it refuses an empty folder).
    assert value("--output-dir") == str(knn.directory) and "--resume" not in argv
    knn.directory.mkdir(parents=True)
    (knn.directory / "rounds").mkdir()
    assert "--resume" in knn.train_argv()
    assert "--data" not in argv  # the embedded default
    ner = cells[4].train_argv()
    assert ner[ner.index("--data") + 1] == "../shared/data/wikiann_en"
    assert json.loads(ner[ner.index("--task-options") + 1]) == {"max_source_length": 9}
    assert "--model" not in ner and ner[ner.index("--max-steps") + 1] == "100"
    assert cells[0].command().startswith("seqil train --task descramble --algo bc --config ")


def test_a_tasks_learner_options_win_for_that_task_alone(tmp_path: Path) -> None:
    """``tasks.<t>.learner_options.<row>`` (e.g. the BC init's longer budget) sits over the
    study's, the task's and the learner's options, on that task only."""
    config = study(
        tmp_path,
        tasks={"descramble": {"options": {"max_steps": 7},
                              "learner_options": {"bc": {"max_steps": 40},
                                                  "knn": {"learning_rate": 0.5}}},
               "ner": {"options": {"max_steps": 9}}},
    )  # fmt: skip
    steps = {c.name: c.options.get("max_steps") for c in plan(config, check=False)}
    assert steps == {
        "descramble/bc/seed-0": 40, "descramble/bc/seed-1": 40,
        "descramble/knn/seed-0": 3, "descramble/knn/seed-1": 3,  # the learner's own option
        "ner/bc/seed-0": 9, "ner/bc/seed-1": 9, "ner/knn/seed-0": 3, "ner/knn/seed-1": 3,
    }  # fmt: skip
    knn = next(c for c in plan(config, check=False) if c.name == "descramble/knn/seed-0")
    assert knn.options["learning_rate"] == 0.5
    # A finished cell run under other per-learner options is stale, not silently reused.
    assert knn.settings()["options"]["learning_rate"] == 0.5


def test_shares_set_max_train_examples(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(runner, "train_size", lambda task: 1000)
    config = study(tmp_path, train_fraction=[0.1, 1.0], learners=["bc"], seeds=[0],
                   options={"max_train_examples": 400})  # fmt: skip
    cells = plan(config, check=False)
    assert [c.name for c in cells] == ["descramble/train-0.1/bc/seed-0",
                                       "ner/train-0.1/bc/seed-0", "descramble/train-1/bc/seed-0",
                                       "ner/train-1/bc/seed-0"]  # fmt: skip
    # 10 % of the 400 kept by max_train_examples; the full share keeps the option as it is.
    assert [c.options["max_train_examples"] for c in cells] == [40, 40, 400, 400]


def test_plan_checks_learners_and_recipes(tmp_path: Path) -> None:
    config = study(tmp_path, learners=["bc", "no_such_learner"])
    with pytest.raises(SeqilError) as error:
        plan(config)
    assert "learner no_such_learner: no learner 'no_such_learner' is registered" in str(error.value)
    config = study(tmp_path, learners=["bc"], tasks={"descramble": {"config_dir": str(tmp_path)}})
    with pytest.raises(SeqilError, match=r"learner bc, task descramble: no recipe .*bc\.yaml"):
        plan(config)
    plan(study(tmp_path, learners=["bc", "dagger"]))  # both recipes ship


def test_plan_checks_every_cells_options_against_its_learner(tmp_path: Path) -> None:
    """`options: {max_stepz: 3}` used to pass the dry run, then fail in every cell."""
    config = study(tmp_path, options={"max_stepz": 3})
    with pytest.raises(SeqilError) as error:
        plan(config)
    message = str(error.value)
    assert "learner bc, task descramble: unknown config field(s) max_stepz for BCConfig" in message
    assert "learner knn, task ner: unknown config field(s) max_stepz" in message
    bad_type = study(tmp_path, learners=[{"name": "dagger", "options": {"rounds": 2.5}}])
    with pytest.raises(SeqilError, match="learner dagger, task ner: rounds: expected an integer"):
        plan(bad_type)


def test_recipes_resolve_from_the_study_files_project(tmp_path: Path, monkeypatch) -> None:
    """A study file run from outside the checkout used to find no tasks/<task>/configs."""
    raw = {
        "output_dir": str(tmp_path / "out"),
        "tasks": {"descramble": {}},
        "learners": ["bc"],
        "seeds": [0],
    }
    monkeypatch.chdir(tmp_path)
    cells = plan(parse_study(raw, source=str(ROOT / "studies" / "tiny.yaml")))
    assert cells[0].config_file == str(ROOT / "tasks" / "descramble" / "configs" / "bc.yaml")
    with pytest.raises(SeqilError, match=rf"no recipe .*looked from {tmp_path}"):
        plan(parse_study(raw, source=str(tmp_path / "elsewhere.yaml")))


def fake_runner(monkeypatch, fail: set[str] = frozenset()):
    """Replace the cell process: write a score.json (or fail) and record the order."""
    events: list[tuple[str, str]] = []
    lock = threading.Lock()

    def run_one(cell, *, threads, split, max_test_examples):
        with lock:
            events.append(("start", cell.name))
        cell.directory.mkdir(parents=True, exist_ok=True)
        # "end" is recorded before the score file is written: the file is what marks a
        # cell finished (a waiting cell may start the moment it exists), so recording after
        # it let a dependent cell's "start" land before its init's "end" (a flaky order).
        with lock:
            events.append(("end", cell.name))
        if cell.name in fail:
            (cell.directory / "cell.log").write_text("Traceback\nboom\n", encoding="utf-8")
            return 1, 0.0
        score = {"metric": "m", "score": 0.5, "settings": cell.settings()}
        (cell.directory / SCORE_FILE).write_text(json.dumps(score), encoding="utf-8")
        return 0, 0.0

    monkeypatch.setattr(runner, "_run_one", run_one)
    return events


def test_finished_cells_are_skipped(tmp_path: Path, monkeypatch) -> None:
    cells = plan(study(tmp_path), check=False)
    for cell in cells[:3]:  # finished by an earlier invocation
        cell.directory.mkdir(parents=True)
        score = {"metric": "m", "score": 1.0, "settings": cell.settings()}
        (cell.directory / SCORE_FILE).write_text(json.dumps(score), encoding="utf-8")
    events = fake_runner(monkeypatch)
    failures = run_cells(cells, jobs=2, threads=1, split="test", max_test_examples=None,
                         progress=False, log=lambda _: None)  # fmt: skip
    assert failures == {}
    assert sorted(name for kind, name in events if kind == "start") == sorted(
        c.name for c in cells[3:]
    )
    assert all(c.finished and c.status() == "done" for c in cells)
    events.clear()
    run_cells(cells, jobs=2, threads=1, split="test", max_test_examples=None, progress=False)
    assert events == []  # a second invocation runs nothing


def test_init_cells_wait_for_their_init(tmp_path: Path, monkeypatch) -> None:
    cells = plan(study(tmp_path, tasks={"descramble": None}), check=False)
    events = fake_runner(monkeypatch)
    run_cells(cells, jobs=2, threads=1, split="test", max_test_examples=None, progress=False)
    for seed in (0, 1):
        init_end = events.index(("end", f"descramble/bc/seed-{seed}"))
        assert events.index(("start", f"descramble/knn/seed-{seed}")) > init_end


def test_failures_are_recorded_and_the_study_goes_on(tmp_path: Path, monkeypatch) -> None:
    cells = plan(study(tmp_path, tasks={"descramble": None}), check=False)
    events = fake_runner(monkeypatch, fail={"descramble/bc/seed-0"})
    failures = run_cells(cells, jobs=1, threads=1, split="test", max_test_examples=None,
                         progress=False, log=lambda _: None)  # fmt: skip
    assert set(failures) == {"descramble/bc/seed-0", "descramble/knn/seed-0"}
    assert "training exited with status 1" in failures["descramble/bc/seed-0"]
    assert failures["descramble/knn/seed-0"] == "its init cell descramble/bc/seed-0 failed"
    # The other seed's cells ran; the knn cell of the failed seed never started.
    assert ("start", "descramble/knn/seed-1") in events
    assert ("start", "descramble/knn/seed-0") not in events
    record = json.loads((cells[0].directory / FAILED_FILE).read_text(encoding="utf-8"))
    assert record["stage"] == "training" and record["returncode"] == 1
    assert "boom" in record["tail"]
    assert cells[0].status() == "failed" and cells[2].status() == "failed"
    assert cells[1].status() == "done"


def test_stale_cells_are_flagged(tmp_path: Path) -> None:
    cell = plan(study(tmp_path), check=False)[0]
    cell.directory.mkdir(parents=True)
    settings = {**cell.settings(), "options": {"max_steps": 1}}
    (cell.directory / SCORE_FILE).write_text(json.dumps({"settings": settings}), encoding="utf-8")
    assert cell.status() == "stale"
    assert plan(study(tmp_path), check=False)[1].status() == "pending"
    # Scored on another slice of the test split: stale too.
    (cell.directory / SCORE_FILE).write_text(json.dumps({"settings": cell.settings()}))
    assert cell.status() == "done"
    fewer = plan(study(tmp_path, max_test_examples=50), check=False)[0]
    assert fewer.settings()["test"] == {"split": "test", "max_examples": 50}
    assert fewer.status() == "stale"


def test_a_forked_cell_scores_as_the_plain_command_does(tmp_path: Path, monkeypatch) -> None:
    """Cells fork from a server that imported torch once; that must not change a score,
    and the cell's own output must still land in its log."""
    config = study(tmp_path, tasks={"descramble": {"options": {"max_steps": 3}}},
                   learners=["bc"], seeds=[0],
                   options={"max_train_examples": 32, "max_eval_examples": 8,
                            "per_device_train_batch_size": 8, "report_to": ["none"]})  # fmt: skip
    (cell,) = plan(config, check=False)
    results = {}
    for fork in ("1", "0"):
        monkeypatch.setenv("SEQIL_STUDY_FORK", fork)
        # The forked way must really fork here (Linux has a forkserver), else the two
        # ways would be the same plain process and the comparison could not fail.
        assert (runner._warm_context(1) is not None) is (fork == "1")
        failures = run_cells([cell], jobs=1, threads=1, split="test", max_test_examples=8,
                             progress=False, log=lambda _: None)  # fmt: skip
        assert failures == {}, (cell.directory / "cell.log").read_text()
        results[fork] = cell.read_score()
        log = (cell.directory / "cell.log").read_text(encoding="utf-8")
        assert f"{cell.name}: test token_kendall_tau" in log.split("=== ")[-1]
        for name in cell.directory.iterdir():  # trained again from nothing by the next mode
            if name.name != "cell.log":
                shutil.rmtree(name) if name.is_dir() else name.unlink()
    assert results["1"]["test_metrics"] == results["0"]["test_metrics"]
    assert results["1"]["errors"] == results["0"]["errors"]


def test_a_forked_cell_that_crashes_is_a_failure(tmp_path: Path) -> None:
    (cell,) = plan(study(tmp_path, learners=["bc"], seeds=[0], tasks={"descramble": None}),
                   check=False)  # fmt: skip
    cell.directory.mkdir(parents=True)
    (cell.directory / "metrics.json").write_text("{}", encoding="utf-8")  # trained, no model
    failures = run_cells([cell], jobs=1, threads=1, split="test", max_test_examples=4,
                         progress=False, log=lambda _: None)  # fmt: skip
    assert "evaluation exited with status" in failures[cell.name]
    record = json.loads((cell.directory / FAILED_FILE).read_text(encoding="utf-8"))
    assert record["stage"] == "evaluation" and record["returncode"] not in (0, None)
    assert record["tail"]  # the traceback reached the cell's log
