"""Plan and run a study's cells: each a ``seqil train`` run, then its test evaluation.

A cell is one (task, share of the demonstrations, learner, seed); its folder
``OUT/<task>[/train-<share>]/<learner>/seed-<seed>`` is the run folder of
``seqil train --task … --algo … --config tasks/<task>/configs/<algo>.yaml --seed S
--output-dir <cell>`` and also holds, once the test split is evaluated
(``seqil.evaluation.run_evaluation``, report in ``<cell>/test/``), ``score.json``: written
last and atomically, so its presence marks a finished cell and a rerun skips it (resume). A
cell killed while training resumes with ``--resume``; one killed while evaluating is only
evaluated again. Each cell runs in its own process, ``jobs`` at a time, each with
``threads`` CPU threads: the process of ``python -m seqil.study.runner CELL.json``, forked
from a server that has imported torch and transformers once (``SEQIL_STUDY_FORK=0`` starts
each cell as that command instead). A failing cell writes ``failed.json`` (stage, exit
status, the end of its log) and the study goes on.

See docs/design.md §11.1.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from threading import Lock
from typing import Any

from seqil.errors import SeqilError
from seqil.runs import has_run_state
from seqil.study.config import LearnerSpec, StudyConfig, TaskSpec

SCORE_FILE = "score.json"
FAILED_FILE = "failed.json"
CELL_FILE = "cell.json"
LOG_FILE = "cell.log"
SCORE_FORMAT = "seqil.study_cell"
SCORE_VERSION = 1
_SERVER_LOCK = Lock()


@dataclass(frozen=True)
class Cell:
    """One (task, share, learner, seed) of a study and where it lives."""

    task: TaskSpec
    learner: LearnerSpec
    seed: int
    fraction: float
    directory: Path
    config_file: str
    options: dict[str, Any] = field(default_factory=dict)
    init_dir: Path | None = None
    name: str = ""
    test_split: str = "test"
    max_test_examples: int | None = None

    # ------------------------------------------------------------------ state on disk
    @property
    def finished(self) -> bool:
        return (self.directory / SCORE_FILE).is_file()

    @property
    def trained(self) -> bool:
        return (self.directory / "metrics.json").is_file()

    @property
    def failed(self) -> bool:
        return (self.directory / FAILED_FILE).is_file() and not self.finished

    def status(self) -> str:
        """``done``, ``stale`` (done under other settings), ``failed``, ``trained`` (not yet
        evaluated), ``started`` (killed while training) or ``pending``."""
        if self.finished:
            return "done" if self.read_score().get("settings") == self.settings() else "stale"
        if self.failed:
            return "failed"
        if self.trained:
            return "trained"
        return "started" if (self.directory / "config.seqil.json").exists() else "pending"

    def read_score(self) -> dict[str, Any]:
        return json.loads((self.directory / SCORE_FILE).read_text(encoding="utf-8"))

    def read_failure(self) -> dict[str, Any]:
        try:
            return json.loads((self.directory / FAILED_FILE).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return {}

    # ------------------------------------------------------------------ what runs
    def settings(self) -> dict[str, Any]:
        """What decides the cell's result (paths aside): compared with a finished cell's
        ``score.json`` to flag cells run under other settings than the config now gives."""
        return {
            "task": self.task.task,
            "algo": self.learner.algo,
            "config": self.config_file,
            "seed": self.seed,
            "data": self.task.data,
            "task_options": dict(self.task.task_options),
            "options": dict(self.options),
            "init": self.learner.init,
            # The scored examples too: a cell scored on another test slice is not comparable.
            "test": {"split": self.test_split, "max_examples": self.max_test_examples},
        }

    def train_argv(self) -> list[str]:
        """The ``seqil train`` arguments of this cell."""
        argv = [
            "--task", self.task.task, "--algo", self.learner.algo, "--config", self.config_file,
            "--seed", str(self.seed), "--output-dir", str(self.directory),
        ]  # fmt: skip
        if has_run_state(self.directory):  # a killed cell continues; --resume needs a run
            argv.append("--resume")
        if self.task.data:
            argv += ["--data", self.task.data]
        if self.task.task_options:
            argv += ["--task-options", json.dumps(dict(self.task.task_options), sort_keys=True)]
        if self.init_dir is not None:
            argv += ["--model", str(self.init_dir)]
        # A cell's log is a file: no progress bars there unless an option asks for them.
        for key, value in {"disable_tqdm": True, **self.options}.items():
            flag = "--" + key.replace("_", "-")
            if isinstance(value, bool):
                argv += [flag, "true" if value else "false"]
            elif isinstance(value, list):
                argv += [flag, *(str(v) for v in value)]
            elif isinstance(value, dict):
                argv += [flag, json.dumps(value, sort_keys=True)]
            else:
                argv += [flag, str(value)]
        return argv

    def command(self) -> str:
        return shlex.join(["seqil", "train", *self.train_argv()])


def share_label(fraction: float) -> str:
    """``train-0.1``: the folder (and report) name of a share of the demonstrations."""
    return f"train-{fraction:g}"


def plan(config: StudyConfig, *, check: bool = True) -> list[Cell]:
    """Every cell of the study, in a fixed order (share, task, learner, seed).

    With ``check``, every learner must be registered (``seqil train --algo``) and have its
    YAML recipe for every task; all problems are reported at once, before anything runs.
    Shares below 1 load each task's training split once to count it.
    """
    if check:
        _check_runnable(config)
    out = Path(config.output_dir)
    sizes: dict[str, int] = {}
    cells = []
    for fraction in config.train_fractions:
        for task in config.tasks:
            for learner in config.learners:
                options = task.cell_options(config.options, learner)
                if fraction < 1:
                    if task.name not in sizes:
                        sizes[task.name] = train_size(task)
                    base = sizes[task.name]
                    if options.get("max_train_examples") is not None:
                        base = min(base, int(options["max_train_examples"]))
                    options["max_train_examples"] = max(1, round(fraction * base))
                base_dir = out / task.name
                if config.shares_in_paths:
                    base_dir = base_dir / share_label(fraction)
                directory = base_dir / learner.name
                for seed in config.seeds:
                    init_dir = None
                    if learner.init is not None:
                        init_dir = base_dir / learner.init / f"seed-{seed}"
                    cells.append(
                        Cell(
                            task=task,
                            learner=learner,
                            seed=seed,
                            fraction=fraction,
                            directory=directory / f"seed-{seed}",
                            config_file=recipe_path(task, learner, config.path),
                            options=options,
                            init_dir=init_dir,
                            name=str((directory / f"seed-{seed}").relative_to(out)),
                            test_split=config.test_split,
                            max_test_examples=config.max_test_examples,
                        )
                    )
    return cells


def recipe_path(task: TaskSpec, learner: LearnerSpec, study_path: str | None = None) -> str:
    """The learner's YAML recipe for a task: ``<config_dir>/<algo>.yaml`` unless set.

    A relative recipe that is not found from the working directory is looked for from the
    study file's folder and each folder above it (the project a study file ships in, e.g.
    ``studies/talk.yaml`` beside ``tasks/``), so a study runs from outside its checkout."""
    if learner.config is None:
        recipe = str(Path(task.config_dir) / f"{learner.algo}.yaml")
    else:
        recipe = learner.config.format(task=task.task, config_dir=task.config_dir)
    if Path(recipe).is_absolute() or Path(recipe).is_file() or study_path is None:
        return recipe
    for folder in Path(study_path).resolve().parents:
        if (folder / recipe).is_file():
            return str(folder / recipe)
    return recipe


def train_size(task: TaskSpec) -> int:
    """Rows of a task's training split (as ``seqil train`` loads it)."""
    from seqil.tasks import get_task

    the_task = get_task(task.task, **dict(task.task_options))
    source: Any = None
    if task.data:
        parts = [p.strip() for p in task.data.split(",") if p.strip()]
        source = parts if len(parts) > 1 else parts[0]
    return len(the_task.load(source, split="train"))


def _check_runnable(config: StudyConfig) -> None:
    from transformers import HfArgumentParser

    from seqil.algorithms import get_algorithm, list_algorithms
    from seqil.algorithms.config import check_values

    known = set(list_algorithms())
    problems = []
    for learner in config.learners:
        if learner.algo not in known:
            problems.append(f"learner {learner.name}: no learner {learner.algo!r} is registered "
                            f"(seqil train --algo; known: {', '.join(sorted(known))})")  # fmt: skip
            continue
        config_class, _ = get_algorithm(learner.algo)
        parser = HfArgumentParser(config_class)
        for task in config.tasks:
            where = f"learner {learner.name}, task {task.name}"
            recipe = recipe_path(task, learner, config.path)
            if not Path(recipe).is_file():
                study_dir = Path(config.path).resolve().parent if config.path else None
                looked = f" (looked from {Path.cwd()}" + (
                    f" and from {study_dir} and the folders above it)" if study_dir else ")"
                )
                problems.append(f"{where}: no recipe {recipe}{looked}")
            # Each cell's options, checked as seqil train would check them: a misspelt
            # field or a wrong type fails here, not in every cell at run time.
            options = task.cell_options(config.options, learner)
            try:
                check_values(parser, config_class, options, where)
            except SeqilError as error:
                problems.append(str(error))
    if problems:
        raise SeqilError(
            f"{config.path}: the study cannot run every cell:\n  " + "\n  ".join(problems)
        )


# ---------------------------------------------------------------------- running cells
def run_cells(
    cells: Sequence[Cell],
    *,
    jobs: int,
    threads: int,
    split: str,
    max_test_examples: int | None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, str]:
    """Run every cell without a ``score.json``, ``jobs`` at a time; a cell whose ``init``
    cell is not finished waits for it. Returns {cell name: why it failed} (empty: all done).
    """
    from tqdm.auto import tqdm

    todo = [c for c in cells if not c.finished]
    by_dir = {c.directory: c for c in cells}
    failures: dict[str, str] = {}
    if not todo:
        return failures
    bar = tqdm(total=len(todo), desc="study cells", unit="cell", disable=not progress)
    say = bar.write if progress else log
    running: dict[Future[tuple[int, float]], Cell] = {}
    failed_dirs: set[Path] = set()
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        while todo or running:
            for cell in list(todo):
                if len(running) >= jobs:
                    break
                init = by_dir.get(cell.init_dir) if cell.init_dir is not None else None
                if cell.init_dir is not None and init is None and not _done(cell.init_dir):
                    reason = f"its init run {cell.init_dir} is not part of this study's plan"
                elif init is not None and init.directory in failed_dirs:
                    reason = f"its init cell {init.name} failed"
                elif init is not None and not init.finished:
                    continue  # waits for its init cell
                else:
                    todo.remove(cell)
                    future = pool.submit(
                        _run_one, cell, threads=threads, split=split,
                        max_test_examples=max_test_examples,
                    )  # fmt: skip
                    running[future] = cell
                    continue
                todo.remove(cell)
                failed_dirs.add(cell.directory)
                failures[cell.name] = reason
                _write_failure(cell, stage="init", returncode=None, tail=reason)
                say(f"  failed   {cell.name}: {reason}")
                bar.update(1)
            if not running:
                # Nothing runs, so no waiting cell's init can still finish (it cannot happen
                # with an acyclic plan; kept so that a bug cannot spin here forever).
                for cell in todo:
                    failures[cell.name] = "its init cell never finished"
                    _write_failure(cell, stage="init", returncode=None, tail=failures[cell.name])
                    bar.update(1)
                break
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in finished:
                cell = running.pop(future)
                returncode, seconds = future.result()
                if returncode == 0 and cell.finished:
                    score = cell.read_score()
                    say(f"  done     {cell.name}: {score['metric']} {score['score']:.4f} "
                        f"({seconds:.0f} s)")  # fmt: skip
                else:
                    failed_dirs.add(cell.directory)
                    stage = "evaluation" if cell.trained else "training"
                    tail = _tail(cell.directory / LOG_FILE)
                    _write_failure(cell, stage=stage, returncode=returncode, tail=tail)
                    failures[cell.name] = (
                        f"{stage} exited with status {returncode}; see {cell.directory / LOG_FILE}"
                    )
                    say(f"  failed   {cell.name}: {failures[cell.name]}")
                bar.update(1)
    bar.close()
    return failures


def _done(directory: Path) -> bool:
    return (directory / SCORE_FILE).is_file()


def _run_one(
    cell: Cell, *, threads: int, split: str, max_test_examples: int | None
) -> tuple[int, float]:
    """Run one cell's process (train if needed, then evaluate); (exit status, seconds)."""
    cell.directory.mkdir(parents=True, exist_ok=True)
    (cell.directory / FAILED_FILE).unlink(missing_ok=True)
    spec = {
        "name": cell.name,
        "task": cell.task.name,
        "seqil_task": cell.task.task,
        "learner": cell.learner.name,
        "algo": cell.learner.algo,
        "seed": cell.seed,
        "train_fraction": cell.fraction,
        "metric": cell.task.metric,
        "run_dir": str(cell.directory),
        "train_argv": cell.train_argv(),
        "settings": cell.settings(),
        "split": split,
        "max_examples": max_test_examples,
        "threads": threads,
    }
    from seqil.runs import write_json_atomic

    write_json_atomic(cell.directory / CELL_FILE, spec)
    cell_file, log_file = cell.directory / CELL_FILE, cell.directory / LOG_FILE
    started = time.perf_counter()
    with log_file.open("a", encoding="utf-8") as handle:
        handle.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {cell.command()}\n")
    context = _warm_context(threads)
    if context is None:
        env = {**os.environ, **_thread_env(threads), "PYTHONUNBUFFERED": "1"}
        with log_file.open("a", encoding="utf-8") as handle:
            returncode = subprocess.run(
                [sys.executable, "-m", "seqil.study.runner", str(cell_file)],
                stdout=handle, stderr=subprocess.STDOUT, env=env, check=False,
            ).returncode  # fmt: skip
    else:
        process = context.Process(
            target=_cell_process, args=(str(cell_file), str(log_file), threads),
            name=cell.name,
        )  # fmt: skip
        process.start()
        process.join()
        returncode = process.exitcode if process.exitcode is not None else 1
    return returncode, time.perf_counter() - started


# Importing torch, transformers and seqil's trainer costs ~7 s, a fifth of a short cell.
# Cells are forked from one server that has imported them once (a fresh process per cell
# all the same: a crash or a leak stays in its cell, and module state starts clean).
_PRELOAD = (
    "torch", "transformers", "seqil.cli.main", "seqil.algorithms.trainer",
    "seqil.algorithms.reward_learning.token_rl", "seqil.evaluation", "seqil.tasks",
    "seqil.study.runner",
)  # fmt: skip


def _thread_env(threads: int) -> dict[str, str]:
    return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
            "TOKENIZERS_PARALLELISM": "false"}  # fmt: skip


def _warm_context(threads: int) -> Any:
    """The forkserver context the cells start from, its server started (once per process)
    with the cells' thread settings in its environment; None where the platform has no
    forkserver (each cell is then a plain ``python -m seqil.study.runner`` process)."""
    import multiprocessing
    from multiprocessing import forkserver

    if os.environ.get("SEQIL_STUDY_FORK", "1") == "0":
        return None
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return None
    context = multiprocessing.get_context("forkserver")
    with _SERVER_LOCK:
        saved = {key: os.environ.get(key) for key in _thread_env(threads)}
        os.environ.update(_thread_env(threads))
        try:
            context.set_forkserver_preload(list(_PRELOAD))
            forkserver.ensure_running()
        finally:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
    return context


def _cell_process(cell_file: str, log_file: str, threads: int) -> None:
    """A forked cell: its output to the cell's log, its thread count, then ``main``."""
    sys.stdout.flush()
    sys.stderr.flush()
    with open(log_file, "a", encoding="utf-8") as handle:
        os.dup2(handle.fileno(), 1)
        os.dup2(handle.fileno(), 2)
    sys.stdout.reconfigure(line_buffering=True)
    sys.stderr.reconfigure(line_buffering=True)
    os.environ.update(_thread_env(threads))
    import torch

    torch.set_num_threads(threads)
    sys.exit(main([cell_file]))


def _write_failure(cell: Cell, *, stage: str, returncode: int | None, tail: str) -> None:
    from seqil.runs import write_json_atomic

    cell.directory.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        cell.directory / FAILED_FILE,
        {"stage": stage, "returncode": returncode, "log": str(cell.directory / LOG_FILE),
         "tail": tail, "time": time.strftime("%Y-%m-%d %H:%M:%S")},
    )  # fmt: skip


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def tokenizer_digest(run_dir: str | os.PathLike[str]) -> str | None:
    """SHA-256 of a run's saved tokenizer: cells of one task must share a vocabulary for
    the task's normalisation anchors (measured with one run's tokenizer) to apply to all.
    A cell exported without its tokenizer (``seqil study --export``) has the digest its
    ``score.json`` recorded."""
    for candidate in (Path(run_dir) / "tokenizer" / "tokenizer.json",
                      Path(run_dir) / "tokenizer.json"):  # fmt: skip
        if candidate.is_file():
            return hashlib.sha256(candidate.read_bytes()).hexdigest()
    try:
        recorded = json.loads((Path(run_dir) / SCORE_FILE).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return recorded.get("tokenizer_digest") if isinstance(recorded, dict) else None


# ---------------------------------------------------------------------- one cell's process
def run_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Train the cell unless its run is finished, evaluate it on the test split and write
    ``score.json`` (what ``python -m seqil.study.runner CELL.json`` does)."""
    from seqil.runs import write_json_atomic

    run = Path(spec["run_dir"])
    started = time.perf_counter()
    if not (run / "metrics.json").is_file():
        from seqil.cli.main import main as seqil_main

        code = seqil_main(["train", *spec["train_argv"]])
        if code:
            raise SystemExit(code)  # seqil train printed why
    train_seconds = time.perf_counter() - started

    import torch
    from transformers.utils import logging as hf_logging

    from seqil.algorithms.trainer import OTHER_STEP_KEYS
    from seqil.evaluation import run_evaluation

    torch.set_num_threads(int(spec.get("threads") or 1))
    hf_logging.set_verbosity_error()
    started = time.perf_counter()
    report = run_evaluation(
        str(run), split=spec["split"], max_examples=spec["max_examples"],
        output=str(run / "test"), progress=False,
    )  # fmt: skip
    from seqil.evaluation import LATTICE_DECODE

    greedy = report["metrics"]["greedy"]
    metric = spec["metric"]
    if metric not in greedy:
        raise SeqilError(
            f"metric {metric!r} is not among the test metrics of {run}: {', '.join(sorted(greedy))}"
        )
    trained = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
    score = {
        "format": SCORE_FORMAT,
        "version": SCORE_VERSION,
        **{key: spec[key] for key in ("name", "task", "seqil_task", "learner", "algo", "seed",
                                      "train_fraction", "metric", "split", "settings")},
        "score": float(greedy[metric]),
        "test_metrics": greedy,
        # A MaxEnt IRL run's lattice policy (its reward's CRF), scored on the same rows.
        **({"lattice_metrics": report["metrics"][LATTICE_DECODE]}
           if LATTICE_DECODE in report["metrics"] else {}),
        "errors": report.get("errors", {}),
        "examples": report.get("examples"),
        "train_steps": trained.get("train_steps"),
        # Every gradient step that went into the cell: its init's, DRIL's ensemble's,
        # RED's pre-fit's (seqil.algorithms.trainer.step_totals).
        "total_steps": trained.get("total_steps", trained.get("train_steps")),
        **{key: trained[key] for key in OTHER_STEP_KEYS if key in trained},
        "train_seconds": train_seconds,
        "eval_seconds": time.perf_counter() - started,
        "tokenizer_digest": tokenizer_digest(run),
        "command": shlex.join(["seqil", "train", *spec["train_argv"]]),
    }  # fmt: skip
    write_json_atomic(run / SCORE_FILE, score)
    print(f"{spec['name']}: test {metric} {score['score']:.4f}")
    return score


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) != 1:
        print("usage: python -m seqil.study.runner CELL.json", file=sys.stderr)
        return 2
    try:
        run_cell(json.loads(Path(argv[0]).read_text(encoding="utf-8")))
    except SeqilError as error:
        print(f"seqil: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
