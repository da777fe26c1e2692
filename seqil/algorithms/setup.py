"""One set-up path: a config becomes the task, tokenizer, policy, oracle and encoded splits.

Every learner (``seqil train``) and the fine-tuning recipe (``tasks/finetune.py``) build
what they train through :func:`prepare`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from seqil.errors import SeqilError
from seqil.mdp.actions import TaskActions
from seqil.runs import TOKENIZER_DIR


@dataclass
class Prepared:
    """Everything a learner needs, built once from its config."""

    config: Any
    task: Any
    tokenizer: Any
    model: torch.nn.Module
    oracle: Any
    train_raw: Any
    train: Any
    eval_raw: Any
    eval: Any

    @property
    def eos_id(self) -> int:
        return int(self.tokenizer.eos_token_id)

    @property
    def pad_id(self) -> int:
        return int(self.tokenizer.pad_token_id)

    def action_mask(self) -> TaskActions:
        """The task's allowed actions bound to this tokenizer and model (see ``TaskActions``)."""
        return TaskActions(self.task, self.tokenizer, self.model.config.vocab_size)

    def decode(self, dataset: Any, **rollin_options: Any) -> list[list[int]]:
        """Free-running (greedy, masked) outputs of the policy for every row of an encoded
        split, EOS stripped (``seqil.mdp.rollin.decode_dataset``)."""
        from seqil.mdp.rollin import decode_dataset

        return decode_dataset(
            self.model,
            self.action_mask(),
            dataset,
            max_length=self.task.max_target_length,
            eos_id=self.eos_id,
            pad_id=self.pad_id,
            batch_size=self.config.per_device_eval_batch_size,
            **rollin_options,
        )


def prepare(
    config: Any, *, model_dir: str | None = None, trust_remote_code: bool = False
) -> Prepared:
    """Build task, tokenizer, policy and encoded splits from ``config``.

    ``model_dir`` (a run folder or a saved model) takes precedence over ``config.model``:
    a resumed run reloads its own weights and tokenizer. ``trust_remote_code`` is passed to
    the hub loaders (it runs Python code shipped with a hub model, so it stays off unless a
    caller such as the fine-tuning recipe's ``--trust-remote-code`` asks for it).
    """
    from transformers import set_seed

    from seqil.models import build_default_model, load_model, load_tokenizer
    from seqil.tasks import get_task

    set_seed(config.seed)  # the initial weights depend on the seed only
    task = get_task(config.task, **config.task_kwargs())
    train_raw = task.load(config.source, split="train")
    if config.max_train_examples is not None:
        train_raw = task.head(train_raw, config.max_train_examples)
    eval_raw = task.load(config.source, split=config.eval_split)
    if config.max_eval_examples is not None:
        eval_raw = task.head(eval_raw, config.max_eval_examples)
    _check_not_empty(config, train_raw, "train")
    _check_not_empty(config, eval_raw, config.eval_split)

    source = model_dir or config.model
    if model_dir is None and config.model is not None:
        _check_same_task(config)
        if getattr(config, "decoder_alignment", "none") == "source":
            raise SeqilError(
                "decoder_alignment 'source' builds the default tiny T5; a --model keeps its "
                "own decoder inputs (a run saved with the aligned T5 reloads aligned)"
            )
    if source is not None:
        tokenizer_path = Path(source) / TOKENIZER_DIR
        tokenizer = load_tokenizer(
            str(tokenizer_path if tokenizer_path.is_dir() else source),
            trust_remote_code=trust_remote_code,
        )
        model = load_model(source, trust_remote_code=trust_remote_code)
        _ensure_task_tokens(task, tokenizer, model)
    else:
        tokenizer = task.build_tokenizer(
            train_raw,
            kind=config.tokenizer_kind,
            vocab_size=config.vocab_size,
            min_frequency=getattr(config, "min_frequency", 1),
        )
        model = build_default_model(
            len(tokenizer),
            pad_id=tokenizer.pad_token_id,
            eos_id=tokenizer.eos_token_id,
            aligned=decoder_aligned(config, task),
            d_model=config.d_model,
            num_layers=config.num_layers,
            num_decoder_layers=config.num_layers,
            num_heads=config.num_heads,
            d_kv=config.d_kv,
            d_ff=config.d_ff,
            dropout_rate=config.dropout_rate,
        )
    return Prepared(
        config=config,
        task=task,
        tokenizer=tokenizer,
        model=model,
        oracle=task.oracle(tokenizer),
        train_raw=train_raw,
        train=task.encode(train_raw, tokenizer),
        eval_raw=eval_raw,
        eval=task.encode(eval_raw, tokenizer),
    )


def decoder_aligned(config: Any, task: Any) -> bool:
    """Whether the default tiny T5 gets aligned decoder inputs (``seqil.models.aligned``):
    ``source``, or ``auto`` on a task whose output aligns one-to-one with its source."""
    mode = getattr(config, "decoder_alignment", "none")
    return mode == "source" or (mode == "auto" and bool(getattr(task, "aligned_target", False)))


def _check_same_task(config: Any) -> None:
    """A ``--model`` seqil run of another task (a descrambling policy asked to summarise)
    is refused unless ``allow_other_task`` says it is meant."""
    from seqil.runs import read_run_config

    saved = read_run_config(config.model).get("task")
    if saved is None or saved == config.task or getattr(config, "allow_other_task", False):
        return
    raise SeqilError(
        f"--model {config.model} is a run of the {saved!r} task, not {config.task!r}; pass "
        "--allow-other-task true to start from it anyway"
    )


def _check_not_empty(config: Any, split: Any, name: str) -> None:
    """An empty split, refused before training: an empty evaluation split used to surface
    only after the last step, as ``Column 'labels' doesn't exist`` in the final decode."""
    if len(split) > 0:
        return
    where = config.source or f"the {config.task} task's embedded data"
    raise SeqilError(
        f"the {name!r} split of {where} has no examples: give more data, split files "
        "(train / dev / test), a larger dev_size or test_size task option, or another "
        "--eval-split"
    )


def _ensure_task_tokens(task: Any, tokenizer: Any, model: torch.nn.Module) -> None:
    """A pretrained tokenizer lacks NER's tags: add them as single tokens and grow the model."""
    extra = list(getattr(task, "label_names", []) or [])
    missing = [tag for tag in extra if tag not in tokenizer.get_vocab()]
    if missing:
        tokenizer.add_tokens(missing)
    if len(tokenizer) > model.get_input_embeddings().weight.shape[0]:
        model.resize_token_embeddings(len(tokenizer))
