"""The fine-tuning recipe: any hub or local seq2seq model, a data path, a plain
``Seq2SeqTrainer`` (with ``SeqilTrainerMixin``) and seqil's callbacks.

    python tasks/finetune.py --task summarize --model t5-small --data ../shared/data/scitldr_a \\
        --method mixed --reward rougeL --epochs 3 --output-dir runs/t5-mixed
    python tasks/summarize/finetune.py --model t5-small ...   # the same, task fixed

A recipe to copy and edit, so it lives with the tasks, outside the ``seqil`` package (which
never imports it). ``tasks/<task>/finetune.py`` are launchers that load this file by its path.

What it shares with ``seqil train``, so the two cannot drift apart: the config is a
``seqil.algorithms.config.ImitationConfig`` (``algo`` = ``--method``); task, tokenizer,
model and data come from ``seqil.algorithms.setup.prepare`` (which also adds NER's tags to a
pretrained tokenizer); the end of the run is the learners' ``finish_run`` (greedy decode of
the dev split, the task's metrics and the TF/FR errors, then ``seqil.runs.save_run``). The
output folder therefore has a ``seqil train`` folder's shape — model, ``tokenizer/``,
``config.seqil.json``, ``predictions.jsonl``, ``README.md`` card, ``metrics.json`` last —
and ``seqil evaluate <folder>`` works on it.

``--method`` picks what the callbacks add to teacher forcing: ``bc`` (nothing), ``dagger``
(``DAggerCallback`` every ``--dagger-every-epochs``), ``scheduled_sampling``
(``ScheduledSamplingCallback``), ``mixed`` (``RLLossCallback``, γ = ``--gamma``, reward
``--reward`` or the task's ``default_reward``). Every evaluation also logs the exposure-bias
figures on a dev sample (``ExposureBiasCallback``). Without ``--model`` the recipe trains
seqil's tiny default T5 with a tokenizer built on the training split (the offline path).
``--push-to-hub`` / ``--hub-model-id`` upload the finished folder (``seqil.runs.push_run``,
as ``seqil train`` does).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from typing import Any

METHODS = ("bc", "dagger", "scheduled_sampling", "mixed")


def build_parser(task: str | None = None) -> argparse.ArgumentParser:
    """The recipe's options; ``task`` fixed (a launcher) or chosen with ``--task``."""
    parser = argparse.ArgumentParser(
        prog=f"tasks/{task}/finetune.py" if task else "tasks/finetune.py",
        description=f"Fine-tune a seq2seq model on {task or 'a seqil task'}.",
    )
    add = parser.add_argument
    if task is None:  # checked by the config, against seqil.tasks.list_tasks()
        add("--task", required=True, help="the seqil task: ner, descramble, summarize …")
    else:
        parser.set_defaults(task=task)
    add("--model", default=None, help="hub name or local folder (default: tiny T5 from scratch)")
    add("--data", default=None, help="local data path(s), comma-separated (default: embedded)")
    add("--dataset", default=None, help="a Hugging Face hub data set name")
    add("--task-options", default=None, help="JSON task options")
    add("--method", default="bc", choices=METHODS, help="what the callbacks add")
    add("--output-dir", default=None, help="the run folder (default: runs/finetune-<task>)")
    add("--overwrite-output-dir", action="store_true", help="replace a finished run there")
    add("--epochs", type=float, default=3.0, help="training epochs")
    add("--max-steps", type=int, default=-1, help="stop after N steps (overrides --epochs)")
    add("--learning-rate", type=float, default=5e-4)
    add("--batch-size", type=int, default=16)
    add("--max-train-examples", type=int, default=None)
    add("--max-eval-examples", type=int, default=200, help="dev examples of the final metrics")
    add("--exposure-examples", type=int, default=64, help="dev examples per exposure check")
    add("--dagger-every-epochs", type=int, default=1)
    add("--dagger-beta", type=float, default=0.5, help="β_i = beta^i")
    add("--epsilon-end", type=float, default=0.25, help="scheduled sampling: final ε")
    add("--reward", default=None, help="mixed: reward spec (default: the task's default_reward)")
    add("--gamma", type=float, default=0.9984, help="mixed: the RL share of the loss")
    add("--seed", type=int, default=0)
    add("--report-to", default="none", help="Trainer report_to (tensorboard, wandb, none)")
    add("--push-to-hub", action="store_true", help="upload the finished folder (needs the hub)")
    add("--hub-model-id", default=None, help="the hub repository (default: the folder's name)")
    add("--trust-remote-code", action="store_true", help="run code shipped with a hub model")
    return parser


def main(argv: Sequence[str] | None = None, *, task: str | None = None) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``), fine-tune, print the metrics JSON.

    Returns 0, or 2 after printing a one-line error for bad input (a ``SeqilError``).
    """
    words = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(task).parse_args(words)
    from seqil.errors import SeqilError
    from seqil.runs import RunFinished

    script = f"tasks/{task}/finetune.py" if task else "tasks/finetune.py"
    try:
        metrics = run(args, command=shlex.join(["python", script, *words]))
    except RunFinished as finished:
        print(f"finetune: {finished}", file=sys.stderr)
        metrics = finished.metrics
    except SeqilError as error:
        print(f"finetune: error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(metrics, indent=2, sort_keys=True))
    where = args.output_dir or f"runs/finetune-{args.task}"
    print(f"run saved in {where} (seqil evaluate --model {where} reports on it)")
    return 0


def make_config(args: argparse.Namespace, command: str | None = None) -> Any:
    """The recipe's options as the learners' ``ImitationConfig`` (also the Trainer's
    arguments). The method's own options (β, ε, γ, reward) are not config fields: the
    saved ``command`` records them."""
    from seqil.algorithms.config import ImitationConfig
    from seqil.errors import SeqilError

    if args.exposure_examples < 1:
        raise SeqilError(f"--exposure-examples must be >= 1, got {args.exposure_examples}")
    return ImitationConfig(
        algo=args.method, task=args.task, data=args.data, dataset=args.dataset,
        model=args.model, task_options=args.task_options,
        max_train_examples=args.max_train_examples, max_eval_examples=args.max_eval_examples,
        output_dir=args.output_dir or f"runs/finetune-{args.task}",
        overwrite_output_dir=args.overwrite_output_dir, num_train_epochs=args.epochs,
        max_steps=args.max_steps, learning_rate=args.learning_rate,
        per_device_train_batch_size=args.batch_size,
        per_device_eval_batch_size=max(args.batch_size, 32), eval_strategy="epoch",
        logging_steps=10, seed=args.seed,
        report_to=[] if args.report_to == "none" else args.report_to.split(","),
        push_to_hub=args.push_to_hub, hub_model_id=args.hub_model_id, command=command,
    )  # fmt: skip


def run(args: argparse.Namespace, command: str | None = None) -> dict[str, Any]:
    """Fine-tune as ``args`` say, write the run folder, return the final dev metrics."""
    from seqil.algorithms.data import Collator
    from seqil.algorithms.setup import prepare
    from seqil.algorithms.trainer import finish_run
    from seqil.callbacks import AggregatedDataset, SeqilSeq2SeqTrainer
    from seqil.runs import check_not_clobbering

    config = make_config(args, command)
    check_not_clobbering(config)
    prepared = prepare(config, trust_remote_code=args.trust_remote_code)
    model = prepared.model
    start = model.config.decoder_start_token_id
    start = prepared.pad_id if start is None else int(start)
    train_dataset: Any = (
        AggregatedDataset(prepared.train, start_id=start)
        if config.algo == "dagger"
        else prepared.train.select_columns(["input_ids", "labels"])
    )
    trainer = SeqilSeq2SeqTrainer(
        model=model,
        args=config,
        train_dataset=train_dataset,
        eval_dataset=prepared.eval.select_columns(["input_ids", "labels"]),
        data_collator=Collator(prepared.pad_id),
        processing_class=prepared.tokenizer,
    )
    for callback in method_callbacks(args, prepared, train_dataset):
        callback.attach(trainer)
    result = trainer.train()
    # The learners' end of run: greedy dev decode, metrics, save_run (+ push_run).
    return finish_run(prepared, result.global_step)


def method_callbacks(args: argparse.Namespace, prepared: Any, train_dataset: Any) -> list[Any]:
    """The callbacks of ``--method`` (none for ``bc``), then the exposure-bias check that
    every evaluation logs. ``train_dataset`` is the trainer's (an ``AggregatedDataset`` for
    DAgger, which grows it)."""
    from seqil.callbacks import (
        DAggerCallback,
        ExposureBiasCallback,
        RLLossCallback,
        ScheduledSamplingCallback,
    )

    task, tokenizer, config = prepared.task, prepared.tokenizer, prepared.config
    callbacks: list[Any] = []
    if config.algo == "dagger":
        beta = args.dagger_beta
        callbacks.append(
            DAggerCallback(
                task,
                tokenizer,
                train_dataset,
                every_epochs=args.dagger_every_epochs,
                beta=lambda i: beta**i,
                seed=config.seed,
            )
        )
    elif config.algo == "scheduled_sampling":
        callbacks.append(
            ScheduledSamplingCallback(
                task, tokenizer, end=args.epsilon_end, labels_from="oracle", seed=config.seed
            )
        )
    elif config.algo == "mixed":
        reward = args.reward or task.default_reward  # aligned with the task's headline metric
        callbacks.append(RLLossCallback(task, tokenizer, gamma=args.gamma, reward=reward))
    callbacks.append(
        ExposureBiasCallback(
            task, tokenizer, prepared.eval_raw, max_examples=args.exposure_examples
        )
    )
    return callbacks


if __name__ == "__main__":
    sys.exit(main())
