"""Where a BC training step's time goes, and what the softmax over the allowed actions saves:
one policy, one batch stream, two losses side by side (issue 32 §2, "profile a step").

For each ``--action-softmax`` variant (``full``: over the vocabulary; ``auto``: over the
tags or the bag through the candidate head) the same prepared policy trains ``--steps``
steps, interleaved ``--repeats`` times; the median seconds per step and their ratio are
printed, then the top operators of one profiled run of each (``torch.profiler``, self CPU
time). Any ``seqil train`` option passes through (after ``--``).

    python benchmarks/bc_step.py --task ner --data ../shared/data/wikiann_en --steps 30 -- \\
        --config tasks/ner/configs/bc.yaml
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--data", default=None)
    parser.add_argument("--config", default=None, help="a BC recipe (YAML)")
    parser.add_argument("--steps", type=int, default=30, help="steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--top", type=int, default=12, help="operators listed per variant")
    args, rest = parser.parse_known_args(argv)
    rest = [r for r in rest if r != "--"]

    import torch
    from torch.profiler import ProfilerActivity, profile
    from transformers.utils import logging as hf_logging

    from seqil.algorithms.config import parse_config
    from seqil.algorithms.data import Collator
    from seqil.algorithms.imitation.bc import BCConfig
    from seqil.algorithms.setup import prepare
    from seqil.algorithms.trainer import make_trainer

    hf_logging.set_verbosity_error()
    cli = ["--task", args.task, "--output-dir", tempfile.mkdtemp(prefix="seqil-step-"),
           "--max-eval-examples", "1", "--disable-tqdm", "true", *rest]  # fmt: skip
    if args.data:
        cli += ["--data", args.data]
    config = parse_config(BCConfig, cli, yaml_file=args.config, algo="bc")
    prepared = prepare(config)
    rows = prepared.train.select_columns(["input_ids", "labels"])
    collate = Collator(prepared.pad_id)
    batch_size = int(config.per_device_train_batch_size)
    batches = [collate([rows[i] for i in range(start, start + batch_size)])
               for start in range(0, batch_size * args.steps, batch_size)]  # fmt: skip
    model = prepared.model.train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)
    trainers = {v: make_trainer(prepared, rows, action_softmax=v) for v in ("full", "auto")}

    def run(variant: str) -> float:
        trainer = trainers[variant]
        started = time.perf_counter()
        for batch in batches:
            count = int((batch["labels"] != -100).sum())
            loss = trainer.base_loss(model, dict(batch), num_items_in_batch=count)
            loss.backward()
            optimiser.step()
            optimiser.zero_grad(set_to_none=True)
        return (time.perf_counter() - started) / len(batches)

    run("full"), run("auto")  # warm-up
    times: dict[str, list[float]] = {"full": [], "auto": []}
    for _ in range(args.repeats):
        for variant in times:
            times[variant].append(run(variant))
    full, auto = (statistics.median(times[v]) for v in ("full", "auto"))
    print(
        f"{args.task}: vocabulary {model.config.vocab_size}, d_model {model.config.d_model}, "
        f"batch {batch_size}, {torch.get_num_threads()} thread(s), median of {args.repeats}"
    )
    print(f"  full softmax   : {1000 * full:7.1f} ms / step")
    print(f"  allowed (auto) : {1000 * auto:7.1f} ms / step   ({auto / full:.2f}x full)")
    for variant in ("full", "auto"):
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            run(variant)
        print(f"\n{variant}: top operators by self CPU time")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
