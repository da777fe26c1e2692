"""The README tables of an exported study, from its committed records alone (report.json and
the cells' score.json): no weights, nothing rerun.

    python studies/tables.py studies/results/talk     # markdown on stdout
    python studies/tables.py studies/results/irl
"""

from __future__ import annotations

import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path


def interval(stat: dict) -> str:
    return f"{stat['point']:.3f} [{stat['low']:.3f}, {stat['high']:.3f}]"


def _anchor(task: dict, which: str) -> str:
    entry = task["anchors"].get(which)
    return "—" if not entry else f"{entry['name']}: {entry['score']:.4f}"


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        raise SystemExit("usage: python studies/tables.py RESULTS_DIR (a seqil study --export)")
    here = Path(args[0])
    report = json.loads((here / "report.json").read_text(encoding="utf-8"))
    (condition,) = report["conditions"]
    print("## BC check\n")
    print("| task | BC raw | strongest floor (raw) | BC − strongest [95 % t] | learnt | "
          "gap FR − TF [95 % t] | trivial (raw) | reference (raw) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for task in condition["tasks"]:
        check = task["bc_check"]
        bc = next((lr for lr in task["learners"] if lr["name"] == "bc"), None)
        if bc is None or check is None:
            continue
        gap = check["gap"]
        gap_text = f"{gap['mean']:+.3f}"
        if gap.get("low") is not None:
            gap_text += f" [{gap['low']:+.3f}, {gap['high']:+.3f}]"
        best = check.get("strongest")
        versus = "—"
        if best is not None:
            versus = f"{best['difference']:+.4f}"
            if best.get("low") is not None:
                versus += f" [{best['low']:+.4f}, {best['high']:+.4f}]"
        print(f"| {task['name']} | {bc['raw_mean']:.4f} ± {bc['raw_std']:.4f} | "
              f"{_anchor(task, 'strongest')} | {versus} | {check['learnt']} | "
              f"{gap_text} | {_anchor(task, 'trivial')} | "
              f"{_anchor(task, 'reference')} |")  # fmt: skip
    print("\n## Per task: raw mean ± std, normalised IQM [95 % CI], TF / FR error, steps\n")
    for task in condition["tasks"]:
        print(f"### {task['name']} ({task['metric']})\n")
        print("| learner | raw | normalised IQM | TF / FR | steps (all / policy) |")
        print("|---|---|---|---|---|")
        for lr in task["learners"]:
            print(f"| {lr['name']} | {lr['raw_mean']:.4f} ± {lr['raw_std']:.4f} | "
                  f"{interval(lr['stats']['iqm'])} | {lr['tf_error']:.3f} / {lr['fr_error']:.3f} | "
                  f"{lr['total_steps']:g} / {lr['train_steps']:g} |")  # fmt: skip
        print()
    ranked = sorted({lr["name"] for lr in condition["aggregate"]["learners"]})
    from seqil.study.report import below_floor

    unlearnt = [t["name"] for t in condition["tasks"] if below_floor(t["bc_check"])]
    shown = [t["name"] for t in condition["tasks"] if t["name"] not in unlearnt]
    print(f"## Aggregate over the tasks BC has learnt ({', '.join(shown) or 'none'}; normalised)\n")
    if unlearnt:
        print(f"Left out, BC not above the strongest floor: {', '.join(unlearnt)}.\n")
    if not ranked:
        print("No task is learnt: nothing is ranked.\n")
    print("| learner | IQM | optimality gap | mean |")
    print("|---|---|---|---|")
    for lr in condition["aggregate"]["learners"]:
        s = lr["stats"]
        print(f"| {lr['name']} | {interval(s['iqm'])} | {interval(s['optimality_gap'])} | "
              f"{interval(s['mean'])} |")  # fmt: skip
    print("\n## Probability of improvement\n")
    print("| X | Y | P(X > Y) [95 % CI] | kind |")
    print("|---|---|---|---|")
    for pair in condition["improvement"]:
        print(f"| {pair['x']} | {pair['y']} | {pair['point']:.2f} [{pair['low']:.2f}, "
              f"{pair['high']:.2f}] | {pair['kind']} |")  # fmt: skip
    print("\n## Cell cost (train + test evaluation seconds, mean over seeds; × bc_continued)\n")
    costs: dict[tuple[str, str], list[float]] = defaultdict(list)
    lattice: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for score in sorted(here.glob("*/*/seed-*/score.json")):
        cell = json.loads(score.read_text(encoding="utf-8"))
        costs[(cell["task"], cell["learner"])].append(cell["train_seconds"] + cell["eval_seconds"])
        if "lattice_metrics" in cell:
            lattice[(cell["task"], cell["learner"])].append(
                (cell["score"], cell["lattice_metrics"][cell["metric"]])
            )
    tasks = [t["name"] for t in condition["tasks"]]
    learners = [lr["name"] for lr in condition["tasks"][0]["learners"]]
    print("| learner | " + " | ".join(tasks) + " |")
    print("|---|" + "---|" * len(tasks))
    for name in learners:
        row = []
        for task in tasks:
            mean = statistics.mean(costs[(task, name)]) if costs[(task, name)] else float("nan")
            base = costs[(task, "bc_continued")]
            ratio = mean / statistics.mean(base) if base else float("nan")
            row.append(f"{mean:.0f} s ({ratio:.1f}×)")
        print(f"| {name} | " + " | ".join(row) + " |")
    total = sum(sum(v) for v in costs.values())
    print(f"\nAll cells: {total / 3600:.2f} h of one CPU thread each.")
    if lattice:
        print("\n## The lattice policy (its reward's CRF, Viterbi) beside the seq2seq policy\n")
        print("| task | learner | seq2seq (raw, mean ± std) | lattice policy | lattice − seq2seq "
              "(per seed) |")  # fmt: skip
        print("|---|---|---|---|---|")
        for (task, name), pairs in sorted(lattice.items()):
            seq, lat = [p[0] for p in pairs], [p[1] for p in pairs]
            diffs = [b - a for a, b in pairs]
            print(f"| {task} | {name} | {_mean_std(seq)} | {_mean_std(lat)} | "
                  f"{' '.join(f'{d:+.3f}' for d in diffs)} |")  # fmt: skip


def _mean_std(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.4f}"
    return f"{statistics.mean(values):.4f} ± {statistics.stdev(values):.4f}"


if __name__ == "__main__":
    main()
