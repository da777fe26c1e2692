"""What an iqlearn gradient step costs, as a ratio to a BC step, measured side by side.

Each learner runs as ``seqil train`` twice, at ``--steps`` and at a quarter of them, in
alternation (bc, iqlearn …, then again), and its cost per step is the difference of the two
wall times over the difference of steps — set-up, tokenizer, the final dev decode cancel.

    OMP_NUM_THREADS=1 python benchmarks/iqlearn_cost.py --task ner \\
        --data ../shared/data/wikiann_en --steps 200 --max-train-examples 2000

Rows: bc; iqlearn over the allowed actions (the default) and over the vocabulary, λ = 1;
iqlearn online (one policy sample per source added to the value term).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LEARNERS = {
    "bc": ["--algo", "bc"],
    "iqlearn (allowed)": ["--algo", "iqlearn", "--iq-action-set", "allowed"],
    "iqlearn (vocabulary)": ["--algo", "iqlearn", "--iq-action-set", "vocabulary"],
    "iqlearn online (k = 1)": ["--algo", "iqlearn", "--iq-online", "true"],
}


def run(args: argparse.Namespace, flags: list[str], steps: int, out: Path) -> float:
    recipe = "iqlearn" if "iqlearn" in flags else "bc"
    cmd = [
        sys.executable, "-m", "seqil.cli.main", "train", *flags, "--task", args.task,
        "--config", f"tasks/{args.task}/configs/{recipe}.yaml", "--output-dir", str(out),
        "--max-steps", str(steps), "--max-eval-examples", "8", "--disable-tqdm", "true",
        "--per-device-train-batch-size", str(args.batch_size), "--seed", "0",
        "--save-strategy", "no",
    ]  # fmt: skip
    if args.data:
        cmd += ["--data", args.data]
    if args.max_train_examples:
        cmd += ["--max-train-examples", str(args.max_train_examples)]
    started = time.perf_counter()
    result = subprocess.run(cmd, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{result.stdout[-2000:]}{result.stderr[-2000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="ner")
    parser.add_argument("--data", default=None)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--max-train-examples", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=1, help="alternating passes")
    args = parser.parse_args(argv)
    short = max(1, args.steps // 4)
    per_step: dict[str, list[float]] = {name: [] for name in LEARNERS}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for name, flags in LEARNERS.items():
                long_s = run(args, flags, args.steps, Path(tmp) / "long")
                short_s = run(args, flags, short, Path(tmp) / "short")
                per_step[name].append((long_s - short_s) / (args.steps - short))
    base = sum(per_step["bc"]) / len(per_step["bc"])
    print(f"{args.task}: {args.steps} vs {short} steps, batch {args.batch_size}")
    print("| learner | s / step | × BC step |")
    print("|---|---|---|")
    for name, values in per_step.items():
        mean = sum(values) / len(values)
        print(f"| {name} | {mean:.4f} | {mean / base:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
