"""Cost of one learner epoch relative to a behaviour-cloning epoch, side by side.

On the same N training examples and the default tiny model:

- BC epoch: one pass of teacher forcing over the N references;
- DAgger epoch: a batched, KV-cached roll-in of π = β π* + (1 − β) π̂ over the N inputs
  (per-state mixing, so the expert is queried during decoding), oracle labels for every
  visited state, and one training pass over the N labelled trajectories;
- AggreVaTe epoch: the same with the exact Q* table collected and soft targets
  ∝ exp(−Q*/τ) trained on.

Every variant runs ``--repeats`` times, interleaved, and the medians are compared (absolute
times on shared CPUs drift by ±30–50 %; ratios measured in one run are what to read).
Targets: DAgger ≤ 1.3× BC, AggreVaTe ≤ 1.5× BC.

    python benchmarks/learners.py [--data PATH[,PATH]] [--examples 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="descramble")
    parser.add_argument("--data", default=None, help="data path(s), comma-separated")
    parser.add_argument("--examples", type=int, default=2000, help="training examples N")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--beta", type=float, default=0.5, help="DAgger's expert share")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)

    import torch
    from transformers.utils import logging as hf_logging

    from seqil.algorithms.collect import collect
    from seqil.algorithms.config import ImitationConfig, parse_config
    from seqil.algorithms.losses import SOFT_TEMPERATURE
    from seqil.algorithms.setup import prepare
    from seqil.algorithms.trainer import make_trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    hf_logging.set_verbosity_error()
    out = tempfile.mkdtemp(prefix="seqil-bench-")
    cli = [
        "--task", args.task, "--output-dir", out, "--max-train-examples", str(args.examples),
        "--max-eval-examples", "1", "--num-train-epochs", "1", "--disable-tqdm", "true",
        "--per-device-train-batch-size", str(args.batch_size), "--logging-steps", "100000",
    ]  # fmt: skip
    if args.data:
        cli += ["--data", args.data]
    config = parse_config(ImitationConfig, cli)
    prepared = prepare(config)
    train = prepared.train.select_columns(["input_ids", "labels"])
    n = len(train)
    print(
        f"{args.task}: {n} training examples, vocabulary {len(prepared.tokenizer)}, "
        f"batch {args.batch_size}, {torch.get_num_threads()} thread(s), tiny T5 "
        f"({sum(p.numel() for p in prepared.model.parameters()):,} parameters)",
        flush=True,
    )

    def fit(dataset, **kwargs) -> None:
        make_trainer(prepared, dataset, **kwargs).train()

    phases: dict[str, dict[str, list[float]]] = {"bc": {}, "dagger": {}, "aggrevate": {}}

    def timed(variant: str, phase: str, work: Callable[[], object]) -> object:
        started = time.perf_counter()
        result = work()
        phases[variant].setdefault(phase, []).append(time.perf_counter() - started)
        return result

    for repeat in range(args.repeats):
        timed("bc", "train", lambda: fit(train))
        data = timed(
            "dagger",
            "roll-in + label",
            lambda seed=repeat: collect(
                prepared, prepared.train, beta=args.beta, seed=seed, desc="dagger"
            ),
        )
        timed("dagger", "train", lambda data=data: fit(data))
        data = timed(
            "aggrevate",
            "roll-in + label",
            lambda seed=repeat: collect(
                prepared, prepared.train, beta=args.beta, seed=seed, with_costs=True, desc="agg"
            ),
        )
        timed("aggrevate", "train", lambda data=data: fit(data, soft_temperature=SOFT_TEMPERATURE))
        print(f"  repeat {repeat + 1}/{args.repeats} done", flush=True)

    def total(variant: str) -> float:
        runs = zip(*phases[variant].values(), strict=True)
        return statistics.median(sum(parts) for parts in runs)

    bc = total("bc")
    print(f"\n{'epoch':<11}{'median s':>10}{'× BC':>8}   phases (median s)")
    for variant, target in (("bc", None), ("dagger", 1.3), ("aggrevate", 1.5)):
        parts = ", ".join(f"{k} {statistics.median(v):.2f}" for k, v in phases[variant].items())
        ratio = total(variant) / bc
        verdict = (
            ""
            if target is None
            else f"  (target ≤ {target}×: {'met' if ratio <= target else 'MISSED'})"
        )
        print(f"{variant:<11}{total(variant):>10.2f}{ratio:>8.2f}   {parts}{verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
