"""The configuration every learner shares, and the one parser: defaults → YAML → command line.

Each learner's config extends ``ImitationConfig``, itself a ``Seq2SeqTrainingArguments``,
so every Trainer option (learning rate, batch size, ``max_steps``, ``report_to`` …) is a
field too. Defaults here differ from the Trainer's where a tiny model trained from scratch
on a CPU wants something else (a larger learning rate, no checkpoints, no reporting).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

from transformers import HfArgumentParser, Seq2SeqTrainingArguments
from transformers.trainer_utils import SaveStrategy
from transformers.training_args import OptimizerNames, ParallelMode

from seqil.algorithms.losses import ACTION_SOFTMAXES
from seqil.errors import SeqilError
from seqil.models.tokenizer import TOKENIZER_KINDS
from seqil.tasks import list_tasks

C = TypeVar("C", bound="ImitationConfig")
DECODER_ALIGNMENTS = ("none", "source", "auto")


@dataclass
class ImitationConfig(Seq2SeqTrainingArguments):
    """Options shared by every learner (the Trainer's own options are fields too)."""

    algo: str = field(default="bc", metadata={"help": "the learner (set by `seqil train --algo`)"})
    task: str = field(
        default="descramble", metadata={"help": f"the task: {', '.join(list_tasks())}"}
    )
    data: str | None = field(
        default=None,
        metadata={"help": "local data file or folder; the task's embedded default when unset"},
    )
    dataset: str | None = field(
        default=None, metadata={"help": "a Hugging Face hub data set name (instead of --data)"}
    )
    model: str | None = field(
        default=None,
        metadata={
            "help": "a hub name or local path of any AutoModelForSeq2SeqLM; unset: a tiny T5 "
            "built from a config with a tokenizer trained on the training split"
        },
    )
    allow_other_task: bool = field(
        default=False,
        metadata={"help": "start from a --model run trained on another task (refused unless set)"},
    )
    decoder_alignment: str = field(
        default="auto",
        metadata={
            "help": "the default tiny T5's decoder input: 'source' adds the encoder state of "
            "source token t to step t's input (tasks that tag each word: NER), 'none' the "
            "plain T5, 'auto' source where the task's output aligns with its source"
        },
    )
    action_softmax: str = field(
        default="auto",
        metadata={
            "help": "the hard-label loss's softmax: 'full' over the vocabulary, 'allowed' "
            "over each state's allowed actions (the deployed masked policy's likelihood, "
            "scored by a tag- or bag-only output layer), 'auto' allowed where the task has a "
            "fixed action set per source (NER's tags, a descrambling bag)"
        },
    )
    tokenizer_kind: str = field(
        default="word", metadata={"help": "tokenizer trained when --model is unset: word or bpe"}
    )
    vocab_size: int = field(
        default=8000, metadata={"help": "largest vocabulary of a trained tokenizer"}
    )
    min_frequency: int = field(
        default=1,
        metadata={"help": "trained tokenizer: a word seen fewer times in training is <unk>"},
    )
    d_model: int = field(default=64, metadata={"help": "width of the default tiny T5"})
    num_layers: int = field(
        default=2, metadata={"help": "encoder and decoder layers of the default tiny T5"}
    )
    num_heads: int = field(
        default=4, metadata={"help": "attention heads of the default tiny T5 (each d_kv wide)"}
    )
    d_kv: int = field(default=16, metadata={"help": "width of each attention head (T5's d_kv)"})
    d_ff: int = field(
        default=128, metadata={"help": "feed-forward width of the default tiny T5's layers"}
    )
    dropout_rate: float = field(default=0.1, metadata={"help": "dropout of the default tiny T5"})
    max_train_examples: int | None = field(
        default=None, metadata={"help": "use only the first N training examples"}
    )
    max_eval_examples: int | None = field(
        default=500, metadata={"help": "evaluate on at most N examples of eval_split (0: all)"}
    )
    eval_split: str = field(
        default="validation", metadata={"help": "the split evaluated at the end"}
    )
    bag_constrained: bool = field(
        default=True,
        metadata={"help": "descramble: decode only words still left in the source bag"},
    )
    task_options: str | None = field(
        default=None,
        metadata={
            "help": "task options as a JSON object, e.g. "
            '\'{"dev_size": 1000, "test_size": 2000}\' (a mapping in YAML)'
        },
    )
    command: str | None = field(
        default=None,
        metadata={"help": "the command line that started the run (set by `seqil train`)"},
    )
    resume: bool = field(default=False, metadata={"help": "continue the run saved in --output-dir"})
    overwrite_output_dir: bool = field(
        default=False, metadata={"help": "replace a finished run in --output-dir"}
    )

    # Trainer defaults that suit a tiny model trained from scratch on a CPU.
    output_dir: str | None = field(
        default=None, metadata={"help": "run folder (default: runs/<task>-<algo>-seed<seed>)"}
    )
    learning_rate: float = field(default=1e-3, metadata={"help": "peak learning rate"})
    per_device_train_batch_size: int = field(default=32, metadata={"help": "training batch"})
    per_device_eval_batch_size: int = field(default=128, metadata={"help": "decoding batch"})
    num_train_epochs: float = field(default=10.0, metadata={"help": "training epochs"})
    warmup_steps: int = field(default=0, metadata={"help": "linear warm-up steps"})
    save_strategy: SaveStrategy | str = field(
        default="no", metadata={"help": "Trainer checkpoints (runs save their own state)"}
    )
    logging_steps: float = field(default=50, metadata={"help": "log every N steps"})
    optim: OptimizerNames | str = field(default="adamw_torch", metadata={"help": "optimizer"})
    use_cpu: bool = field(default=False, metadata={"help": "train on the CPU even with a GPU"})
    # The engine's collator picks the fields it needs; the Trainer must not drop any.
    remove_unused_columns: bool = field(
        default=False, metadata={"help": "leave False: the collator selects the columns"}
    )

    def __post_init__(self) -> None:
        from seqil.algorithms import canonical_name

        self.algo = canonical_name(self.algo)  # bc-gail (the talk's spelling) is bc_gail
        if self.task not in list_tasks():
            raise SeqilError(f"task: unknown task {self.task!r}; expected one of {list_tasks()}")
        self.task_kwargs()  # validates the JSON and the option names early
        if self.data and self.dataset:
            raise SeqilError("give data (a local path) or dataset (a hub name), not both")
        if self.resume and self.overwrite_output_dir:
            raise SeqilError(
                "give --resume (continue the run in --output-dir) or --overwrite-output-dir "
                "(replace it), not both"
            )
        if self.decoder_alignment not in DECODER_ALIGNMENTS:
            raise SeqilError(
                f"decoder_alignment must be one of {', '.join(DECODER_ALIGNMENTS)}, got "
                f"{self.decoder_alignment!r}"
            )
        if self.action_softmax not in ACTION_SOFTMAXES:
            raise SeqilError(
                f"action_softmax must be one of {', '.join(ACTION_SOFTMAXES)}, got "
                f"{self.action_softmax!r}"
            )
        if self.tokenizer_kind not in TOKENIZER_KINDS:
            raise SeqilError(f"tokenizer_kind must be one of {TOKENIZER_KINDS}")
        for name in ("vocab_size", "min_frequency", "d_model", "num_layers", "num_heads", "d_kv",
                     "d_ff"):  # fmt: skip
            if getattr(self, name) < 1:
                raise SeqilError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise SeqilError(f"dropout_rate must be in [0, 1), got {self.dropout_rate}")
        if self.max_eval_examples == 0:  # the command line's way to say "the whole split"
            self.max_eval_examples = None
        for name in ("max_train_examples", "max_eval_examples"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise SeqilError(f"{name} must be >= 1 when set, got {value}")
        self._check_trainer_numbers()
        if self.output_dir is None:
            self.output_dir = os.path.join("runs", f"{self.task}-{self.algo}-seed{self.seed}")
        try:
            super().__post_init__()
        except ValueError as error:
            # The Trainer's own checks raise ValueError (a traceback from the CLI); report
            # them like ours, on one line.
            raise SeqilError(" ".join(str(error).split())) from None
        self._check_launch()
        import torch

        if not torch.cuda.is_available():
            self.dataloader_pin_memory = False  # pinning only helps a GPU (and warns without)

    def _check_launch(self) -> None:
        """Refuse a multi-process launch the Trainer does not distribute.

        ``accelerate launch --num_processes 2`` on a CPU without ``--use-cpu true`` starts a
        process group, yet the Trainer finds no GPU for DDP and trains every rank alone:
        unsynchronised weights, each rank writing the same run folder, and only a
        transformers warning to say so.
        """
        launched = int(os.environ.get("WORLD_SIZE", "1") or 1)
        if launched > 1 and self.parallel_mode != ParallelMode.DISTRIBUTED:
            raise SeqilError(
                f"launched as {launched} processes (WORLD_SIZE), but the Trainer is not "
                f"distributed ({self.parallel_mode.value}), so each process would train its "
                "own unsynchronised copy; on CPUs add --use-cpu true (DDP over gloo), or "
                "launch one process"
            )

    def _check_trainer_numbers(self) -> None:
        """The Trainer's numeric options, checked before anything is built.

        Without this a bad value surfaces late and as a traceback: a negative learning rate
        in AdamW's constructor, a zero batch size in the DataLoader. ``not value > 0`` also
        refuses NaN.
        """

        def need(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise SeqilError(f"{name} must be {rule}, got {getattr(self, name)!r}")

        positive = ("learning_rate", "adam_epsilon")
        for name in positive:
            need(math.isfinite(getattr(self, name)) and getattr(self, name) > 0, name, "> 0")
        if self.max_steps <= 0:  # epochs count only without a step budget
            epochs = self.num_train_epochs
            need(math.isfinite(epochs) and epochs > 0, "num_train_epochs", "> 0")
        need(self.max_steps == -1 or self.max_steps >= 1, "max_steps", ">= 1, or -1 (epochs)")
        for name in (
            "per_device_train_batch_size",
            "per_device_eval_batch_size",
            "gradient_accumulation_steps",
        ):
            need(getattr(self, name) >= 1, name, ">= 1")
        for name in ("warmup_steps", "dataloader_num_workers", "seed"):
            need(getattr(self, name) >= 0, name, ">= 0")
        for name in ("weight_decay", "max_grad_norm"):
            value = getattr(self, name)
            need(math.isfinite(value) and value >= 0, name, ">= 0 (0: none)")
        for name in ("adam_beta1", "adam_beta2"):
            need(0.0 <= getattr(self, name) < 1.0, name, "in [0, 1)")
        need(0.0 <= self.label_smoothing_factor < 1.0, "label_smoothing_factor", "in [0, 1)")
        need(self.logging_steps > 0, "logging_steps", "> 0")

    @property
    def source(self) -> str | list[str] | None:
        """Where the data comes from: local path(s), the hub name, or None (the default).

        ``data`` may list several files or folders separated by commas.
        """
        if self.data:
            parts = [p.strip() for p in self.data.split(",") if p.strip()]
            return parts if len(parts) > 1 else parts[0]
        return self.dataset

    def parsed_task_options(self) -> dict[str, Any]:
        """``task_options`` as a dict (a JSON string from the command line, a mapping from
        YAML), unvalidated."""
        options: Any = self.task_options or {}
        if isinstance(options, str):
            try:
                options = json.loads(options)
            except json.JSONDecodeError as error:
                raise SeqilError(f"task_options: not valid JSON ({error})") from None
        if not isinstance(options, dict):
            raise SeqilError("task_options: expected a JSON object of option names to values")
        return dict(options)

    def task_kwargs(self) -> dict[str, Any]:
        """The task options: ``task_options`` parsed, plus ``bag_constrained`` for descramble."""
        from seqil.tasks import get_task

        options = self.parsed_task_options()
        if self.task == "descramble":
            options.setdefault("bag_constrained", self.bag_constrained)
        get_task(self.task, **options)  # unknown or invalid options fail here, clearly
        return options


def parse_config(
    config_class: type[C], args: Sequence[str] = (), yaml_file: str | None = None, **overrides: Any
) -> C:
    """Build a config from its defaults, then a YAML file, then ``overrides``, then ``args``.

    ``args`` are command-line style (``--learning-rate 0.01``); later sources win.
    """
    import yaml

    parser = HfArgumentParser(config_class)
    defaults: dict[str, Any] = {}
    if yaml_file is not None:
        path = Path(yaml_file)
        if not path.is_file():
            raise SeqilError(f"config file not found: {yaml_file}")
        try:
            loaded = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        except yaml.YAMLError as error:
            raise SeqilError(f"{yaml_file}: not valid YAML ({error})") from None
        if not isinstance(loaded, dict):
            raise SeqilError(f"{yaml_file}: expected a mapping of config fields at the top")
        defaults.update(loaded)
    defaults.update(overrides)
    defaults = check_values(parser, config_class, defaults, yaml_file or "overrides")

    def refuse(message: str) -> None:
        # argparse would print the whole usage (hundreds of Trainer options) above this.
        raise SeqilError(f"{message} (seqil train --algo {algo_name} --help lists the options)")

    algo_name = defaults.get("algo") or config_class.__name__
    parser.error = refuse  # type: ignore[method-assign]
    parser.set_defaults(**defaults)
    config, rest = parser.parse_args_into_dataclasses(
        args=list(args), return_remaining_strings=True
    )
    if rest:
        raise SeqilError(f"unknown option(s) for {config_class.__name__}: {' '.join(rest)}")
    return config


# YAML reads these unquoted words as booleans, which a string or choice field never wants.
_YAML_BOOLEAN_HINT = " (YAML reads an unquoted yes / no / on / off as a boolean: quote it)"


def check_values(
    parser: HfArgumentParser, config_class: type, values: dict[str, Any], where: str
) -> dict[str, Any]:
    """``values`` (config fields from YAML, overrides or a study's options) checked against
    ``config_class``: unknown field names, then each value against the command line's own
    type; returns them converted. Errors name ``where`` and the field."""
    known = {f.name for f in fields(config_class)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise SeqilError(
            f"{where}: unknown config field(s) {', '.join(unknown)} for {config_class.__name__}"
        )
    return {key: _checked_value(parser, key, value, where) for key, value in values.items()}


# Fields the Trainer takes as a list from Python though its command line takes one string.
_LIST_IN_PYTHON = frozenset({"report_to"})


def _checked_value(parser: HfArgumentParser, key: str, value: Any, where: str | None) -> Any:
    """``value`` (from YAML or overrides) checked and converted with the command line's own
    type for ``--key``, so ``rounds: 2.5`` fails here, naming the file and the key, rather
    than as a ``TypeError`` once data and model are loaded (argparse defaults skip types)."""
    action = parser._option_string_actions.get(f"--{key}")
    if action is None or value is None:
        return value
    source = f"{where}: {key}" if where else key
    convert = action.type
    choices = list(action.choices) if action.choices else None
    if choices:
        expected = "one of " + ", ".join(map(str, choices))
    elif convert is int:
        expected = "an integer"
    elif convert is float:
        expected = "a number"
    elif getattr(convert, "__name__", "") == "string_to_bool":
        expected = "true or false"
    else:
        expected = "a string"

    def fail(got: Any, hint: str = "") -> None:
        raise SeqilError(f"{source}: expected {expected}, got {got!r}{hint}")

    def one(item: Any) -> Any:
        if isinstance(item, (list, dict)):
            fail(item)
        if expected == "true or false":
            if isinstance(item, bool):
                return item
            try:
                return convert(str(item))
            except Exception:  # noqa: BLE001 — argparse's own rule, one clear line instead
                fail(item)
        if isinstance(item, bool) and convert is not bool:
            fail(item, _YAML_BOOLEAN_HINT if expected.startswith(("one of", "a string")) else "")
        if convert is int:
            if isinstance(item, int):
                return item
            try:
                return int(str(item))  # 2.5 and "2.5" fail here, as on the command line
            except ValueError:
                fail(item)
        if convert is float:
            try:
                return float(item)
            except ValueError:
                fail(item)
        if convert is None or convert is str:
            return item if isinstance(item, str) else str(item)
        try:
            converted = convert(str(item))
        except Exception:  # noqa: BLE001
            fail(item)
        if choices and converted not in choices:
            fail(item)
        return converted

    if action.nargs in ("+", "*"):
        return [one(item) for item in (value if isinstance(value, list) else [value])]
    if isinstance(value, dict) and key == "task_options":
        return value  # a mapping in YAML; task_kwargs validates its names and values
    if isinstance(value, list) and key in _LIST_IN_PYTHON:
        return value
    return one(value)
