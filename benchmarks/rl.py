"""Cost of an RL training step relative to a behaviour-cloning step, side by side.

On the same batches and the default tiny model:

- BC step: teacher forcing on the references (one forward/backward);
- SCST step: a sampled decode and a greedy decode of the batch (batched, KV-cached,
  task-masked), the rewards of both, and one forward/backward over the samples;
- mixed step (Paulus et al.): the SCST step plus a teacher-forced pass (ML term).

Each variant trains ``--steps`` steps, ``--repeats`` times interleaved; medians of the
per-step time are compared. Target: SCST ≤ 3× BC.

    python benchmarks/rl.py --task summarize --data ../shared/data/scitldr_a --reward rougeL
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="summarize")
    parser.add_argument("--data", default=None, help="data path(s), comma-separated")
    parser.add_argument("--reward", default="rougeL")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--task-options", default=None, help="JSON task options")
    args = parser.parse_args(argv)

    import torch
    from transformers.utils import logging as hf_logging

    from seqil.algorithms import get_algorithm
    from seqil.algorithms.config import parse_config
    from seqil.algorithms.rl import RLCollator, RLTrainer
    from seqil.algorithms.setup import prepare
    from seqil.algorithms.trainer import make_trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    hf_logging.set_verbosity_error()
    out = tempfile.mkdtemp(prefix="seqil-bench-rl-")
    examples = args.steps * args.batch_size
    common = [
        "--task", args.task, "--output-dir", out, "--max-train-examples", str(examples),
        "--max-eval-examples", "1", "--max-steps", str(args.steps), "--disable-tqdm", "true",
        "--per-device-train-batch-size", str(args.batch_size), "--logging-steps", "100000",
    ]  # fmt: skip
    if args.data:
        common += ["--data", args.data]
    if args.task_options:
        common += ["--task-options", args.task_options]
    configs = {
        name: parse_config(
            get_algorithm(name)[0],
            common + ([] if name == "bc" else ["--reward", args.reward]),
            algo=name,
        )
        for name in ("bc", "scst", "mixed")
    }
    prepared = prepare(configs["scst"])
    train = prepared.train.select_columns(["input_ids", "labels"])
    rl_train = train.add_column("example_index", list(range(len(train))))
    print(
        f"{args.task}: {len(train)} examples, {args.steps} steps of batch {args.batch_size}, "
        f"vocabulary {len(prepared.tokenizer)}, {torch.get_num_threads()} thread(s), "
        f"reward {args.reward}",
        flush=True,
    )

    def run(name: str) -> float:
        config = configs[name]
        if name == "bc":
            trainer = make_trainer(prepared, train, args=config)
        else:
            trainer = RLTrainer(
                model=prepared.model, args=config, train_dataset=rl_train,
                data_collator=RLCollator(prepared.pad_id), processing_class=prepared.tokenizer,
                eos_id=prepared.eos_id, prepared=prepared, rl_config=config,
            )  # fmt: skip
        started = time.perf_counter()
        trainer.train()
        return (time.perf_counter() - started) / args.steps

    times: dict[str, list[float]] = {name: [] for name in configs}
    for repeat in range(args.repeats):
        for name in configs:
            times[name].append(run(name))
        print(f"  repeat {repeat + 1}/{args.repeats} done", flush=True)
    base = statistics.median(times["bc"])
    print(f"\n{'step':<8}{'median ms':>11}{'× BC':>8}")
    for name, values in times.items():
        value = statistics.median(values)
        verdict = ""
        if name == "scst":
            verdict = f"   (target ≤ 3×: {'met' if value / base <= 3 else 'MISSED'})"
        print(f"{name:<8}{1000 * value:>11.1f}{value / base:>8.2f}{verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
