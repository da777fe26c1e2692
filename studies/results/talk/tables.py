"""The README tables of the talk grid, from the committed records alone (report.json and the
cells' score.json): no weights, nothing rerun.

    python studies/results/talk/tables.py            # markdown on stdout
"""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent


def interval(stat: dict) -> str:
    return f"{stat['point']:.3f} [{stat['low']:.3f}, {stat['high']:.3f}]"


def _anchor(task: dict, which: str) -> str:
    entry = task["anchors"].get(which)
    return "—" if not entry else f"{entry['name']}: {entry['score']:.4f}"


def main() -> None:
    report = json.loads((HERE / "report.json").read_text(encoding="utf-8"))
    (condition,) = report["conditions"]
    print("## BC check\n")
    print("| task | BC raw | BC normalised (mean, min) | floor | learnt | gap FR − TF [95 % t] "
          "| trivial (raw) | reference (raw) |")  # fmt: skip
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
        print(f"| {task['name']} | {bc['raw_mean']:.4f} ± {bc['raw_std']:.4f} | "
              f"{check['mean_normalised']:.3f}, {check['min_normalised']:.3f} | "
              f"{check['floor_policy']} ({check['floor_normalised']:.3f}) | {check['learnt']} | "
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
    print("## Aggregate over tasks (normalised)\n")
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
    for score in sorted(HERE.glob("*/*/seed-*/score.json")):
        cell = json.loads(score.read_text(encoding="utf-8"))
        costs[(cell["task"], cell["learner"])].append(cell["train_seconds"] + cell["eval_seconds"])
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


if __name__ == "__main__":
    main()
