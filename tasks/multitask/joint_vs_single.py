"""Does sharing one policy help or hurt each task of a family? Joint vs single, equal steps.

For every seed: one joint policy over the whole family (``seqil train --algo joint``,
K·S steps, proportional per-task batches), and one policy per task trained on that task
alone for S steps through the same code (a one-task family: same prefix, same encoding; its
tokenizer trained on that task's text only, as a single-task user's would be). Every run is
scored on each task's test split by ``seqil evaluate``. The report gives, per task, the
trivial policy (all-O tagging: span F1 0; the scrambled source copied: its token Kendall τ),
single and joint (mean ± 95 % t interval over seeds), their teacher-forced and free-running
errors, and the paired difference joint − single with its t interval: sharing helps or
hurts a task *beyond seed noise* when that interval excludes 0. Across tasks: the IQM of
the scores normalised per task (0 = trivial, 1 = the reference) with rliable's stratified
bootstrap interval.

    python tasks/multitask/joint_vs_single.py                 # run (resumable) and report
    python tasks/multitask/joint_vs_single.py --report-only   # rebuild the report
    python tasks/multitask/joint_vs_single.py --export studies/results/multitask_joint

Cells already evaluated are skipped, so an interrupted study resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
DEFAULT_FAMILY = "tasks/multitask/families/wikiann_descramble.yaml"
RECIPE = "tasks/multitask/configs/joint.yaml"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--family", default=DEFAULT_FAMILY, help="the family file")
    parser.add_argument("--output-dir", default="runs/multitask-joint", help="cells and report")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1")
    parser.add_argument("--steps-per-task", type=int, default=1000, help="S: a single run's steps")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--max-test-examples", type=int, default=1000, help="per task")
    parser.add_argument(
        "--train-options",
        default="--vocab-size 32000 --min-frequency 2 --max-eval-examples 100",
        help="more `seqil train` options for every run",
    )
    parser.add_argument(
        "--joint-label", default="joint",
        help="the joint row's name (its cells' folder): a control row beside the first",
    )  # fmt: skip
    parser.add_argument(
        "--joint-options", default="", help="more `seqil train` options for the joint row"
    )
    parser.add_argument("--report-only", action="store_true", help="report finished cells")
    parser.add_argument("--export", default=None, help="copy report and per-cell scores here")
    return parser.parse_args(argv)


# ---------------------------------------------------------------------------- the cells


def plan(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every cell: the joint run and one single run per task, for every seed."""
    from seqil.tasks.family import load_family

    family = load_family(REPO / args.family if not Path(args.family).exists() else args.family)
    out = Path(args.output_dir)
    (out / "families").mkdir(parents=True, exist_ok=True)
    cells = []
    for member in family.members:
        one = out / "families" / f"{member.name}.yaml"
        one.write_text(
            json.dumps({"name": member.name, "tasks": [member.as_dict()]}, indent=2) + "\n",
            encoding="utf-8",
        )  # JSON is YAML
    for seed in range(args.seeds):
        cells.append({
            "name": f"{args.joint_label}/seed{seed}", "kind": "joint", "seed": seed,
            "family": str(family.path), "steps": args.steps_per_task * len(family.members),
            "options": args.joint_options.split(),
        })  # fmt: skip
        for member in family.members:
            cells.append({
                "name": f"single-{member.name}/seed{seed}", "kind": "single", "seed": seed,
                "family": str(out / "families" / f"{member.name}.yaml"),
                "steps": args.steps_per_task, "task": member.name,
            })  # fmt: skip
    return cells


def run_cell(cell: dict[str, Any], args: argparse.Namespace) -> str:
    """Train and evaluate one cell (skipped when its evaluation exists); returns a line."""
    folder = Path(args.output_dir) / cell["name"]
    report = folder / "eval" / "report.json"
    if report.is_file():
        return f"{cell['name']}: done before"
    folder.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "TOKENIZERS_PARALLELISM": "false"}
    seqil = [sys.executable, "-m", "seqil.cli.main"]
    train = [
        *seqil, "train", "--algo", "joint", "--config", RECIPE, "--family", cell["family"],
        "--max-steps", str(cell["steps"]), "--seed", str(cell["seed"]),
        "--output-dir", str(folder / "run"), "--overwrite-output-dir",
        *args.train_options.split(), *cell.get("options", []),
    ]  # fmt: skip
    evaluate = [
        *seqil, "evaluate", "--model", str(folder / "run"), "--split", "test",
        "--max-examples", str(args.max_test_examples), "--output", str(folder / "eval"),
        "--threads", str(args.threads),
    ]  # fmt: skip
    with (folder / "log.txt").open("w", encoding="utf-8") as log:
        for command in (train, evaluate):
            log.write("$ " + " ".join(command) + "\n")
            log.flush()
            code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, env=env,
                                   cwd=os.getcwd())  # fmt: skip
            if code != 0:
                return f"{cell['name']}: FAILED ({code}), see {folder / 'log.txt'}"
    return f"{cell['name']}: finished"


# ---------------------------------------------------------------------------- the report


def trivial_scores(args: argparse.Namespace, cells: list[dict[str, Any]]) -> dict[str, float]:
    """Each task's trivial policy on the test rows the cells were scored on: all-O tagging
    (no span predicted: span F1 0) and, for descrambling, the scrambled source copied
    (its token Kendall τ against the encoded reference), with a single run's tokenizer."""
    from seqil.evaluation import load_run_split
    from seqil.mdp.batching import strip_reference
    from seqil.metrics.ordering import kendall_tau

    out: dict[str, float] = {}
    for cell in cells:
        if cell["kind"] != "single" or cell["task"] in out or cell["seed"] != 0:
            continue
        run = Path(args.output_dir) / cell["name"] / "run"
        if not (run / "metrics.json").is_file():
            continue
        loaded = load_run_split(str(run), split="test", max_examples=args.max_test_examples)
        member = loaded.task.members[0]
        if member.task == "ner":
            out[cell["task"]] = 0.0
            continue
        eos, pad = loaded.tokenizer.eos_token_id, loaded.tokenizer.pad_token_id
        scores = [
            kendall_tau(
                strip_reference(row["input_ids"][1:], eos, pad),
                strip_reference(row["labels"], eos, pad),
            )
            for row in loaded.encoded
        ]
        out[cell["task"]] = float(sum(scores) / len(scores))
    return out


def t_interval(values: list[float]) -> tuple[float, float, float]:
    """(mean, low, high): the 95 % t interval of the mean over seeds (NaN for one seed)."""
    from seqil.study.report import t_interval as interval_of

    interval = interval_of(values)
    low, high = interval if interval else (float("nan"), float("nan"))
    return float(sum(values) / len(values)), low, high


def collect(args: argparse.Namespace, cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Per task and seed: the joint and single scores and errors, from the evaluations."""
    rows: dict[str, dict[str, dict[int, dict[str, float]]]] = {}
    for cell in cells:
        path = Path(args.output_dir) / cell["name"] / "eval" / "report.json"
        if not path.is_file():
            continue
        report = json.loads(path.read_text(encoding="utf-8"))
        for entry in report["summary"]["tasks"]:
            if cell["kind"] == "single" and entry["task"] != cell["task"]:
                continue
            rows.setdefault(entry["task"], {}).setdefault(cell["kind"], {})[cell["seed"]] = {
                "score": entry["score"], "metric": entry["metric"],
                "tf_error": entry["tf_error"], "fr_error": entry["fr_error"],
            }  # fmt: skip
    return rows


def build_report(args: argparse.Namespace, cells: list[dict[str, Any]]) -> dict[str, Any]:
    import numpy as np
    from rliable import library, metrics

    rows = collect(args, cells)
    trivial = trivial_scores(args, cells)
    tasks = [t for t in rows if {"joint", "single"} <= set(rows[t])]
    table = []
    for task in tasks:
        seeds = sorted(set(rows[task]["joint"]) & set(rows[task]["single"]))
        single = [rows[task]["single"][s]["score"] for s in seeds]
        joint = [rows[task]["joint"][s]["score"] for s in seeds]
        entry: dict[str, Any] = {
            "task": task, "metric": rows[task]["joint"][seeds[0]]["metric"], "seeds": seeds,
            "trivial": trivial.get(task), "single": t_interval(single),
            "joint": t_interval(joint),
            "difference": t_interval([j - s for j, s in zip(joint, single, strict=True)]),
        }  # fmt: skip
        for kind in ("single", "joint"):
            tf = [rows[task][kind][s]["tf_error"] for s in seeds]
            fr = [rows[task][kind][s]["fr_error"] for s in seeds]
            entry[f"{kind}_tf"] = t_interval(tf)
            entry[f"{kind}_fr"] = t_interval(fr)
            entry[f"{kind}_gap"] = t_interval([f - t for f, t in zip(fr, tf, strict=True)])
        low, high = entry["difference"][1:]
        entry["verdict"] = (
            "joint better" if low > 0 else "joint worse" if high < 0 else "no difference"
        )
        table.append(entry)
    aggregate: dict[str, Any] = {}
    if table and all(e["trivial"] is not None for e in table):
        seeds = sorted(set.intersection(*(set(e["seeds"]) for e in table)))
        scores = {
            kind: np.array([[(rows[e["task"]][kind][s]["score"] - e["trivial"])
                             / (1.0 - e["trivial"]) for e in table] for s in seeds])
            for kind in ("single", "joint")
        }  # fmt: skip
        point, interval = library.get_interval_estimates(
            scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=10000
        )
        aggregate = {
            kind: {"iqm": float(point[kind][0]), "low": float(interval[kind][0][0]),
                   "high": float(interval[kind][1][0])}
            for kind in scores
        }  # fmt: skip
    return {"family": args.family, "steps_per_task": args.steps_per_task,
            "train_options": args.train_options, "max_test_examples": args.max_test_examples,
            "tasks": table, "aggregate": aggregate}  # fmt: skip


def _ci(value: tuple[float, float, float], digits: int = 3) -> str:
    mean, low, high = value
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def to_markdown(report: dict[str, Any]) -> str:
    lines = [
        "| task | metric | trivial | single | joint | joint − single | reading |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in report["tasks"]:
        trivial = "–" if e["trivial"] is None else f"{e['trivial']:.3f}"
        lines.append(
            f"| {e['task']} | {e['metric']} | {trivial} | {_ci(e['single'])} | "
            f"{_ci(e['joint'])} | {_ci(e['difference'])} | {e['verdict']} |"
        )
    lines += [
        "",
        "| task | single TF error | single FR error | FR − TF (single) | joint TF error | "
        "joint FR error | FR − TF (joint) |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in report["tasks"]:
        lines.append(
            f"| {e['task']} | {_ci(e['single_tf'])} | {_ci(e['single_fr'])} | "
            f"{_ci(e['single_gap'])} | {_ci(e['joint_tf'])} | {_ci(e['joint_fr'])} | "
            f"{_ci(e['joint_gap'])} |"
        )
    if report["aggregate"]:
        lines += ["", "| policy | IQM of normalised scores over tasks × seeds [95 % CI] |",
                  "|---|---|"]  # fmt: skip
        for kind, value in report["aggregate"].items():
            lines.append(
                f"| {kind} | {value['iqm']:.3f} [{value['low']:.3f}, {value['high']:.3f}] |"
            )
    return "\n".join(lines) + "\n"


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [e["task"] for e in report["tasks"]]
    fig, ax = plt.subplots(figsize=(1.6 * len(tasks) + 2, 3.6))
    for offset, kind, color in ((-0.15, "single", "tab:gray"), (0.15, "joint", "tab:blue")):
        means = [e[kind][0] for e in report["tasks"]]
        errs = [[e[kind][0] - e[kind][1] for e in report["tasks"]],
                [e[kind][2] - e[kind][0] for e in report["tasks"]]]  # fmt: skip
        ax.errorbar([i + offset for i in range(len(tasks))], means, yerr=errs, fmt="o",
                    color=color, capsize=4, label=kind)  # fmt: skip
    for i, e in enumerate(report["tasks"]):
        if e["trivial"] is not None:
            ax.plot([i - 0.3, i + 0.3], [e["trivial"]] * 2, color="tab:red", lw=1)
    ax.set_xticks(range(len(tasks)), tasks, rotation=20, ha="right")
    ax.set_ylabel("test score (span F1 / token Kendall τ)")
    family = Path(str(report.get("family", "?"))).stem
    label = report.get("joint_label") or "joint"
    ax.set_title(
        f"Joint study ({family}): {label} vs single at equal total steps, test split\n"
        f"(first {report.get('max_test_examples', '?')} examples; mean, 95 % t CI; red: trivial)",
        fontsize="medium",
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from datasets.utils.logging import disable_progress_bar

    disable_progress_bar()
    args = parse_args(argv)
    cells = plan(args)
    if not args.report_only:
        from tqdm.auto import tqdm

        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_cell, cell, args) for cell in cells]
            for future in tqdm(futures, desc="cells"):
                tqdm.write(future.result())
    report = build_report(args, cells)
    report["joint_label"], report["joint_options"] = args.joint_label, args.joint_options
    out = Path(args.output_dir)
    suffix = "" if args.joint_label == "joint" else f"_{args.joint_label}"
    (out / f"report{suffix}.json").write_text(json.dumps(report, indent=2) + "\n",
                                              encoding="utf-8")  # fmt: skip
    (out / f"report{suffix}.md").write_text(to_markdown(report), encoding="utf-8")
    if report["tasks"]:
        plot(report, out / f"joint_vs_single{suffix}.png")
    print(to_markdown(report))
    if args.export:
        export(args, cells, Path(args.export))
    failed = [c["name"] for c in cells
              if not (out / c["name"] / "eval" / "report.json").is_file()]  # fmt: skip
    if failed:
        print(f"{len(failed)} cell(s) unfinished: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


def export(args: argparse.Namespace, cells: list[dict[str, Any]], target: Path) -> None:
    """The report, figure and every cell's records (metrics, config, evaluation reports;
    no weights) under ``target``."""
    out = Path(args.output_dir)
    target.mkdir(parents=True, exist_ok=True)
    suffix = "" if args.joint_label == "joint" else f"_{args.joint_label}"
    for name in (f"report{suffix}.json", f"report{suffix}.md", f"joint_vs_single{suffix}.png"):
        if (out / name).is_file():
            shutil.copy2(out / name, target / name)
    shutil.copytree(out / "families", target / "families", dirs_exist_ok=True)
    for cell in cells:
        source = out / cell["name"]
        if not (source / "eval" / "report.json").is_file():
            continue
        dest = target / "cells" / cell["name"]
        dest.mkdir(parents=True, exist_ok=True)
        for name in ("metrics.json", "config.seqil.json"):
            shutil.copy2(source / "run" / name, dest / name)
        shutil.copy2(source / "eval" / "report.json", dest / "report.json")
        for task_report in (source / "eval").glob("*/report.json"):
            (dest / task_report.parent.name).mkdir(exist_ok=True)
            shutil.copy2(task_report, dest / task_report.parent.name / "report.json")

    # The strongest floors beside the report (studies/multitask_floors.py; issue 32 §1).
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "studies"))
    from multitask_floors import main as strongest_floors

    strongest_floors([str(target)])


if __name__ == "__main__":
    sys.exit(main())
