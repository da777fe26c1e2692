"""Lifelong IRL on WikiANN's seven entity-type tasks (issue 21 §2): ELIRL against
independent MaxEnt IRL per task, sequential fine-tuning of one reward and the joint reward
over the tasks seen, all on one frozen encoder per task order, 5 orders (seeds). With
``--recipe tasks/multitask/configs/elirl.descramble.yaml`` the same study runs the sampled
form on three descrambling corpora (``families/lifelong_descramble.yaml``).

Per seed the order of ``families/lifelong_ner.yaml``'s tasks is drawn from the seed (every
method of a seed sees the same order). The first run of a seed trains the frozen encoder
(BC, ``encoder_steps`` on the first task of the order); the others read it
(``--model RUN/encoder --encoder-steps 0``), so every method of a seed has the same
features, and each method's step count is the encoder's steps plus its own L-BFGS
iterations.

    # the basis size and sparsity, chosen on the validation split (one order)
    python tasks/multitask/lifelong.py --seeds 1 --eval-split validation \\
        --grid 2:0.1,3:0.1,5:0.1,3:0.01,3:1 --output-dir runs/lifelong-dev
    # the comparison on the test split, ELIRL with the validation's choice
    python tasks/multitask/lifelong.py --seeds 5 --choose-from runs/lifelong-dev/report.json \\
        --output-dir runs/lifelong --export studies/results/multitask_lifelong

    # the sampled form on descrambling: the same two steps, its own recipe
    python tasks/multitask/lifelong.py --recipe tasks/multitask/configs/elirl.descramble.yaml \
        --seeds 1 --eval-split validation --grid 1:0.01,2:0.001,2:0.01,2:0.1 \
        --max-eval-examples 300 --output-dir runs/lifelong-descramble-dev

Reported per method: the average metric over the tasks seen after each task (mean and 95 %
t interval over the orders, IQM beside), the final average, BWT and FWT
(``seqil.metrics.transfer``) and FWT's b_j, the zero reward's decode: on the lattice every
word O (span F1 0, the trivial floor); in the sampled form the frozen policy's greedy output,
beside the trivial policy (the scrambled source copied).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
FAMILY = "tasks/multitask/families/lifelong_ner.yaml"
RECIPE = "tasks/multitask/configs/elirl.yaml"
METHODS = {  # the report's rows: (elirl method, extra flags)
    "elirl": ("elirl", []),
    "elirl_reverse": ("elirl", ["--reverse-transfer", "true"]),
    "independent": ("independent", []),
    "sequential": ("sequential", []),
    "joint": ("joint", []),
}


METRIC_LABELS = {"span_f1": "Span F1", "token_kendall_tau": "Token Kendall τ"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default=RECIPE, help="the elirl config (family and budget)")
    parser.add_argument("--seeds", type=int, default=5, help="task orders (one per seed)")
    parser.add_argument("--eval-split", default="test", help="the split every row is scored on")
    parser.add_argument("--max-eval-examples", type=int, default=500,
                        help="sentences per task scored")  # fmt: skip
    parser.add_argument("--methods", default=",".join(METHODS),
                        help=f"rows, of {', '.join(METHODS)}")  # fmt: skip
    parser.add_argument("--grid", default=None,
                        help="validation mode: elirl only, one run per k:mu setting")  # fmt: skip
    parser.add_argument("--choose-from", default=None,
                        help="a validation run's report.json: its best k:mu for elirl")  # fmt: skip
    parser.add_argument("--basis-size", type=int, default=3)
    parser.add_argument("--sparsity", type=float, default=0.1)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--output-dir", default="runs/lifelong")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--export", default=None, help="copy report, figure and records here")
    return parser.parse_args(argv)


def choose(report_file: str) -> tuple[int, float]:
    """The (k, μ) of the best final average in a validation report."""
    report = json.loads(Path(report_file).read_text(encoding="utf-8"))
    if report.get("split") == "test":
        raise SystemExit(f"--choose-from {report_file}: a test report; choose on validation")
    best = max(report["rows"], key=lambda r: r["final_average"][0])
    return int(best["basis_size"]), float(best["sparsity"])


def run(name: str, flags: list[str], folder: Path, threads: int, recipe: str = RECIPE) -> None:
    """One ``seqil train --algo elirl`` run (resumed where it stopped, skipped when done)."""
    if (folder / "lifelong.json").is_file():
        return
    command = [
        sys.executable,
        "-m",
        "seqil.cli.main",
        "train",
        "--algo",
        "elirl",
        "--config",
        recipe,
        *flags,
        "--output-dir",
        str(folder),
        "--report-to",
        "none",
    ]
    if (folder / "elirl" / "state.json").is_file():
        command.append("--resume")
    elif folder.exists():
        shutil.rmtree(folder)  # a run that saved nothing: start it again
    env = {"OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(REPO)}
    folder.parent.mkdir(parents=True, exist_ok=True)
    with (folder.parent / f"{folder.name}.log").open("w") as log:
        done = subprocess.run(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                              env={**os.environ, **env}, check=False)  # fmt: skip
    if done.returncode:
        raise SystemExit(f"{name}: failed, see {folder.parent / f'{folder.name}.log'}")
    print(f"{name}: done", flush=True)


def settings(args: argparse.Namespace) -> dict[str, list[str]]:
    """The rows to run: name → flags of ``seqil train --algo elirl``."""
    common = ["--eval-split", args.eval_split, "--max-eval-examples", str(args.max_eval_examples)]
    if args.grid:
        rows = {}
        for item in args.grid.split(","):
            k, mu = item.split(":")
            rows[f"elirl_k{int(k)}_mu{float(mu)}"] = [*common, "--basis-size", k,
                                                      "--sparsity", mu]  # fmt: skip
        return rows
    k, mu = choose(args.choose_from) if args.choose_from else (args.basis_size, args.sparsity)
    rows = {}
    for name in args.methods.split(","):
        method, extra = METHODS[name]
        rows[name] = [*common, "--method", method, "--basis-size", str(k), "--sparsity",
                      str(mu), *extra]  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = Path(args.output_dir)
    rows = settings(args)
    if not args.report_only:
        for seed in range(args.seeds):
            first = None
            for name, flags in rows.items():
                folder = out / f"seed{seed}" / name
                seeded = [*flags, "--seed", str(seed)]
                if first is not None:
                    seeded += ["--model", str(first / "encoder"), "--encoder-steps", "0"]
                run(f"seed {seed} {name}", seeded, folder, args.threads, args.recipe)
                first = first or folder
    report = build_report(args, rows)
    if "independent" in rows and not args.grid and report["form"] == "lattice":
        report["broadest_task_control"] = broadest_task_control(args)
    if report["form"] == "sampled":
        report["copied_source"] = copied_source_floor(args, next(iter(rows)))
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    (out / "report.md").write_text(to_markdown(report), encoding="utf-8")
    plot(report, out / "lifelong.png")
    print(to_markdown(report))
    if args.export:
        export(out, Path(args.export), rows, args.seeds)
    return 0


# ---------------------------------------------------------------------------- report
def _stat(values: list[float]) -> list[float]:
    """[mean, low, high]: the 95 % t interval over orders (NaN bounds for one)."""
    from seqil.study.report import t_interval

    interval = t_interval(values)
    low, high = interval if interval else (float("nan"), float("nan"))
    return [float(sum(values) / len(values)), low, high]


def _iqm(values: list[float]) -> float | None:
    import numpy as np
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.asarray(values)[:, None])) if len(values) > 1 else None


def build_report(args: argparse.Namespace, rows: dict[str, list[str]]) -> dict[str, Any]:
    out = Path(args.output_dir)
    table = []
    encoder_steps = None
    for name in rows:
        records = []
        for seed in range(args.seeds):
            path = out / f"seed{seed}" / name / "lifelong.json"
            if path.is_file():
                records.append(json.loads(path.read_text(encoding="utf-8")))
        if not records:
            continue
        first = json.loads((out / "seed0" / next(iter(rows)) / "metrics.json").read_text())
        encoder_steps = first["encoder_steps"]
        config = json.loads((out / "seed0" / name / "config.seqil.json").read_text())
        tasks = len(records[0]["order"])
        curve = [[r["average_after"][t] for r in records] for t in range(tasks)]
        steps = [encoder_steps + json.loads((out / f"seed{s}" / name / "metrics.json")
                 .read_text())["lbfgs_iterations"] for s in range(len(records))]  # fmt: skip
        table.append({
            "name": name, "orders": len(records), "curve": [_stat(v) for v in curve],
            "basis_size": config["basis_size"], "sparsity": config["sparsity"],
            "curve_iqm": [_iqm(v) for v in curve],
            "final_average": _stat(curve[-1]), "final_iqm": _iqm(curve[-1]),
            "bwt": _stat([r["bwt"] for r in records]), "fwt": _stat([r["fwt"] for r in records]),
            "steps": _stat(steps), "values": [r["average_after"] for r in records],
            "orders_seen": [r["order"] for r in records],
            "trivial": _stat([sum(r["baseline"]) / len(r["baseline"]) for r in records]),
        })  # fmt: skip
    by_name = {row["name"]: row for row in table}
    reference = by_name.get("independent")
    for row in table:  # the paired difference per order: same order, same encoder
        if reference is not None and row["orders"] == reference["orders"]:
            row["minus_independent"] = _stat([a[-1] - b[-1] for a, b in
                                              zip(row["values"], reference["values"],
                                                  strict=True)])  # fmt: skip
    some = out / "seed0" / next(iter(rows)) / "lifelong.json"
    record = json.loads(some.read_text(encoding="utf-8")) if some.is_file() else {}
    return {"split": args.eval_split, "max_eval_examples": args.max_eval_examples,
            "recipe": args.recipe, "form": record.get("form", "lattice"),
            "metric": record.get("metric", "span_f1"), "order_tasks": record.get("order"),
            "encoder_steps": encoder_steps, "rows": table}  # fmt: skip


def copied_source_floor(args: argparse.Namespace, row: str) -> dict[str, float]:
    """Each task's trivial policy on the rows every method is scored on (the scrambled
    source copied: ``seqil.study.baselines.TRIVIAL``), by the study's metric."""
    from seqil.evaluation import load_run_split
    from seqil.study.baselines import trivial_by_origin

    run_dir = Path(args.output_dir) / "seed0" / row
    if not (run_dir / "lifelong.json").is_file():
        return {}
    metric = json.loads((run_dir / "lifelong.json").read_text(encoding="utf-8"))["metric"]
    loaded = load_run_split(str(run_dir), split=args.eval_split,
                            max_examples=args.max_eval_examples)  # fmt: skip
    return trivial_by_origin(loaded, metric)


BROADEST = "all"  # the task whose annotation tags every type


def broadest_task_control(args: argparse.Namespace) -> dict[str, Any] | None:
    """The control for a one-reward-serves-all reading: every task decoded, over its own
    tags, with the independent fit of the all-types task (``BROADEST``) — a reward the
    other tasks' masks restrict — against each task's own fit, per order (cached)."""
    from seqil.evaluation import load_lifelong_split

    out = Path(args.output_dir)
    cache = out / "broadest_control.json"
    done = json.loads(cache.read_text()) if cache.is_file() else {}
    for seed in range(args.seeds):
        run_dir = out / f"seed{seed}" / "independent"
        if str(seed) in done or not (run_dir / "lifelong.json").is_file():
            continue
        record, thetas, tasks = load_lifelong_split(
            str(run_dir), split=args.eval_split, max_examples=args.max_eval_examples
        )
        broad = {n: tasks.score(thetas[BROADEST], n)[record["metric"]] for n in record["order"]}
        own = record["results"][-1]
        done[str(seed)] = {"broadest": broad, "own": dict(zip(record["order"], own, strict=True))}
        cache.write_text(json.dumps(done, indent=2) + "\n", encoding="utf-8")
    if not done:
        return None
    means = {kind: [sum(d[kind].values()) / len(d[kind]) for d in done.values()]
             for kind in ("broadest", "own")}  # fmt: skip
    return {"orders": len(done), "broadest_average": _stat(means["broadest"]),
            "own_average": _stat(means["own"]),
            "difference": _stat([b - o for b, o in zip(means["broadest"], means["own"],
                                                       strict=True)]),
            "per_order": done}  # fmt: skip


def _fmt(stat: list[float]) -> str:
    mean, low, high = stat
    if low != low:  # one order: no interval
        return f"{mean:.3f}"
    return f"{mean:.3f} [{low:.3f}, {high:.3f}]"


def to_markdown(report: dict[str, Any]) -> str:
    rows = report["rows"]
    if not rows:
        return "(no finished runs)\n"
    tasks = len(rows[0]["curve"])
    label = METRIC_LABELS.get(report.get("metric", "span_f1"), report.get("metric"))
    lines = [f"{label} ({report['split']}, {report['max_eval_examples']} "
             "sentences per task), "
             "mean [95 % t CI] over task orders; IQM beside the final average.", "",
             "| method | orders | final average | IQM | − independent (paired) | BWT | FWT | "
             "steps |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for row in rows:
        iqm = "–" if row["final_iqm"] is None else f"{row['final_iqm']:.3f}"
        paired = _fmt(row["minus_independent"]) if "minus_independent" in row else "–"
        lines.append(f"| {row['name']} | {row['orders']} | {_fmt(row['final_average'])} | "
                     f"{iqm} | {paired} | {_fmt(row['bwt'])} | {_fmt(row['fwt'])} | "
                     f"{row['steps'][0]:.0f} |")  # fmt: skip
    control = report.get("broadest_task_control")
    if control:
        lines += ["", f"Control ({control['orders']} orders): every task decoded with the "
                  f"independent fit of the all-types task, over its own tags: average "
                  f"{_fmt(control['broadest_average'])}, against each task's own fit "
                  f"{_fmt(control['own_average'])}; paired difference "
                  f"{_fmt(control['difference'])}."]  # fmt: skip
    if report.get("form") == "sampled":
        copied = report.get("copied_source") or {}
        floor = (sum(copied.values()) / len(copied)) if copied else float("nan")
        per = ", ".join(f"{k} {v:.3f}" for k, v in copied.items())
        lines += ["", f"The zero reward decodes the frozen policy's greedy output (BC on the "
                  f"order's first task): average {rows[0]['trivial'][0]:.3f}, FWT's b_j. "
                  f"The trivial policy (the scrambled source copied): average {floor:.3f} "
                  f"({per})."]  # fmt: skip
    else:
        lines += ["", f"The zero reward (every word O) scores {rows[0]['trivial'][0]:.3f} on "
                  "every task: the trivial floor, and FWT's b_j."]  # fmt: skip
    lines += ["",
              "Average over the tasks seen, after each task (mean over orders):", "",
              "| method | " + " | ".join(f"t = {t + 1}" for t in range(tasks)) + " |",
              "|---|" + "---|" * tasks]  # fmt: skip
    for row in rows:
        lines.append(f"| {row['name']} | " + " | ".join(f"{c[0]:.3f}" for c in row["curve"]) + " |")
    return "\n".join(lines) + "\n"


def plot(report: dict[str, Any], path: Path) -> None:
    """The average over the tasks seen after each task, per method: the mean over orders
    with its 95 % t interval as error bars, each method nudged sideways and drawn in its own
    style, so that methods level with each other stay visible (shared bands hid them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["rows"]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    styles = ["-", "--", ":", "-.", (0, (5, 1))]
    markers = ["o", "s", "^", "D", "v", "P", "X"]
    width = 0.24
    for k, row in enumerate(rows):
        shift = (k - (len(rows) - 1) / 2) * width / max(1, len(rows) - 1)
        xs = [t + 1 + shift for t in range(len(row["curve"]))]
        means = [c[0] for c in row["curve"]]
        lows, highs = [c[1] for c in row["curve"]], [c[2] for c in row["curve"]]
        bars = None
        if all(v == v and v is not None for v in lows):  # NaN: one order, no interval
            bars = [[m - lo for m, lo in zip(means, lows, strict=True)],
                    [hi - m for m, hi in zip(means, highs, strict=True)]]  # fmt: skip
        ax.errorbar(xs, means, yerr=bars, label=row["name"], linestyle=styles[k % len(styles)],
                    marker=markers[k % len(markers)], markersize=4, capsize=2, linewidth=1.2,
                    elinewidth=0.8, alpha=0.9)  # fmt: skip
    ax.set_xticks(range(1, len(rows[0]["curve"]) + 1))
    ax.set_xlabel("tasks seen")
    metric = report.get("metric", "span_f1")
    label = METRIC_LABELS.get(metric, metric)
    ax.set_ylabel(f"average {label[0].lower() + label[1:]} over the tasks seen")
    orders = max(int(row["orders"]) for row in rows)
    form = "descrambling, sampled form" if report.get("form") == "sampled" else "NER, lattice"
    ax.set_title(
        f"Lifelong IRL ({form}), {report['split']} split\n{orders} task order"
        f"{'s' if orders != 1 else ''}: mean and 95 % t interval (methods nudged apart)",
        fontsize="medium",
    )
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def export(out: Path, target: Path, rows: dict[str, list[str]], seeds: int) -> None:
    """Report, figure and each run's records (no weights) into ``target``."""
    target.mkdir(parents=True, exist_ok=True)
    for name in ("report.json", "report.md", "lifelong.png", "broadest_control.json"):
        if not (out / name).is_file():
            continue
        shutil.copy2(out / name, target / name)
    for seed in range(seeds):
        for name in rows:
            run_dir = out / f"seed{seed}" / name
            if not (run_dir / "lifelong.json").is_file():
                continue
            dest = target / f"seed{seed}" / name
            dest.mkdir(parents=True, exist_ok=True)
            for record in ("lifelong.json", "metrics.json", "config.seqil.json"):
                shutil.copy2(run_dir / record, dest / record)

    # The strongest floors beside the report (studies/multitask_floors.py; issue 32 §1).
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "studies"))
    from multitask_floors import main as strongest_floors

    strongest_floors([str(target)])


if __name__ == "__main__":
    sys.exit(main())
