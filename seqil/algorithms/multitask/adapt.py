"""Few-shot adaptation: any run (meta-trained, joint or plain) fine-tuned on k
demonstrations of a task (``seqil adapt``; docs/design.md §4.15).

The target is a seqil task with its data and options, or a task of a family file
(``--family F --task NAME``). A run trained on a family adapts to a family task (its source
prefixed with ``<task:NAME>``); a plain run to the plain task. Tokens the target needs and
the run's tokenizer lacks — a new entity type's tags (``B-MISC``), a new task's prefix — are
added to the tokenizer and the model's embeddings are resized (new rows start at the mean
of the old ones, transformers' ``mean_resizing``); the run records which were added. Words
outside the run's vocabulary map to ``<unk>``, as they do for any run.

The k demonstrations are the first k of a seeded permutation of the target's training
split. Adaptation takes ``steps`` optimizer steps (``sgd``, the meta-learners' inner loop,
or ``adam``) on batches of ``min(k, batch_size)`` of them; ``learner: dagger`` splits the
steps over ``rounds`` rounds, each first rolling in the current policy on the k sources
(round 0 the expert's own trajectories, then β = ``beta``^r) and relabelling every state
with the task's oracle — one-shot imitation that uses the expert at adaptation time. k and
steps are at least 1 (``seqil evaluate`` scores a run as it is). The result is a run folder
``seqil evaluate`` reads; like every command that writes one, it refuses to replace a run
(``overwrite_output_dir``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from seqil.errors import SeqilError

OPTIMIZERS = ("sgd", "adam")
LEARNERS = ("bc", "dagger")


@dataclass
class AdaptConfig:
    """What ``seqil adapt`` does (saved as the run's ``config.seqil.json``)."""

    model: str = field(metadata={"help": "the run folder (or saved model) to adapt"})
    task: str = field(metadata={"help": "a seqil task, or a task of --family"})
    output_dir: str = field(metadata={"help": "the adapted run's folder"})
    shots: int = field(default=5, metadata={"help": "k: demonstrations of the target task"})
    steps: int = field(default=20, metadata={"help": "optimizer steps on them"})
    data: str | None = field(default=None, metadata={"help": "the target's data"})
    family: str | None = field(default=None, metadata={"help": "a family file holding --task"})
    name: str | None = field(
        default=None, metadata={"help": "the target's name (its prefix) for a family run"}
    )
    task_options: dict[str, Any] = field(default_factory=dict, metadata={"help": "options"})
    learner: str = field(default="bc", metadata={"help": "bc or dagger"})
    rounds: int = field(default=2, metadata={"help": "dagger: roll-in rounds"})
    beta: float = field(default=0.5, metadata={"help": "dagger: β of round r is beta^r"})
    optimizer: str = field(default="adam", metadata={"help": "sgd or adam"})
    learning_rate: float = field(default=1e-3, metadata={"help": "the step size"})
    batch_size: int = field(default=16, metadata={"help": "demonstrations per step (at most k)"})
    seed: int = field(default=0, metadata={"help": "which k demonstrations, batch order"})
    eval_split: str = field(default="validation", metadata={"help": "the split scored at the end"})
    max_eval_examples: int | None = field(default=500, metadata={"help": "of the eval split"})
    per_device_eval_batch_size: int = field(default=128, metadata={"help": "decoding batch"})
    algo: str = field(default="adapt", metadata={"help": "what made this run"})
    added_tokens: list[str] = field(default_factory=list, metadata={"help": "set by adapt"})
    overwrite_output_dir: bool = field(
        default=False, metadata={"help": "replace a run already in output_dir"}
    )

    def __post_init__(self) -> None:
        for name in ("shots", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                # k = 0 or no step would only copy the run: `seqil evaluate` scores it as is.
                raise SeqilError(
                    f"{name} must be an int >= 1, got {value!r} (to score the run as it is, "
                    "use seqil evaluate --model RUN)"
                )
        if self.batch_size < 1 or self.rounds < 1:
            raise SeqilError("batch_size and rounds must be >= 1")
        if self.learner not in LEARNERS:
            raise SeqilError(f"learner must be one of {', '.join(LEARNERS)}, got {self.learner!r}")
        if self.optimizer not in OPTIMIZERS:
            raise SeqilError(
                f"optimizer must be one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}"
            )
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise SeqilError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0.0 <= self.beta <= 1.0:
            raise SeqilError(f"beta must be in [0, 1], got {self.beta}")

    def to_json_string(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)


def target_task(config: AdaptConfig, saved: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """(the target task, the ``task`` / ``task_options`` / ``data`` its run folder saves)."""
    from seqil.tasks import get_task
    from seqil.tasks.family import FAMILY_TASK, FamilyMember, family_from_option, load_family

    if config.family is not None:
        member = load_family(config.family).member(config.task)
        if config.data is not None or config.task_options:
            fields = member.as_dict()
            fields["data"] = config.data or member.data
            fields["options"] = {**member.options, **config.task_options}
            member = FamilyMember(**fields)
    elif saved.get("task") == FAMILY_TASK:
        options = saved.get("task_options") or {}
        options = json.loads(options) if isinstance(options, str) else options
        run_family = family_from_option(options["family"])
        if config.task in run_family.names and config.data is None and not config.task_options:
            member = run_family.member(config.task)
        else:
            member = FamilyMember(name=config.name or config.task, task=config.task,
                                  data=config.data, options=config.task_options)  # fmt: skip
    else:
        task = get_task(config.task, **config.task_options)
        return task, {"task": config.task, "task_options": config.task_options,
                      "data": config.data}  # fmt: skip
    if config.name is not None and config.name != member.name:
        member = FamilyMember(**{**member.as_dict(), "name": config.name})
    spec = {"name": f"adapt-{member.name}", "tasks": [member.as_dict()]}
    task = get_task(FAMILY_TASK, family=spec)
    return task, {"task": FAMILY_TASK, "task_options": {"family": spec}, "data": None}


def add_task_tokens(task: Any, tokenizer: Any, model: Any) -> list[str]:
    """Add the tokens ``task`` needs that ``tokenizer`` lacks, resize the embeddings;
    return the added tokens."""
    vocab = tokenizer.get_vocab()
    needed = list(getattr(task, "label_names", []) or [])
    missing = [t for t in needed if t not in vocab]
    if missing:
        tokenizer.add_tokens(missing)
    if len(tokenizer) > model.get_input_embeddings().weight.shape[0]:
        model.resize_token_embeddings(len(tokenizer))
    return missing


def demonstrations(task: Any, train_raw: Any, shots: int, seed: int) -> Any:
    """The first ``shots`` rows of a seeded permutation of the training split."""
    import numpy as np

    if shots > len(train_raw):
        raise SeqilError(
            f"--shots {shots}: the target's training split has only {len(train_raw)} examples"
        )
    order = np.random.default_rng(seed).permutation(len(train_raw))[:shots]
    return train_raw.select(sorted(order.tolist()))


def adapt(config: AdaptConfig) -> dict[str, Any]:
    """Adapt ``config.model`` to the target on k demonstrations; save and score the run."""
    import torch
    from transformers import set_seed

    from seqil.algorithms.setup import Prepared
    from seqil.algorithms.trainer import evaluate_policy
    from seqil.models import load_model, load_tokenizer
    from seqil.runs import TOKENIZER_DIR, check_not_clobbering, read_run_config, save_run

    if not Path(config.model).is_dir():
        raise SeqilError(f"no such run folder: {config.model}")
    check_not_clobbering(config)
    if Path(config.output_dir).resolve() == Path(config.model).resolve():
        raise SeqilError(f"--output-dir {config.output_dir} is the --model run itself")
    if not (Path(config.model) / "config.json").is_file():
        raise SeqilError(
            f"--model {config.model} is not a run folder or a saved model (no config.json, "
            "which `seqil train` and save_pretrained write)"
        )
    saved = read_run_config(config.model)
    set_seed(config.seed)
    task, record = target_task(config, saved)
    source = record["data"]
    if source and "," in source:
        source = [p.strip() for p in source.split(",") if p.strip()]
    # Loaded first: a tagging task knows its tags once it has read its data.
    train_raw = demonstrations(task, task.load(source, split="train"), config.shots, config.seed)
    eval_raw = task.load(source, split=config.eval_split)
    if config.max_eval_examples is not None:
        eval_raw = task.head(eval_raw, config.max_eval_examples)
    tokenizer_dir = Path(config.model) / TOKENIZER_DIR
    tokenizer = load_tokenizer(str(tokenizer_dir if tokenizer_dir.is_dir() else config.model))
    model = load_model(config.model)
    config.added_tokens = add_task_tokens(task, tokenizer, model)
    problem = task.tokenizer_problem(tokenizer)
    if problem:
        raise SeqilError(f"the tokenizer of {config.model} {problem}, even after adding tokens")
    task.tokenizer = tokenizer
    if hasattr(task, "_set_tokenizer"):
        task._set_tokenizer(tokenizer)
    prepared = Prepared(
        config=_SavedConfig(config, record), task=task, tokenizer=tokenizer, model=model,
        oracle=task.oracle(tokenizer), train_raw=train_raw,
        train=task.encode(train_raw, tokenizer) if len(train_raw) else train_raw,
        eval_raw=eval_raw, eval=task.encode(eval_raw, tokenizer),
    )  # fmt: skip
    steps = config.steps if config.shots > 0 else 0
    if steps:
        _fine_tune(prepared, config, steps)
    model.eval()
    with torch.no_grad():
        metrics, records = evaluate_policy(prepared)
    base = Path(config.model) / "metrics.json"
    base_steps = 0.0
    if base.is_file():
        payload = json.loads(base.read_text(encoding="utf-8"))
        base_steps = float(payload.get("total_steps", payload.get("train_steps", 0)) or 0)
    metrics.update({
        "shots": float(config.shots), "train_steps": float(steps), "init_steps": base_steps,
        "total_steps": base_steps + steps, "added_tokens": float(len(config.added_tokens)),
    })  # fmt: skip
    save_run(prepared, config.output_dir, metrics, records)
    return metrics


def _fine_tune(prepared: Any, config: AdaptConfig, steps: int) -> None:
    """``steps`` optimizer steps of the BC loss on the k demonstrations (or on DAgger's
    relabelled roll-ins of them), in place on ``prepared.model``."""
    import numpy as np
    import torch

    from seqil.algorithms.collect import collect
    from seqil.algorithms.multitask.meta import bc_steps

    model = prepared.model
    model.train()
    parameters = [p for p in model.parameters() if p.requires_grad]
    if config.optimizer == "sgd":
        optimizer = torch.optim.SGD(parameters, lr=config.learning_rate)
    else:
        optimizer = torch.optim.Adam(parameters, lr=config.learning_rate)
    rng = np.random.default_rng(config.seed)
    rounds = config.rounds if config.learner == "dagger" else 1
    per_round = [steps // rounds + (1 if r < steps % rounds else 0) for r in range(rounds)]
    for r, round_steps in enumerate(per_round):
        if config.learner == "dagger":
            model.eval()
            with torch.no_grad():
                data = collect(prepared, prepared.train, beta=config.beta**r,
                               seed=config.seed * 1000 + r, desc=f"adapt round {r}")  # fmt: skip
            model.train()
            columns = ["input_ids", "decoder_input_ids", "labels"]
        else:
            data, columns = prepared.train, ["input_ids", "labels"]
        rows = [{c: row[c] for c in columns} for row in data]
        bc_steps(model, optimizer, rows, round_steps, config.batch_size, prepared.pad_id,
                 lambda n: rng.permutation(n).tolist())  # fmt: skip


class _SavedConfig:
    """What ``save_run`` and ``evaluate_policy`` read of a config: the adapt options plus
    the target's ``task`` / ``task_options`` / ``data``, so ``seqil evaluate`` finds it."""

    def __init__(self, config: AdaptConfig, record: dict[str, Any]) -> None:
        self.config, self.record = config, record
        self.per_device_eval_batch_size = config.per_device_eval_batch_size
        self.output_dir = config.output_dir
        self.push_to_hub = False

    def to_json_string(self) -> str:
        payload = {**asdict(self.config), **self.record, "adapted_task": self.config.task}
        payload["task_options"] = json.dumps(self.record["task_options"])
        return json.dumps(payload, indent=2, sort_keys=True)
