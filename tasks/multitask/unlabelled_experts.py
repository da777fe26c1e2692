"""Demonstrations from unlabelled experts: does EM find the experts, and does each cluster
imitate its expert better than one policy on the pooled mixture? (issue 21 §1)

For every pool (``families/pool_ner.yaml``: WikiANN and WNUT-17 tagging — two annotation
schemes, two domains; ``families/pool_descramble.yaml``: descrambling of film-review and
news sentences) and seed, three rows at equal optimizer steps:

- ``em``: ``seqil train --algo em_mixture`` (``configs/em_mixture.yaml``, K = 2), its
  steps S counted as the learner counts them (the shared BC start, every M-step);
- ``pooled``: one BC policy on the pooled demonstrations, S steps (the baseline the issue
  names: what a user who ignores that there are several experts gets);
- ``labelled``: one BC policy per expert on that expert's demonstrations alone, S / K steps
  each (the control: what knowing the hidden partition is worth at the same total).

Both BC rows use a constant learning rate, as EM's M-steps do. Everything is scored on
each expert's test rows by ``seqil evaluate``: the routed mixture, each cluster alone
(cluster j is expert e's when most of e's training demonstrations are j's), the pooled and
the labelled policies. The report gives cluster purity and the adjusted Rand index against
the hidden origin (training responsibilities; test routing), and per expert the trivial
policy (all-O tagging: span F1 0; the scrambled source copied: its token Kendall τ), each
row's score (mean and 95 % t interval over seeds) and the paired difference own cluster −
pooled, with the pooled policy's teacher-forced and free-running errors.

    python tasks/multitask/unlabelled_experts.py                 # run (resumable), report
    python tasks/multitask/unlabelled_experts.py --report-only
    python tasks/multitask/unlabelled_experts.py --export studies/results/multitask_em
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

POOLS = {
    "ner": "tasks/multitask/families/pool_ner.yaml",
    "descramble": "tasks/multitask/families/pool_descramble.yaml",
}
RECIPE = "tasks/multitask/configs/em_mixture.yaml"
ROWS = ("em_routed", "em_own", "pooled", "labelled")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output-dir", default="runs/multitask-em")
    parser.add_argument("--pools", default="ner,descramble", help="of " + ", ".join(POOLS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2, help="cells at a time")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--max-test-examples", type=int, default=300, help="per expert")
    parser.add_argument(
        "--em-options", default="", help="more `seqil train` options for the em row"
    )
    parser.add_argument(
        "--train-options",
        default="--vocab-size 32000 --min-frequency 2 --max-eval-examples 200",
        help="`seqil train` options of every run",
    )
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--export", default=None, help="copy report, figure and scores here")
    return parser.parse_args(argv)


# ---------------------------------------------------------------------------- the cells


def _run(commands: list[list[str]], log: Path, threads: int) -> int:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "TOKENIZERS_PARALLELISM": "false"}
    with log.open("a", encoding="utf-8") as handle:
        for command in commands:
            handle.write("$ " + " ".join(command) + "\n")
            handle.flush()
            code = subprocess.call(command, stdout=handle, stderr=subprocess.STDOUT, env=env)
            if code:
                return code
    return 0


def _evaluate(seqil: list[str], model: Path, out: Path, args: argparse.Namespace) -> list[str]:
    return [*seqil, "evaluate", "--model", str(model), "--split", "test",
            "--max-examples", str(args.max_test_examples), "--output", str(out),
            "--threads", str(args.threads)]  # fmt: skip


def run_cell(pool: str, seed: int, args: argparse.Namespace) -> str:
    """EM, then the pooled and labelled BC rows at its step count; each run evaluated.
    A finished step (its ``eval/report.json``) is skipped, so a cell resumes."""
    from seqil.tasks.family import load_family

    family_file = POOLS[pool]
    cell = Path(args.output_dir) / pool / f"seed{seed}"
    cell.mkdir(parents=True, exist_ok=True)
    log = cell / "log.txt"
    seqil = [sys.executable, "-m", "seqil.cli.main"]
    common = ["--seed", str(seed), *args.train_options.split()]
    em = cell / "em"
    if not (em / "eval" / "report.json").is_file():
        # An interrupted EM run continues from its last saved iteration.
        again = (
            "--resume" if (em / "run" / "em" / "state.json").is_file() else "--overwrite-output-dir"
        )
        train = [*seqil, "train", "--algo", "em_mixture", "--config", RECIPE,
                 "--family", family_file, *common, *args.em_options.split(),
                 "--output-dir", str(em / "run"), again]  # fmt: skip
        if _run([train, _evaluate(seqil, em / "run", em / "eval", args)], log, args.threads):
            return f"{cell}: em FAILED, see {log}"
    mixture = json.loads((em / "run" / "mixture.json").read_text(encoding="utf-8"))
    steps = int(mixture["train_steps"])
    for j in range(int(mixture["clusters"])):
        out = em / f"eval-cluster-{j}"
        if not (out / "report.json").is_file():
            model = em / "run" / "clusters" / f"cluster-{j}"
            if _run([_evaluate(seqil, model, out, args)], log, args.threads):
                return f"{cell}: cluster {j} evaluation FAILED, see {log}"
    bc = [*seqil, "train", "--algo", "bc", "--task", "pooled", "--lr-scheduler-type", "constant",
          *common]  # fmt: skip
    family = load_family(family_file)
    rows = [("pooled", family_file, steps)]
    for member in family.members:
        one = cell / "families" / f"{member.name}.yaml"
        one.parent.mkdir(parents=True, exist_ok=True)
        one.write_text(json.dumps({"name": member.name, "tasks": [member.as_dict()]}) + "\n")
        rows.append((f"labelled-{member.name}", str(one), steps // len(family.members)))
    for name, family_path, budget in rows:
        folder = cell / name
        if (folder / "eval" / "report.json").is_file():
            continue
        options = json.dumps({"family": family_path})
        train = [*bc, "--task-options", options, "--max-steps", str(budget),
                 "--output-dir", str(folder / "run"), "--overwrite-output-dir"]  # fmt: skip
        if _run([train, _evaluate(seqil, folder / "run", folder / "eval", args)], log,
                args.threads):  # fmt: skip
            return f"{cell}: {name} FAILED, see {log}"
    return f"{cell}: finished"


# ---------------------------------------------------------------------------- the report


def _read(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


def trivial_scores(args: argparse.Namespace, pool: str) -> dict[str, float]:
    """Each expert's trivial policy on its test rows (``seqil.study.baselines.TRIVIAL``:
    all-O tagging, or the scrambled source copied), scored by the task's own metric."""
    from seqil.evaluation import load_run_split
    from seqil.study.baselines import trivial_by_origin
    from seqil.tasks.family import DEFAULT_METRICS

    run = Path(args.output_dir) / pool / "seed0" / "pooled" / "run"
    if not (run / "metrics.json").is_file():
        return {}
    loaded = load_run_split(str(run), split="test", max_examples=args.max_test_examples)
    return trivial_by_origin(loaded, DEFAULT_METRICS[loaded.task.kind])


def entity_rows(pool: str) -> list[bool] | None:
    """For a tagging pool, whether each training demonstration (pool order) tags any entity:
    an all-O demonstration is what either annotation scheme may produce, so only the others
    can reveal their expert. None for other pools."""
    from seqil.tasks import get_task

    task = get_task("pooled", family=POOLS[pool])
    if task.kind != "ner":
        return None
    raw = task.load(None, split="train")
    return [any(tag != "O" for tag in target.split()) for target in raw["target"]]


def informative_agreement(cell: Path, informative: list[bool]) -> dict[str, Any] | None:
    """Purity and ARI of the training responsibilities on the demonstrations that tag an
    entity, and how the all-O ones fell."""
    from seqil.metrics.clustering import cluster_agreement

    saved = _read(cell / "em" / "run" / "responsibilities.json")
    if saved is None or len(saved["rows"]) != len(informative):
        return None
    rows = saved["rows"]
    clusters = [max(range(len(r["z"])), key=r["z"].__getitem__) for r in rows]
    keep = [i for i, flag in enumerate(informative) if flag]
    out: dict[str, Any] = dict(cluster_agreement([clusters[i] for i in keep],
                                                 [rows[i]["origin"] for i in keep]))  # fmt: skip
    out["all_o_share"] = {o: sum(1 for r, f in zip(rows, informative, strict=True)
                                 if r["origin"] == o and not f)
                          / max(1, sum(1 for r in rows if r["origin"] == o))
                          for o in dict.fromkeys(r["origin"] for r in rows)}  # fmt: skip
    return out


def collect(args: argparse.Namespace, pool: str) -> dict[str, Any]:
    """Per seed: clustering agreement, every row's score on every expert, pooled errors."""
    from seqil.tasks.family import DEFAULT_METRICS, load_family

    family = load_family(POOLS[pool])
    metric = DEFAULT_METRICS[family.members[0].task]
    seeds: dict[int, dict[str, Any]] = {}
    informative = entity_rows(pool)
    for seed in range(args.seeds):
        cell = Path(args.output_dir) / pool / f"seed{seed}"
        routed = _read(cell / "em" / "eval" / "report.json")
        pooled = _read(cell / "pooled" / "eval" / "report.json")
        mixture = _read(cell / "em" / "run" / "mixture.json")
        if routed is None or pooled is None or mixture is None:
            continue
        labelled = {m.name: _read(cell / f"labelled-{m.name}" / "eval" / "report.json")
                    for m in family.members}  # fmt: skip
        if any(r is None for r in labelled.values()):
            continue
        entry: dict[str, Any] = {
            "train": mixture["train_agreement"],
            "test_routing": routed["mixture"]["routing_agreement"],
            "steps": mixture["train_steps"], "iterations": len(mixture["log_likelihoods"]),
            "priors": mixture["priors"], "scores": {},
            "train_entity_rows": None if informative is None
            else informative_agreement(cell, informative),
            "pooled_errors": {"tf_error": pooled["errors"]["tf_error"],
                              "fr_error": pooled["errors"]["fr_error"]},
        }  # fmt: skip
        owner = mixture["cluster_majority_origin"]
        for member in family.members:
            name = member.name
            own = [j for j, o in enumerate(owner) if o == name]
            own_score = None
            if own:  # with two clusters for one expert, the one with more of its rows
                best = max(own, key=lambda j: routed["mixture"]["per_origin"][name]["routed"][j])
                alone = _read(cell / "em" / f"eval-cluster-{best}" / "report.json")
                own_score = alone["per_origin"][name][metric] if alone else None
            entry["scores"][name] = {
                "em_routed": routed["mixture"]["per_origin"][name][metric],
                "em_own": own_score,
                "pooled": pooled["per_origin"][name][metric],
                "labelled": labelled[name]["per_origin"][name][metric],
            }
        seeds[seed] = entry
    return {"metric": metric, "experts": family.names, "seeds": seeds}


def build_report(args: argparse.Namespace) -> dict[str, Any]:
    from seqil.study.report import t_interval

    def ci(values: list[float]) -> dict[str, Any]:
        values = [v for v in values if v is not None]
        if not values:
            return {"mean": None, "low": None, "high": None, "n": 0, "iqm": None}
        interval = t_interval(values)
        low, high = interval if interval else (None, None)
        return {"mean": sum(values) / len(values), "low": low, "high": high, "n": len(values),
                "iqm": _iqm(values)}  # fmt: skip

    pools = {}
    for pool in args.pools.split(","):
        data = collect(args, pool)
        seeds = data["seeds"]
        if not seeds:
            continue
        trivial = trivial_scores(args, pool)
        per_expert = {}
        for name in data["experts"]:
            rows = {row: ci([s["scores"][name][row] for s in seeds.values()]) for row in ROWS}
            mine = [s["scores"][name] for s in seeds.values()]
            rows["own_minus_pooled"] = ci(
                [m["em_own"] - m["pooled"] for m in mine if m["em_own"] is not None]
            )
            rows["routed_minus_pooled"] = ci([s["scores"][name]["em_routed"]
                                              - s["scores"][name]["pooled"]
                                              for s in seeds.values()])  # fmt: skip
            rows["trivial"] = trivial.get(name)
            per_expert[name] = rows
        pools[pool] = {
            "metric": data["metric"], "seeds": sorted(seeds),
            "train_purity": ci([s["train"]["purity"] for s in seeds.values()]),
            "train_adjusted_rand": ci([s["train"]["adjusted_rand"] for s in seeds.values()]),
            "test_purity": ci([s["test_routing"]["purity"] for s in seeds.values()]),
            "test_adjusted_rand": ci([s["test_routing"]["adjusted_rand"]
                                      for s in seeds.values()]),  # fmt: skip
            "train_entity_purity": ci([s["train_entity_rows"]["purity"] for s in seeds.values()
                                       if s.get("train_entity_rows")]),
            "train_entity_adjusted_rand": ci([s["train_entity_rows"]["adjusted_rand"]
                                              for s in seeds.values()
                                              if s.get("train_entity_rows")]),
            "steps": ci([s["steps"] for s in seeds.values()]),
            "iterations": ci([s["iterations"] for s in seeds.values()]),
            "pooled_tf_error": ci([s["pooled_errors"]["tf_error"] for s in seeds.values()]),
            "pooled_fr_error": ci([s["pooled_errors"]["fr_error"] for s in seeds.values()]),
            "experts": per_expert, "per_seed": seeds,
        }  # fmt: skip
    return {"max_test_examples": args.max_test_examples, "em_options": args.em_options,
            "pools": pools}  # fmt: skip


def _iqm(values: list[float]) -> float | None:
    """The interquartile mean over seeds (rliable); None below 2 values."""
    import numpy as np
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.asarray(values)[:, None])) if len(values) > 1 else None


def _fmt(entry: dict[str, Any] | None) -> str:
    if not entry or entry.get("mean") is None:
        return "–"
    if entry.get("low") is None:
        return f"{entry['mean']:.3f} (n = {entry['n']})"
    return f"{entry['mean']:.3f} [{entry['low']:.3f}, {entry['high']:.3f}]"


def to_markdown(report: dict[str, Any]) -> str:
    lines = []
    for pool, data in report["pools"].items():
        n = len(data["seeds"])
        lines += [f"### Pool `{pool}` ({data['metric']}; {n} seeds, mean [95 % t interval])", "",
                  "| clustering | train (responsibilities) | test (routing) |", "|---|---|---|",
                  f"| purity | {_fmt(data['train_purity'])} | {_fmt(data['test_purity'])} |",
                  f"| adjusted Rand | {_fmt(data['train_adjusted_rand'])} | "
                  f"{_fmt(data['test_adjusted_rand'])} |",
                  *([f"| purity, demonstrations tagging an entity | "
                     f"{_fmt(data['train_entity_purity'])} | |",
                     f"| adjusted Rand, demonstrations tagging an entity | "
                     f"{_fmt(data['train_entity_adjusted_rand'])} | |"]
                    if data.get("train_entity_purity", {}).get("n") else []), "",
                  f"Steps per run: {_fmt(data['steps'])}; EM iterations {_fmt(data['iterations'])}."
                  f" Pooled BC errors: teacher-forced {_fmt(data['pooled_tf_error'])}, "
                  f"free-running {_fmt(data['pooled_fr_error'])}.", "",
                  "| expert | trivial | pooled BC | EM own cluster | EM routed | labelled BC "
                  "(control) | own − pooled | routed − pooled |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, rows in data["experts"].items():
            trivial = rows["trivial"]
            lines.append(
                f"| {name} | {'–' if trivial is None else f'{trivial:.3f}'} | "
                f"{_fmt(rows['pooled'])} | {_fmt(rows['em_own'])} | {_fmt(rows['em_routed'])} | "
                f"{_fmt(rows['labelled'])} | {_fmt(rows['own_minus_pooled'])} | "
                f"{_fmt(rows['routed_minus_pooled'])} |"
            )
        lines += ["", "IQM over seeds (rliable):", "",
                  "| expert | pooled BC | EM own cluster | EM routed | labelled BC | own − pooled "
                  "| routed − pooled |", "|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, rows in data["experts"].items():
            cells = [
                rows[k].get("iqm")
                for k in (
                    "pooled",
                    "em_own",
                    "em_routed",
                    "labelled",
                    "own_minus_pooled",
                    "routed_minus_pooled",
                )
            ]
            lines.append(f"| {name} | " + " | ".join("–" if v is None else f"{v:.3f}"
                                                     for v in cells) + " |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pools = report["pools"]
    if not pools:
        return
    fig, axes = plt.subplots(1, len(pools), figsize=(5.2 * len(pools), 3.4), squeeze=False)
    labels = {"pooled": "pooled BC", "em_own": "EM own cluster", "em_routed": "EM routed",
              "labelled": "labelled BC"}  # fmt: skip
    for ax, (pool, data) in zip(axes[0], pools.items(), strict=True):
        experts = list(data["experts"])
        width = 0.8 / len(labels)
        for k, (row, label) in enumerate(labels.items()):
            means, errors = [], [[], []]
            for name in experts:
                entry = data["experts"][name][row]
                mean = entry["mean"] if entry["mean"] is not None else float("nan")
                means.append(mean)
                low = entry["low"] if entry["low"] is not None else mean
                high = entry["high"] if entry["high"] is not None else mean
                errors[0].append(mean - low)
                errors[1].append(high - mean)
            xs = [i + (k - (len(labels) - 1) / 2) * width for i in range(len(experts))]
            ax.bar(xs, means, width, yerr=errors, capsize=2, label=label)
        ax.set_xticks(range(len(experts)), experts)
        ax.set_title(f"pool {pool} ({data['metric']}, test)")
        top = max([abs(e[r]["mean"] or 0.0) for e in data["experts"].values() for r in labels]
                  + [1e-9])  # fmt: skip
        for i, name in enumerate(experts):
            if all(not data["experts"][name][r]["mean"] for r in labels):
                # No bar at all reads as a plotting fault: say what it means.
                ax.text(i, top * 0.08, "0 for every row:\nnothing learnt", ha="center",
                        va="bottom", fontsize=8)  # fmt: skip
    axes[0][0].legend(fontsize=8)
    fig.suptitle(
        "Unlabelled experts: EM vs pooled and labelled BC, test split; mean and 95 % t "
        "interval over seeds",
        fontsize="medium",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def export(args: argparse.Namespace, target: Path) -> None:
    """Report, figure and every run's metrics and evaluation report (no weights)."""
    out = Path(args.output_dir)
    target.mkdir(parents=True, exist_ok=True)
    for name in ("report.json", "report.md", "unlabelled_experts.png"):
        if (out / name).is_file():
            shutil.copy2(out / name, target / name)
    for pattern in ("*/seed*/**/metrics.json", "*/seed*/**/report.json", "*/seed*/**/mixture.json",
                    "*/seed*/**/config.seqil.json"):  # fmt: skip
        for path in out.glob(pattern):
            relative = path.relative_to(out)
            (target / relative.parent).mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target / relative)

    # The strongest floors beside the report (studies/multitask_floors.py; issue 32 §1).
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "studies"))
    from multitask_floors import main as strongest_floors

    strongest_floors([str(target)])


def main(argv: list[str] | None = None) -> int:
    from datasets.utils.logging import disable_progress_bar
    from tqdm.auto import tqdm

    disable_progress_bar()
    args = parse_args(argv)
    unknown = sorted(set(args.pools.split(",")) - set(POOLS))
    if unknown:
        raise SystemExit(f"--pools: unknown {unknown}; expected some of {', '.join(POOLS)}")
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        cells = [(pool, seed) for seed in range(args.seeds) for pool in args.pools.split(",")]
        with ThreadPoolExecutor(max_workers=args.jobs) as pool_:
            futures = [pool_.submit(run_cell, pool, seed, args) for pool, seed in cells]
            for future in tqdm(futures, desc="cells"):
                tqdm.write(future.result())
    report = build_report(args)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    (out / "report.md").write_text(to_markdown(report), encoding="utf-8")
    plot(report, out / "unlabelled_experts.png")
    print(to_markdown(report))
    if args.export:
        export(args, Path(args.export))
    return 0


if __name__ == "__main__":
    sys.exit(main())
