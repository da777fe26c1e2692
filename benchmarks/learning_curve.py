"""BC's learning curve: the dev metric against gradient steps and against CPU-minutes, with
the task's strongest and trivial floors as lines (issue 32 §2: a comparison of learners
means something only where BC has learnt the task and sits at a dev plateau).

One BC run per seed trains to the last point of ``--points``; at each point its greedy,
masked dev decode (the runs' own ``evaluate_policy``: ``max_eval_examples`` of
``eval_split``) is scored. Minutes are training time only (the evaluations are paused
out), on this machine's threads. Any ``seqil train`` option passes through.

    python benchmarks/learning_curve.py --task ner --data ../shared/data/wikiann_en \\
        --points 250,500,1000,1500 --seeds 0 --out runs/curve-ner -- \\
        --d-model 128 --learning-rate 0.002 --max-eval-examples 1000

Writes OUT/curve.json (every point: seed, steps, minutes, the metrics) and OUT/curve.png,
after every seed (a rerun skips the seeds already there). With ``--test`` each seed's final
policy is also scored on the whole test split, beside the floors on it (``test_rows``,
``test_floors``): the recipe's test figure from the same runs. Seeds run in separate
processes (one per core) are joined with ``--merge OUT A/curve.json B/curve.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--data", default=None)
    parser.add_argument("--points", default="250,500,1000", help="steps, comma-separated")
    parser.add_argument("--seeds", default="0", help="seeds, comma-separated")
    parser.add_argument("--out", required=True, help="folder for curve.json and curve.png")
    parser.add_argument("--config", default=None, help="a BC recipe (YAML); options override it")
    parser.add_argument("--test", action="store_true", help="score each final policy on test")
    parser.add_argument(
        "--table",
        action="store_true",
        help="print --out's curve.json as a markdown table (means, t intervals)",
    )
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="CURVE_JSON",
        help="join these curve.json files (same task and points) into --out",
    )
    args, rest = parser.parse_known_args(argv)
    rest = [r for r in rest if r != "--"]
    return args, rest


def run_seed(args: argparse.Namespace, extra: list[str], seed: int, points: list[int]):
    from transformers import TrainerCallback

    from seqil.algorithms.config import parse_config
    from seqil.algorithms.imitation.bc import BCConfig
    from seqil.algorithms.setup import prepare
    from seqil.algorithms.trainer import evaluate_policy, make_trainer
    from seqil.study.baselines import HEADLINE

    argv = ["--task", args.task, "--seed", str(seed), "--max-steps", str(points[-1]),
            "--output-dir", str(Path(args.out) / f"seed{seed}"), "--disable-tqdm", "true",
            "--report-to", "none", "--logging-steps", str(10**9), *extra]  # fmt: skip
    if args.data:
        argv += ["--data", args.data]
    config = parse_config(BCConfig, argv, yaml_file=args.config, algo="bc")
    prepared = prepare(config)
    rows: list[dict[str, Any]] = []

    class Points(TrainerCallback):
        def __init__(self) -> None:
            self.started, self.paused = time.perf_counter(), 0.0

        def on_step_end(self, a, state, control, model=None, **kwargs):  # type: ignore[override]
            if state.global_step not in points:
                return control
            held = time.perf_counter()
            was = model.training
            model.eval()
            metrics, _ = evaluate_policy(prepared)
            if was:
                model.train()
            minutes = (held - self.started - self.paused) / 60
            self.paused += time.perf_counter() - held
            rows.append({"seed": seed, "steps": state.global_step, "minutes": minutes,
                         **{k: float(v) for k, v in metrics.items()}})  # fmt: skip
            metric = HEADLINE.get(args.task, "score")
            print(f"seed {seed} step {state.global_step:>6}  {minutes:6.2f} min  "
                  f"{metric} {metrics.get(metric, float('nan')):.4f}  tf_error "
                  f"{metrics.get('tf_error', float('nan')):.3f}  fr_error "
                  f"{metrics.get('fr_error', float('nan')):.3f}", flush=True)  # fmt: skip
            return control

    trainer = make_trainer(prepared, prepared.train.select_columns(["input_ids", "labels"]))
    trainer.add_callback(Points())
    trainer.train()
    test = None
    if args.test:
        prepared.model.eval()
        raw = prepared.task.load(config.source, split="test")
        encoded = prepared.task.encode(raw, prepared.tokenizer)
        metrics, _ = evaluate_policy(prepared, encoded, raw)
        test = {"seed": seed, "steps": points[-1], **{k: float(v) for k, v in metrics.items()}}
        metric = HEADLINE.get(args.task, "score")
        print(f"seed {seed} test  {metric} {metrics.get(metric, float('nan')):.4f}", flush=True)
    return prepared, rows, test


def floors_of(prepared: Any, split: str | None = None) -> dict[str, Any]:
    """The strongest and trivial floors on the run's dev rows (or the whole ``split``),
    fitted on the run's train."""
    from seqil.study.baselines import split_floors

    config = prepared.config
    raw, encoded = prepared.eval_raw, prepared.eval
    if split is not None:
        raw = prepared.task.load(config.source, split=split)
        encoded = prepared.task.encode(raw, prepared.tokenizer)
    loaded = {"task": prepared.task, "tokenizer": prepared.tokenizer, "raw": raw,
              "encoded": encoded, "source": config.source,
              "saved": {"max_train_examples": config.max_train_examples}}  # fmt: skip
    return split_floors(loaded, split=split or config.eval_split)


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = report["floors"]["metric"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, x in zip(axes, ("steps", "minutes"), strict=True):
        for seed in sorted({r["seed"] for r in report["rows"]}):
            mine = [r for r in report["rows"] if r["seed"] == seed]
            ax.plot([r[x] for r in mine], [r[metric] for r in mine], marker="o",
                    label=f"BC seed {seed}")  # fmt: skip
        for key, style in (("strongest", "--"), ("trivial", ":")):
            floor = report["floors"].get(key)
            if floor:
                ax.axhline(floor["metrics"][metric], linestyle=style, color="grey",
                           label=f"{key} floor: {floor['name']}")  # fmt: skip
        ax.set_xlabel("gradient steps" if x == "steps" else "training CPU-minutes")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"dev {metric}")
    axes[1].legend(fontsize=7, loc="center right")
    fig.suptitle(f"BC learning curve: {report['task']} ({report['data'] or 'embedded data'}), "
                 f"dev split, first {report['examples']} examples", fontsize="medium")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(report: dict[str, Any], out: Path) -> None:
    from seqil.runs import write_json_atomic

    write_json_atomic(out / "curve.json", report)
    plot(report, out / "curve.png")


def merge(out: Path, paths: list[str]) -> dict[str, Any]:
    """One report from several runs' curve.json (seeds run in separate processes)."""
    reports = [json.loads(Path(p).read_text(encoding="utf-8")) for p in paths]
    first = reports[0]
    for other, path in zip(reports[1:], paths[1:], strict=True):
        for key in ("task", "data", "points", "config", "options", "examples"):
            if other[key] != first[key]:
                raise SystemExit(f"{path}: {key} differs from {paths[0]}'s")
    start = first["points"][0]
    seeds = [r["seed"] for report in reports for r in report["rows"] if r["steps"] == start]
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"a seed appears twice among {', '.join(paths)}")
    merged = {**first, "rows": [r for report in reports for r in report["rows"]],
              "test_rows": [r for rep in reports for r in rep.get("test_rows", [])]}  # fmt: skip
    write(merged, out)
    return merged


def _mean_interval(values: list[float]) -> str:
    from seqil.study.report import t_interval

    mean = sum(values) / len(values)
    interval = t_interval(values)
    if interval is None:
        return f"{mean:.3f} (1 seed)"
    return f"{mean:.3f} [{interval[0]:.3f}, {interval[1]:.3f}]"


def table(report: dict[str, Any]) -> str:
    """The curve as markdown: per point the headline metric's mean and 95 % t interval over
    seeds, the TF / FR error and the minutes; then each test row and the floors."""
    metric = report["floors"]["metric"]
    seeds = sorted({r["seed"] for r in report["rows"]})
    counted = f"{len(seeds)} seed" + "s" * (len(seeds) > 1)
    lines = [f"| steps | dev {metric}, mean [95 % t, {counted}] | TF / FR error | "
             "minutes (mean) |", "|---|---|---|---|"]  # fmt: skip
    for steps in report["points"]:
        at = [r for r in report["rows"] if r["steps"] == steps]
        if not at:
            continue
        tf = sum(r["tf_error"] for r in at) / len(at)
        fr = sum(r["fr_error"] for r in at) / len(at)
        minutes = sum(r["minutes"] for r in at) / len(at)
        lines.append(f"| {steps:,} | {_mean_interval([r[metric] for r in at])} | "
                     f"{tf:.3f} / {fr:.3f} | {minutes:.1f} |")  # fmt: skip
    for split, key in (("dev", "floors"), ("test", "test_floors")):
        floors = report.get(key) or {}
        for which in ("strongest", "trivial"):
            if floors.get(which):
                value = floors[which]["metrics"][metric]
                lines.append(f"\n{split} {which} floor ({floors[which]['name']}): {value:.3f}")
    tests = report.get("test_rows") or []
    if tests:
        values = [r[metric] for r in tests]
        counted = f"{len(tests)} seed" + "s" * (len(tests) > 1)
        lines.append(
            f"\ntest {metric} at {tests[0]['steps']:,} steps ({counted}: "
            + ", ".join(f"{v:.3f}" for v in values)
            + f"): {_mean_interval(values)}"
        )
        best = (report.get("test_floors") or {}).get("strongest")
        if best:
            from seqil.study.report import floor_gate

            gate = floor_gate(values, best["metrics"][metric])
            interval = ("" if gate["low"] is None
                        else f" [{gate['low']:+.3f}, {gate['high']:+.3f}]")  # fmt: skip
            lines.append(f"test − the strongest floor, paired over seeds: "
                         f"{gate['difference']:+.3f}{interval}")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args, extra = parse(argv)
    out = Path(args.out)
    if args.table:
        print(table(json.loads((out / "curve.json").read_text(encoding="utf-8"))))
        return 0
    out.mkdir(parents=True, exist_ok=True)
    if args.merge:
        merge(out, args.merge)
        print(f"written: {out / 'curve.json'}, {out / 'curve.png'}")
        return 0
    points = sorted({int(p) for p in args.points.split(",") if p.strip()})
    if not points or points[0] < 1:
        raise SystemExit("--points: positive step counts, comma-separated")
    report: dict[str, Any] = {"task": args.task, "data": args.data, "points": points,
                              "config": args.config, "options": extra, "rows": [],
                              "test_rows": []}  # fmt: skip
    path = out / "curve.json"
    if path.is_file():  # a rerun: keep the seeds already measured with these options
        saved = json.loads(path.read_text(encoding="utf-8"))
        if any(saved.get(k) != report[k] for k in ("task", "data", "points", "config", "options")):
            raise SystemExit(f"{path} holds a curve with other options; give another --out")
        report = saved
    done = {r["seed"] for r in report["rows"]}
    for seed in (int(s) for s in args.seeds.split(",")):
        if seed in done:
            print(f"seed {seed}: already in {path}", flush=True)
            continue
        prepared, mine, test = run_seed(args, extra, seed, points)
        report["rows"] += mine
        report["examples"] = len(prepared.eval_raw)
        report.setdefault("floors", floors_of(prepared))
        if test is not None:
            report["test_rows"].append(test)
            report.setdefault("test_floors", floors_of(prepared, "test"))
        write(report, out)
    floors = report["floors"]
    for key in ("strongest", "trivial"):
        if floors.get(key):
            print(f"{key} floor ({floors[key]['name']}): "
                  f"{floors[key]['metrics'][floors['metric']]:.4f}")  # fmt: skip
    print(f"written: {out / 'curve.json'}, {out / 'curve.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
