"""What one study cell of each learner costs, as a ratio to a BC cell of the same steps.

Each learner runs as the study runs it — ``seqil train`` with its recipe
``tasks/<task>/configs/<algo>.yaml``, the given step budget, started (like the talk's grid)
from one BC run when ``--init bc`` — one after the other in this process, so the ratios
are measured side by side on the same machine state. A cell's cost is its whole wall time
(set-up, DRIL's ensemble, RED's pre-fit, the RL steps and the final dev decode), next to
the gradient steps it spent (``total_steps``: the init's steps are not counted in the cell's
own cost, since the grid trains the BC init once per task × seed).

    OMP_NUM_THREADS=1 python benchmarks/study_cost.py --task ner \\
        --data ../shared/data/wikiann_en --steps 40 --max-train-examples 2000 \\
        --learners bc,knn,lwl,cr,bc_cr,gail,bc_gail,airl,bc_airl,red,bc_red,dril --init bc

Finished cells are reused (``--resume``); ``--fresh`` deletes the output folder first.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from seqil.runs import has_run_state

REWARD_LEARNERS = {"cr", "bc_cr", "gail", "bc_gail", "airl", "bc_airl", "red", "bc_red", "dril"}
LAZY_LEARNERS = {"knn", "lwl"}


def cell_command(args: argparse.Namespace, algo: str, out: Path, init: Path | None) -> list[str]:
    """The ``seqil train`` command of one cell."""
    cmd = [
        sys.executable, "-m", "seqil.cli.main", "train", "--algo", algo,
        "--config", f"tasks/{args.task}/configs/{algo}.yaml", "--task", args.task,
        "--output-dir", str(out), "--seed", str(args.seed), "--max-steps", str(args.steps),
        "--max-eval-examples", str(args.eval_examples), "--disable-tqdm", "true",
    ]  # fmt: skip
    if has_run_state(out):  # finished or killed: continue it (--resume needs a run)
        cmd.append("--resume")
    if args.data:
        cmd += ["--data", args.data]
    if args.max_train_examples:
        cmd += ["--max-train-examples", str(args.max_train_examples)]
    if init is not None:
        cmd += ["--model", str(init)]
    return cmd


def run_cell(cmd: list[str], out: Path) -> float:
    """Run one cell (skipped when its ``metrics.json`` exists: then its recorded time)."""
    record = out / "cell_seconds.json"
    if (out / "metrics.json").is_file() and record.is_file():
        return float(json.loads(record.read_text(encoding="utf-8"))["seconds"])
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with (out / "cell.log").open("w", encoding="utf-8") as log:
        result = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False)
    seconds = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed (exit {result.returncode}); see {out}/cell.log")
    record.write_text(json.dumps({"seconds": seconds}) + "\n", encoding="utf-8")
    return seconds


def table(rows: Sequence[dict], baseline: str = "bc") -> str:
    """Markdown: per learner its cell seconds, the ratio to ``baseline``'s, and its steps."""
    base = next((r["seconds"] for r in rows if r["learner"] == baseline), None)
    lines = [
        "| learner | cell seconds | × BC cell | policy steps | all steps (incl. init) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = "—" if not base else f"{r['seconds'] / base:.2f}"
        lines.append(
            f"| {r['learner']} | {r['seconds']:.1f} | {ratio} | {r['train_steps']:g} | "
            f"{r['total_steps']:g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, choices=["descramble", "ner", "summarize"])
    parser.add_argument("--data", default=None, help="data path(s), comma-separated")
    parser.add_argument("--learners", default="bc,cr,bc_cr,gail,bc_gail,airl,red,dril")
    parser.add_argument("--steps", type=int, default=40, help="gradient steps per cell")
    parser.add_argument("--max-train-examples", type=int, default=None)
    parser.add_argument("--eval-examples", type=int, default=50, help="dev examples decoded")
    parser.add_argument(
        "--init",
        choices=["bc", "none"],
        default="bc",
        help="start the reward and lazy learners from one BC run (the grid's)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/study-cost")
    parser.add_argument("--fresh", action="store_true", help="delete --out first")
    args = parser.parse_args(argv)
    learners = [name.strip().replace("-", "_") for name in args.learners.split(",") if name]
    if "bc" not in learners:
        learners.insert(0, "bc")
    root = Path(args.out)
    if args.fresh and root.exists():
        shutil.rmtree(root)
    init = None
    if args.init == "bc":
        init = root / "init-bc"
        run_cell(cell_command(args, "bc", init, None), init)
    rows = []
    for algo in learners:
        out = root / algo
        start = init if algo in REWARD_LEARNERS | LAZY_LEARNERS else None
        seconds = run_cell(cell_command(args, algo, out, start), out)
        metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        rows.append(
            {
                "learner": algo,
                "seconds": seconds,
                "train_steps": metrics.get("train_steps", 0.0),
                "total_steps": metrics.get("total_steps", metrics.get("train_steps", 0.0)),
            }
        )
        print(f"  {algo:<10} {seconds:7.1f} s", flush=True)
    text = table(rows)
    print(f"\n{args.task}: {args.steps} steps per cell, seed {args.seed}\n\n{text}")
    (root / "report.md").write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
