"""Cost of a full exposure-bias evaluation relative to a plain greedy decode, side by side.

On the same N examples and model:

- greedy decode: the batched, KV-cached, masked decode alone (what any evaluation needs);
- full evaluation (``evaluate_exposure`` + ``build_report``): the teacher-forced forward with
  per-state masked argmax and NLL, the greedy decode, oracle labels of both, regret,
  degeneration and the report figures; optionally with beam search (``--beams 1,5``).

Each variant runs ``--repeats`` times, interleaved; medians are compared.

    python benchmarks/evaluation.py [--model RUN_DIR] [--data PATH[,PATH]] [--examples 1000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="descramble")
    parser.add_argument("--model", default=None, help="a run folder (default: untrained tiny T5)")
    parser.add_argument("--data", default=None, help="data path(s), comma-separated")
    parser.add_argument("--split", default="test")
    parser.add_argument("--examples", type=int, default=1000)
    parser.add_argument("--beams", default="1", help="beam widths of the full evaluation")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)

    import torch
    from transformers.utils import logging as hf_logging

    from seqil.evaluation import load_policy
    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.evaluation.policies import ModelPolicy
    from seqil.evaluation.report import build_report
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.batching import length_batches, pad_batch
    from seqil.models import build_default_model
    from seqil.tasks import get_task

    hf_logging.set_verbosity_error()
    if args.threads:
        torch.set_num_threads(args.threads)
    task = get_task(args.task)
    source = None
    if args.data:
        parts = args.data.split(",")
        source = parts if len(parts) > 1 else parts[0]
    raw = task.load(source, split=args.split)
    raw = raw.select(range(min(args.examples, len(raw))))
    if args.model:
        model, tokenizer = load_policy(args.model)
    else:
        tokenizer = task.build_tokenizer(task.load(source, split="train"))
        torch.manual_seed(0)
        model = build_default_model(
            len(tokenizer), pad_id=tokenizer.pad_token_id, eos_id=tokenizer.eos_token_id
        ).eval()
    encoded = task.encode(raw, tokenizer)
    beams = [int(b) for b in args.beams.split(",")]
    policy = ModelPolicy(model, tokenizer.pad_token_id)
    actions = TaskActions(task, tokenizer, model.config.vocab_size)
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    print(
        f"{args.task}: {len(raw)} {args.split} examples, vocabulary {len(tokenizer)}, batch "
        f"{args.batch_size}, {torch.get_num_threads()} thread(s), beams {beams}",
        flush=True,
    )

    def greedy() -> None:
        for index in length_batches(encoded, args.batch_size):
            ids = pad_batch(encoded[index]["input_ids"], pad)
            policy.greedy(
                ids, (ids != pad).long(), actions=actions, max_length=task.max_target_length,
                eos_id=eos, pad_id=pad,
            )  # fmt: skip

    def full() -> None:
        result = evaluate_exposure(
            policy, task, tokenizer, encoded, raw, beams=beams, batch_size=args.batch_size,
            vocab_size=model.config.vocab_size, progress=False,
        )  # fmt: skip
        build_report(result, bag_task=args.task == "descramble")

    times: dict[str, list[float]] = {"greedy decode": [], "full evaluation": []}
    with torch.no_grad():
        for repeat in range(args.repeats):
            for name, work in (("greedy decode", greedy), ("full evaluation", full)):
                started = time.perf_counter()
                work()
                times[name].append(time.perf_counter() - started)
            print(f"  repeat {repeat + 1}/{args.repeats} done", flush=True)
    base = statistics.median(times["greedy decode"])
    print(f"\n{'variant':<17}{'median s':>10}{'× greedy':>10}")
    for name, values in times.items():
        value = statistics.median(values)
        print(f"{name:<17}{value:>10.2f}{value / base:>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
