"""A study's configuration: tasks × learners × seeds (× shares of the demonstrations).

The YAML file (``seqil study --config study.yaml``; docs/design.md §11.1) is parsed once into
a frozen :class:`StudyConfig`, validated field by field: every mistake is a ``SeqilError``
that names the field (``tasks.ner.metric``, ``learners[3].init`` …) and says what was
expected, before any cell starts — a study runs for hours, so a typo must not surface in
its last cell. Paths in the file (data, output, config folders) are relative to the
working directory, as they are for ``seqil train``.

Only names are checked here (task names against the task registry, learner names for
their spelling); whether every learner is registered and has a YAML recipe for every task
is checked when the cells are planned (``seqil.study.runner.plan``), because a study file
may be written before its learners land.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from seqil.algorithms import canonical_name
from seqil.errors import SeqilError

#: The headline (test) metric of each task when the study names none: the per-example
#: score the task READMEs report (token Kendall τ on the encoded reference for descrambling,
#: which no ordering can lose to ``<unk>`` or truncation; span F1 for NER; ROUGE-L).
DEFAULT_METRICS = {"ner": "span_f1", "descramble": "token_kendall_tau", "summarize": "rougeL"}

#: ``seqil train`` fields a cell sets itself: giving them as options would fight the grid.
RESERVED_OPTIONS = frozenset(
    {"task", "algo", "seed", "output_dir", "data", "dataset", "task_options", "resume", "config"}
)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_FIELDS = {
    "name", "output_dir", "tasks", "learners", "seeds", "options", "train_fraction", "jobs",
    "threads", "test_split", "max_test_examples", "bootstrap_reps", "profile_reps",
    "improvement_reps",
    "bootstrap_seed", "anchor_seeds", "learnt_margin", "rank_unlearnt",
}  # fmt: skip
_TASK_FIELDS = {
    "task", "data", "task_options", "metric", "config_dir", "options", "learner_options",
}  # fmt: skip
_LEARNER_FIELDS = {"name", "algo", "config", "options", "init"}
_SPLITS = ("train", "validation", "test")


@dataclass(frozen=True)
class TaskSpec:
    """One task of the study.

    Attributes:
        name: the task's label in the study (its key in ``tasks:``; a folder name).
        task: the seqil task (``ner``, ``descramble``, ``summarize``); default: ``name``.
        data: local data path(s), comma-separated; None: the task's embedded default.
        task_options: task options (``--task-options`` of ``seqil train``).
        metric: the headline test metric, a key of the evaluation's greedy metrics.
        config_dir: where the learners' YAML recipes are (``<config_dir>/<algo>.yaml``).
        options: training options for this task's cells (over the study's ``options``).
        learner_options: {learner row: options} for this task alone, over everything else
            (e.g. the BC init row's longer step budget on one task).
    """

    name: str
    task: str
    data: str | None = None
    task_options: Mapping[str, Any] = field(default_factory=dict)
    metric: str = ""
    config_dir: str = ""
    options: Mapping[str, Any] = field(default_factory=dict)
    learner_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def cell_options(self, study: Mapping[str, Any], learner: LearnerSpec) -> dict[str, Any]:
        """A cell's training options: the study's, then the task's, the learner's and the
        task's options for that learner, each over the ones before."""
        return {
            **study,
            **self.options,
            **learner.options,
            **self.learner_options.get(learner.name, {}),
        }


@dataclass(frozen=True)
class LearnerSpec:
    """One learner (a row of the study).

    Attributes:
        name: the row's name (a folder name; ``bc_gail`` pairs with ``gail``).
        algo: the ``seqil train --algo`` learner; default: ``name``.
        config: the YAML recipe, a path that may hold ``{task}`` (the seqil task) and
            ``{config_dir}``; default ``{config_dir}/<algo>.yaml``.
        options: training options for this row (over the study's and the task's).
        init: another row of the study whose run of the same task, seed and share this
            row starts from (``--model``): e.g. the lazy learners' frozen BC encoder.
    """

    name: str
    algo: str
    config: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    init: str | None = None


@dataclass(frozen=True)
class StudyConfig:
    """A whole study (see the module docstring and docs/design.md §11.1 for each field).

    ``options`` reach every cell's ``seqil train`` (e.g. ``max_steps`` for equal steps,
    ``max_train_examples``, ``max_eval_examples``, ``learning_rate``); a task's ``options``
    override them for that task, a learner's ``options`` override both. Each share of
    ``train_fractions`` below 1 sets ``max_train_examples`` to that share of the training
    split (after any ``max_train_examples`` option).
    """

    output_dir: str
    tasks: tuple[TaskSpec, ...]
    learners: tuple[LearnerSpec, ...]
    seeds: tuple[int, ...]
    name: str = "study"
    options: Mapping[str, Any] = field(default_factory=dict)
    train_fractions: tuple[float, ...] = (1.0,)
    jobs: int = 1
    threads: int = 1
    test_split: str = "test"
    max_test_examples: int | None = None
    bootstrap_reps: int = 10_000
    profile_reps: int = 2_000
    improvement_reps: int = 2_000
    bootstrap_seed: int = 0
    anchor_seeds: int = 3
    learnt_margin: float = 0.05
    rank_unlearnt: bool = False
    """Rank and aggregate a task where BC is not above its strongest floor anyway (a smoke
    study of the harness, whose numbers mean nothing); by default such a task ranks nothing."""
    path: str | None = None

    def task(self, name: str) -> TaskSpec:
        for spec in self.tasks:
            if spec.name == name:
                return spec
        raise SeqilError(f"the study has no task {name!r}")

    def learner(self, name: str) -> LearnerSpec:
        for spec in self.learners:
            if spec.name == name:
                return spec
        raise SeqilError(f"the study has no learner {name!r}")

    @property
    def shares_in_paths(self) -> bool:
        """Whether cell folders carry a ``train-<share>`` level (only when shares are set)."""
        return self.train_fractions != (1.0,)


def default_jobs() -> int:
    """min(cores, 2): each cell is a single-threaded training process by default."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, 2))


def load_study(path: str | os.PathLike[str], **overrides: Any) -> StudyConfig:
    """Read and validate a study YAML file; ``overrides`` (``output_dir``, ``jobs``) win."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise SeqilError(f"{path}: no such study file")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        raise SeqilError(f"{path}: not valid YAML ({error})") from None
    return parse_study(raw, source=str(path), **overrides)


def parse_study(raw: Any, *, source: str = "study", **overrides: Any) -> StudyConfig:
    """Validate a study given as a dict (the parsed YAML); see :func:`load_study`."""
    from seqil.tasks import list_tasks

    def fail(where: str, problem: str) -> SeqilError:
        return SeqilError(f"{source}: {where}: {problem}")

    if not isinstance(raw, dict):
        raise SeqilError(f"{source}: expected a mapping of study fields, got {type(raw).__name__}")
    raw = {**raw, **{k: v for k, v in overrides.items() if v is not None}}
    unknown = sorted(set(raw) - _TOP_FIELDS)
    if unknown:
        raise fail(unknown[0], f"unknown field; expected one of: {', '.join(sorted(_TOP_FIELDS))}")
    for required in ("output_dir", "tasks", "learners", "seeds"):
        if raw.get(required) in (None, "", [], {}):
            raise fail(required, "required (and must not be empty)")

    name = _string(raw.get("name", "study"), "name", fail)
    output_dir = _string(raw["output_dir"], "output_dir", fail)
    options = _options(raw.get("options", {}), "options", fail)

    # Tasks: a mapping label -> spec (or null), or a list of labels.
    tasks_raw = raw["tasks"]
    if isinstance(tasks_raw, list):
        tasks_raw = {_string(t, "tasks[]", fail): None for t in tasks_raw}
    if not isinstance(tasks_raw, dict):
        raise fail("tasks", "expected a mapping of task labels to their settings, or a list")
    known_tasks = list_tasks()
    tasks = []
    for label, spec in tasks_raw.items():
        where = f"tasks.{label}"
        label = _name(label, where, fail)
        spec = {} if spec is None else spec
        if not isinstance(spec, dict):
            raise fail(where, f"expected a mapping of {', '.join(sorted(_TASK_FIELDS))}")
        bad = sorted(set(spec) - _TASK_FIELDS)
        if bad:
            raise fail(
                f"{where}.{bad[0]}",
                f"unknown field; expected one of: {', '.join(sorted(_TASK_FIELDS))}",
            )
        task_name = _string(spec.get("task", label), f"{where}.task", fail)
        if task_name not in known_tasks:
            raise fail(f"{where}.task", f"unknown task {task_name!r}; expected one of: "
                       f"{', '.join(known_tasks)}")  # fmt: skip
        metric = spec.get("metric", DEFAULT_METRICS.get(task_name))
        if not metric:
            raise fail(f"{where}.metric", f"required: the task {task_name!r} has no default")
        data = spec.get("data")
        if isinstance(data, list):
            data = ",".join(_string(d, f"{where}.data[]", fail) for d in data)
        if data is not None:
            data = _string(data, f"{where}.data", fail)
        task_options = spec.get("task_options") or {}
        if not isinstance(task_options, dict):
            raise fail(f"{where}.task_options", "expected a mapping of task option names to values")
        tasks.append(
            TaskSpec(
                name=label,
                task=task_name,
                data=data,
                task_options=dict(task_options),
                metric=_string(metric, f"{where}.metric", fail),
                config_dir=_string(
                    spec.get("config_dir", f"tasks/{task_name}/configs"),
                    f"{where}.config_dir",
                    fail,
                ),
                options=_options(spec.get("options") or {}, f"{where}.options", fail),
                learner_options=_learner_options(
                    spec.get("learner_options") or {}, f"{where}.learner_options", fail
                ),
            )
        )

    # Learners: names, or mappings with a name.
    learners_raw = raw["learners"]
    if not isinstance(learners_raw, list):
        raise fail("learners", "expected a list of learner names or {name: …} mappings")
    learners = []
    for i, spec in enumerate(learners_raw):
        where = f"learners[{i}]"
        if isinstance(spec, str):
            spec = {"name": spec}
        if not isinstance(spec, dict):
            raise fail(where, "expected a learner name or a mapping with 'name'")
        bad = sorted(set(spec) - _LEARNER_FIELDS)
        if bad:
            raise fail(f"{where}.{bad[0]}", f"unknown field; expected one of: "
                       f"{', '.join(sorted(_LEARNER_FIELDS))}")  # fmt: skip
        if "name" not in spec:
            raise fail(f"{where}.name", "required")
        # A learner's name in either spelling (bc-gail or bc_gail) is the registry's.
        learner_name = canonical_name(_name(spec["name"], f"{where}.name", fail))
        algo = canonical_name(_name(spec.get("algo", learner_name), f"{where}.algo", fail))
        init = spec.get("init")
        init = None if init is None else canonical_name(_name(init, f"{where}.init", fail))
        config = spec.get("config")
        learners.append(
            LearnerSpec(
                name=learner_name,
                algo=algo,
                config=None if config is None else _string(config, f"{where}.config", fail),
                options=_options(spec.get("options") or {}, f"{where}.options", fail),
                init=init,
            )
        )
    _check_unique([t.name for t in tasks], "tasks", fail)
    _check_unique([learner.name for learner in learners], "learners", fail)
    names = {learner.name for learner in learners}
    for i, learner in enumerate(learners):
        if learner.init is not None and learner.init not in names:
            raise fail(f"learners[{i}].init", f"{learner.init!r} is not a learner of this study")
        if learner.init is not None and "model" in {**options, **learner.options}:
            raise fail(f"learners[{i}].init", "starts from another row: no 'model' option too")
    _check_acyclic(learners, fail)
    for task in tasks:
        for row in task.learner_options:
            if canonical_name(row) not in names:
                raise fail(f"tasks.{task.name}.learner_options.{row}",
                           f"{row!r} is not a learner of this study")  # fmt: skip

    seeds_raw = raw["seeds"]
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool):
        seeds_raw = list(range(seeds_raw))  # `seeds: 5` means 0..4
    if not isinstance(seeds_raw, list):
        raise fail("seeds", "expected a list of integers (or a count)")
    seeds = tuple(_integer(s, "seeds[]", fail, minimum=0) for s in seeds_raw)
    _check_unique([str(s) for s in seeds], "seeds", fail)

    fractions_raw = raw.get("train_fraction", [1.0])
    if not isinstance(fractions_raw, list):
        fractions_raw = [fractions_raw]
    fractions = []
    for value in fractions_raw:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 1:
            raise fail("train_fraction", f"expected shares in (0, 1], got {value!r}")
        fractions.append(float(value))
    _check_unique([repr(f) for f in fractions], "train_fraction", fail)

    test_split = _string(raw.get("test_split", "test"), "test_split", fail)
    if test_split not in _SPLITS:
        raise fail("test_split", f"expected one of {', '.join(_SPLITS)}, got {test_split!r}")
    max_test = raw.get("max_test_examples")
    margin = raw.get("learnt_margin", 0.05)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)):
        raise fail("learnt_margin", f"expected a number, got {margin!r}")
    return StudyConfig(
        name=name,
        output_dir=output_dir,
        tasks=tuple(tasks),
        learners=tuple(learners),
        seeds=seeds,
        options=options,
        train_fractions=tuple(sorted(fractions)),
        jobs=_integer(raw.get("jobs", default_jobs()), "jobs", fail, minimum=1),
        threads=_integer(raw.get("threads", 1), "threads", fail, minimum=1),
        test_split=test_split,
        max_test_examples=(
            None if max_test is None else _integer(max_test, "max_test_examples", fail, minimum=1)
        ),
        bootstrap_reps=_integer(raw.get("bootstrap_reps", 10_000), "bootstrap_reps", fail, 10),
        profile_reps=_integer(raw.get("profile_reps", 2_000), "profile_reps", fail, 10),
        improvement_reps=_integer(raw.get("improvement_reps", 2_000), "improvement_reps", fail, 10),
        bootstrap_seed=_integer(raw.get("bootstrap_seed", 0), "bootstrap_seed", fail, 0),
        anchor_seeds=_integer(raw.get("anchor_seeds", 3), "anchor_seeds", fail, 1),
        learnt_margin=float(margin),
        rank_unlearnt=_boolean(raw.get("rank_unlearnt", False), "rank_unlearnt", fail),
        path=source,
    )


# ---------------------------------------------------------------------- field checks
def _boolean(value: Any, where: str, fail: Any) -> bool:
    if not isinstance(value, bool):
        raise fail(where, f"expected true or false, got {value!r}")
    return value


def _string(value: Any, where: str, fail: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise fail(where, f"expected a non-empty string, got {value!r}")
    return value.strip()


def _name(value: Any, where: str, fail: Any) -> str:
    value = _string(value, where, fail)
    if not _NAME.match(value):
        raise fail(where, f"{value!r}: use letters, digits, '_', '-' and '.' (it names a folder)")
    return value


def _integer(value: Any, where: str, fail: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise fail(where, f"expected an integer >= {minimum}, got {value!r}")
    return int(value)


def _options(value: Any, where: str, fail: Any) -> dict[str, Any]:
    """Training options: field names (hyphens or underscores) to scalars, lists or mappings."""
    if not isinstance(value, dict):
        raise fail(where, "expected a mapping of `seqil train` field names to values")
    out = {}
    for key, item in value.items():
        if not isinstance(key, str) or not key.strip():
            raise fail(where, f"option names must be strings, got {key!r}")
        name = key.strip().replace("-", "_")
        if name in RESERVED_OPTIONS:
            raise fail(f"{where}.{key}", "set by the study itself (its tasks, learners, seeds, "
                       "output_dir); it cannot be an option")  # fmt: skip
        if item is None or not isinstance(item, (str, int, float, bool, list, dict)):
            raise fail(f"{where}.{key}", f"expected a scalar, a list or a mapping, got {item!r}")
        out[name] = item
    return out


def _learner_options(value: Any, where: str, fail: Any) -> dict[str, dict[str, Any]]:
    """A task's per-learner options: {learner row: training options}."""
    if not isinstance(value, dict):
        raise fail(where, "expected a mapping of learner rows to their options on this task")
    out = {}
    for row, options in value.items():
        name = canonical_name(_name(row, f"{where}.{row}", fail))
        out[name] = _options(options or {}, f"{where}.{row}", fail)
    return out


def _check_unique(values: list[str], where: str, fail: Any) -> None:
    seen = set()
    for value in values:
        if value in seen:
            raise fail(where, f"{value} appears twice")
        seen.add(value)


def _check_acyclic(learners: list[LearnerSpec], fail: Any) -> None:
    init = {learner.name: learner.init for learner in learners}
    for start in init:
        chain, name = [start], init[start]
        while name is not None:
            if name in chain:
                raise fail("learners", f"init chain loops: {' -> '.join([*chain, name])}")
            chain.append(name)
            name = init[name]
