"""The fine-tuning recipe behind ``tasks/<task>/finetune.py``: any hub or local seq2seq model,
a data path, a plain ``Seq2SeqTrainer`` (with ``SeqilTrainerMixin``) and seqil's callbacks.

    python tasks/summarize/finetune.py --model t5-small --data ../shared/data/scitldr_a \\
        --method mixed --reward rougeL --epochs 3 --output-dir runs/t5-mixed

``--method`` picks what the callbacks add to teacher forcing: ``bc`` (nothing), ``dagger``
(``DAggerCallback`` every ``--dagger-every-epochs``), ``scheduled_sampling``
(``ScheduledSamplingCallback``), ``mixed`` (``RLLossCallback``, γ = ``--gamma``). Every
evaluation logs the exposure-bias figures (``ExposureBiasCallback``); the output folder gets
the model, the tokenizer, ``metrics.json`` and a model card. Without ``--model`` the
recipe trains seqil's tiny default T5 with a tokenizer built on the training split (the
offline path). ``--push-to-hub`` / ``--hub-model-id`` are the Trainer's own arguments.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

METHODS = ("bc", "dagger", "scheduled_sampling", "mixed")


def build_parser(task: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=f"tasks/{task}/finetune.py", description=f"Fine-tune a seq2seq model on {task}."
    )
    add = parser.add_argument
    add("--model", default=None, help="hub name or local folder (default: tiny T5 from scratch)")
    add("--data", default=None, help="local data path(s), comma-separated (default: embedded)")
    add("--dataset", default=None, help="a Hugging Face hub data set name")
    add("--task-options", default=None, help="JSON task options")
    add("--method", default="bc", choices=METHODS, help="what the callbacks add")
    add("--output-dir", default=f"runs/finetune-{task}", help="where the model goes")
    add("--epochs", type=float, default=3.0, help="training epochs")
    add("--max-steps", type=int, default=-1, help="stop after N steps (overrides --epochs)")
    add("--learning-rate", type=float, default=5e-4)
    add("--batch-size", type=int, default=16)
    add("--max-train-examples", type=int, default=None)
    add("--max-eval-examples", type=int, default=200)
    add("--exposure-examples", type=int, default=64, help="dev examples per exposure check")
    add("--dagger-every-epochs", type=int, default=1)
    add("--dagger-beta", type=float, default=0.5, help="β_i = beta^i")
    add("--epsilon-end", type=float, default=0.25, help="scheduled sampling: final ε")
    add("--reward", default=None, help="mixed: reward spec (default: the task's metric)")
    add("--gamma", type=float, default=0.9984, help="mixed: the RL share of the loss")
    add("--seed", type=int, default=0)
    add("--report-to", default="none", help="Trainer report_to (tensorboard, wandb, none)")
    add("--push-to-hub", action="store_true", help="push with the Trainer (needs the hub)")
    add("--hub-model-id", default=None)
    add("--trust-remote-code", action="store_true", help="run code shipped with a hub model")
    return parser


DEFAULT_REWARD = {"ner": "span_margin", "descramble": "neg_oracle_loss", "summarize": "rougeL"}


def main(argv: Sequence[str] | None = None, *, task: str) -> int:
    args = build_parser(task).parse_args(argv)
    from seqil.errors import SeqilError

    try:
        run(args, task, list(sys.argv[1:] if argv is None else argv))
    except SeqilError as error:
        print(f"finetune: error: {error}", file=sys.stderr)
        return 2
    return 0


def run(args: argparse.Namespace, task_name: str, argv: list[str]) -> dict[str, Any]:
    from transformers import Seq2SeqTrainingArguments, set_seed

    from seqil.algorithms.data import Collator
    from seqil.callbacks import (
        AggregatedDataset,
        DAggerCallback,
        ExposureBiasCallback,
        RLLossCallback,
        ScheduledSamplingCallback,
        SeqilSeq2SeqTrainer,
    )
    from seqil.errors import SeqilError
    from seqil.models import build_default_model, load_model, load_tokenizer
    from seqil.models.card import model_card
    from seqil.runs import write_json_atomic
    from seqil.tasks import get_task

    if args.data and args.dataset:
        raise SeqilError("give --data (a local path) or --dataset (a hub name), not both")
    options = json.loads(args.task_options) if args.task_options else {}
    task = get_task(task_name, **options)
    source: Any = args.data or args.dataset
    if args.data and "," in args.data:
        source = [p.strip() for p in args.data.split(",") if p.strip()]
    train = task.load(source, split="train")
    if args.max_train_examples:
        train = train.select(range(min(args.max_train_examples, len(train))))
    dev = task.load(source, split="validation")
    if args.max_eval_examples:
        dev = dev.select(range(min(args.max_eval_examples, len(dev))))

    set_seed(args.seed)
    if args.model:
        tokenizer = load_tokenizer(args.model, trust_remote_code=args.trust_remote_code)
        model = load_model(args.model, trust_remote_code=args.trust_remote_code)
        missing = [t for t in getattr(task, "label_names", []) if t not in tokenizer.get_vocab()]
        if missing:  # NER's tags become single tokens of a pretrained tokenizer
            tokenizer.add_tokens(missing)
            model.resize_token_embeddings(len(tokenizer))
    else:
        tokenizer = task.build_tokenizer(train)
        model = build_default_model(
            len(tokenizer), pad_id=tokenizer.pad_token_id, eos_id=tokenizer.eos_token_id
        )
    start = model.config.decoder_start_token_id
    start = tokenizer.pad_token_id if start is None else int(start)
    encoded = task.encode(train, tokenizer)
    train_dataset = (
        AggregatedDataset(encoded, start_id=start)
        if args.method == "dagger"
        else encoded.select_columns(["input_ids", "labels"])
    )
    training_args = Seq2SeqTrainingArguments(
        output_dir=args.output_dir, num_train_epochs=args.epochs, max_steps=args.max_steps,
        learning_rate=args.learning_rate, per_device_train_batch_size=args.batch_size,
        per_device_eval_batch_size=max(args.batch_size, 32), eval_strategy="epoch",
        save_strategy="no", logging_steps=10, seed=args.seed,
        report_to=[] if args.report_to == "none" else args.report_to.split(","),
        push_to_hub=args.push_to_hub, hub_model_id=args.hub_model_id,
    )  # fmt: skip
    trainer = SeqilSeq2SeqTrainer(
        model=model,
        args=training_args,
        train_dataset=train_dataset,
        eval_dataset=task.encode(dev, tokenizer).select_columns(["input_ids", "labels"]),
        data_collator=Collator(tokenizer.pad_token_id),
        processing_class=tokenizer,
    )
    if args.method == "dagger":
        beta = args.dagger_beta
        DAggerCallback(
            task, tokenizer, train_dataset, every_epochs=args.dagger_every_epochs,
            beta=lambda i: beta**i, seed=args.seed,
        ).attach(trainer)  # fmt: skip
    elif args.method == "scheduled_sampling":
        ScheduledSamplingCallback(
            task, tokenizer, end=args.epsilon_end, labels_from="oracle", seed=args.seed
        ).attach(trainer)
    elif args.method == "mixed":
        RLLossCallback(
            task, tokenizer, gamma=args.gamma,
            reward=args.reward or DEFAULT_REWARD.get(task_name, "neg_oracle_loss"),
        ).attach(trainer)  # fmt: skip
    exposure = ExposureBiasCallback(
        task, tokenizer, dev, max_examples=args.exposure_examples
    ).attach(trainer)
    result = trainer.train()
    final = exposure.figures(trainer.model)

    out = Path(args.output_dir)
    trainer.save_model(str(out))
    tokenizer.save_pretrained(str(out))
    metrics = {
        "train_steps": float(result.global_step),
        **{k.removeprefix("greedy_"): v for k, v in final.items() if k.startswith("greedy_")},
        **{k: v for k, v in final.items() if not k.startswith("greedy_")},
    }
    config = {
        "algo": args.method,
        "task": task_name,
        "task_options": args.task_options,
        "data": args.data,
        "dataset": args.dataset,
        "model": args.model,
        "max_train_examples": args.max_train_examples,
        "learning_rate": args.learning_rate,
        "per_device_train_batch_size": args.batch_size,
        "seed": args.seed,
        "eval_split": "validation",
        "command": " ".join(
            shlex.quote(w) for w in ["python", f"tasks/{task_name}/finetune.py", *argv]
        ),
    }
    write_json_atomic(out / "finetune_config.json", config)
    (out / "README.md").write_text(model_card(config, metrics), encoding="utf-8")
    write_json_atomic(out / "metrics.json", metrics)
    if args.push_to_hub:
        trainer.push_to_hub()  # the Trainer's own hub arguments
    print(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics
