"""Few-shot curves: held-out tasks adapted from k demonstrations, per initialisation.

For every seed, six initialisations are built on the meta-training family
(``families/meta_train.yaml``) at an equal budget of gradient passes P:

- ``maml``, ``fomaml``, ``reptile``: meta-trained (``configs/<algo>.yaml``; outer steps =
  P / (meta_batch × passes per task));
- ``joint``: joint BC over the family, P steps;
- ``single``: BC on one related task alone, P steps (``wikiann_all`` for the tagging
  targets, ``descramble_pos`` for descrambling);
- ``scratch``: the joint run's tokenizer with freshly initialised weights (no training).

Each is adapted by ``seqil adapt`` to every held-out task of ``families/meta_test.yaml``
from k ∈ {1, 5, 20, 100} demonstrations (the same k demonstrations for every
initialisation of a seed) and scored on the task's test split. The report gives mean and
95 % t interval over seeds per (target, initialisation, k) and plots the curves.

How to adapt is itself a choice, and the meta-learners were trained for one particular
adaptation (their inner loop: a few SGD steps), so it is made per initialisation on the
validation split: ``--adapt`` lists settings ``optimizer:lr:steps``; a validation run
adapts with all of them, and ``--choose-from`` its ``report.json`` gives each
initialisation the setting with the highest validation score (mean over targets and k)
for the test run.

    python tasks/multitask/few_shot.py --seeds 1 --eval-split validation \
        --adapt adam:1e-3:20,adam:1e-3:100,sgd:0.1:3,sgd:0.1:100 --output-dir runs/fs-dev
    python tasks/multitask/few_shot.py --seeds 5 --choose-from runs/fs-dev/report.json
    python tasks/multitask/few_shot.py --report-only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

META_TRAIN = "tasks/multitask/families/meta_train.yaml"
META_TEST = "tasks/multitask/families/meta_test.yaml"
METHODS = ("maml", "fomaml", "reptile", "joint", "single", "scratch")
SINGLE_SOURCE = {"ner": "wikiann_all", "descramble": "descramble_pos"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output-dir", default="runs/multitask-fewshot")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--shots", default="1,5,20,100")
    parser.add_argument("--passes", type=int, default=1200, help="P: gradient passes per init")
    parser.add_argument(
        "--adapt",
        default="adam:1e-3:20",
        help="adaptation settings optimizer:lr:steps, comma-separated (each init gets all)",
    )
    parser.add_argument(
        "--choose-from",
        default=None,
        help="a validation report.json: each init adapts only with its best setting there",
    )
    parser.add_argument("--max-test-examples", type=int, default=200, help="per target")
    parser.add_argument(
        "--eval-split", default="test", help="the split scored (validation for calibrating)"
    )
    parser.add_argument("--jobs", type=int, default=2, help="base runs at a time")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--train-options", default="--vocab-size 32000 --min-frequency 2 --max-eval-examples 50"
    )
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--export", default=None, help="copy report, figure and scores here")
    args = parser.parse_args(argv)
    args.settings = [parse_setting(text) for text in args.adapt.split(",")]
    return args


def parse_setting(text: str) -> tuple[str, float, int]:
    """``"adam:1e-3:20"`` → ``("adam", 0.001, 20)``, with a clear error otherwise."""
    parts = text.strip().replace("_", ":").split(":")
    try:
        optimizer, lr, steps = parts[0], float(parts[1]), int(parts[2])
    except (IndexError, ValueError):
        raise SystemExit(
            f"--adapt: {text!r}: expected optimizer:lr:steps, e.g. adam:1e-3:20"
        ) from None
    if optimizer not in ("adam", "sgd") or lr <= 0 or steps < 0 or len(parts) != 3:
        raise SystemExit(f"--adapt: {text!r}: expected adam|sgd, lr > 0, steps >= 0")
    return optimizer, lr, steps


def setting_tag(setting: tuple[str, float, int]) -> str:
    """The setting's folder name, ``adam_0.001_20`` (``parse_setting`` reads it back)."""
    optimizer, lr, steps = setting
    return f"{optimizer}_{lr:g}_{steps}"


def choose_settings(report_file: str) -> dict[str, str]:
    """Per initialisation, the setting whose mean validation score (over targets, k) is highest."""
    report = json.loads(Path(report_file).read_text(encoding="utf-8"))
    if report.get("split") == "test":
        raise SystemExit(f"--choose-from {report_file}: a test-split report; choose on validation")
    means: dict[str, dict[str, list[float]]] = {}
    for row in report["rows"]:
        means.setdefault(row["method"], {}).setdefault(row["setting"], []).append(row["score"][0])
    return {method: max(by, key=lambda tag: sum(by[tag]) / len(by[tag]))
            for method, by in means.items()}  # fmt: skip


# ---------------------------------------------------------------------------- base runs


def base_commands(args: argparse.Namespace, seed: int, out: Path) -> dict[str, list[str]]:
    """The ``seqil train`` command of every trained initialisation of ``seed``."""
    import yaml

    seqil = [sys.executable, "-m", "seqil.cli.main", "train"]
    common = ["--seed", str(seed), *args.train_options.split()]
    commands = {}
    for algo in ("maml", "fomaml", "reptile"):
        recipe = yaml.safe_load(Path(f"tasks/multitask/configs/{algo}.yaml").read_text())
        per_task = recipe["inner_steps"] + (0 if algo == "reptile" else 1)
        outer = max(1, args.passes // (recipe["meta_batch"] * per_task))
        recipe_file = f"tasks/multitask/configs/{algo}.yaml"
        commands[algo] = [*seqil, "--algo", algo, "--config", recipe_file,
                          "--max-steps", str(outer), *common]  # fmt: skip
    joint = "tasks/multitask/configs/joint.yaml"
    steps = ["--max-steps", str(args.passes)]
    commands["joint"] = [*seqil, "--algo", "joint", "--config", joint, "--family", META_TRAIN,
                         *steps, *common]  # fmt: skip
    for kind, name in SINGLE_SOURCE.items():
        family = str(out / "families" / f"{name}.yaml")
        commands[f"single_{kind}"] = [*seqil, "--algo", "joint", "--config", joint,
                                      "--family", family, *steps, *common]  # fmt: skip
    return commands


def run_base(name: str, command: list[str], folder: Path, threads: int) -> str:
    if (folder / "metrics.json").is_file():
        return f"{folder}: done before"
    folder.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "TOKENIZERS_PARALLELISM": "false"}
    command = [*command, "--output-dir", str(folder), "--overwrite-output-dir"]
    with (folder.parent / f"{folder.name}.log").open("w", encoding="utf-8") as log:
        log.write("$ " + " ".join(command) + "\n")
        log.flush()
        code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    return f"{folder}: {'finished' if code == 0 else f'FAILED ({code})'}"


def make_scratch(joint: Path, folder: Path, seed: int) -> None:
    """The joint run with its weights re-initialised (same tokenizer and config)."""
    import shutil

    import torch
    from transformers import T5ForConditionalGeneration

    if (folder / "metrics.json").is_file():
        return
    shutil.copytree(joint, folder, dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("rounds", "predictions.jsonl"))  # fmt: skip
    config = T5ForConditionalGeneration.from_pretrained(str(joint)).config
    torch.manual_seed(seed)
    T5ForConditionalGeneration(config).save_pretrained(str(folder))
    (folder / "metrics.json").write_text(json.dumps({"total_steps": 0.0}) + "\n")


# ---------------------------------------------------------------------------- adaptation


def adapt_cell(args: argparse.Namespace, setting: tuple[str, float, int], base: Path, target: str,
               shots: int, seed: int, folder: Path) -> dict[str, Any]:  # fmt: skip
    from seqil.algorithms.multitask.adapt import AdaptConfig, adapt

    scores = folder / "metrics.json"
    if scores.is_file():
        return json.loads(scores.read_text(encoding="utf-8"))
    config = AdaptConfig(
        model=str(base), task=target, family=META_TEST, output_dir=str(folder), shots=shots,
        optimizer=setting[0], learning_rate=setting[1], steps=setting[2], seed=seed,
        eval_split=args.eval_split,
        max_eval_examples=args.max_test_examples,
    )  # fmt: skip
    return adapt(config)


def main(argv: list[str] | None = None) -> int:
    from datasets.utils.logging import disable_progress_bar
    from tqdm.auto import tqdm

    from seqil.tasks.family import load_family

    disable_progress_bar()
    args = parse_args(argv)
    out = Path(args.output_dir)
    (out / "families").mkdir(parents=True, exist_ok=True)
    train_family = load_family(META_TRAIN)
    for name in SINGLE_SOURCE.values():
        member = train_family.member(name)
        spec = {"name": name, "tasks": [member.as_dict()]}
        (out / "families" / f"{name}.yaml").write_text(json.dumps(spec, indent=2) + "\n")
    targets = load_family(META_TEST).members
    shots = [int(k) for k in args.shots.split(",")]
    tags = {setting_tag(setting): setting for setting in args.settings}
    chosen = {method: list(tags) for method in METHODS}
    if args.choose_from:
        best = choose_settings(args.choose_from)
        missing = [m for m in METHODS if m not in best]
        if missing:
            raise SystemExit(f"--choose-from {args.choose_from}: no rows for {missing}")
        chosen = {method: [best[method]] for method in METHODS}
        tags = {tag: parse_setting(tag) for tag in best.values()}
    if not args.report_only:
        jobs = []
        for seed in range(args.seeds):
            for name, command in base_commands(args, seed, out).items():
                jobs.append((name, command, out / f"seed{seed}" / name))
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_base, n, c, f, args.threads) for n, c, f in jobs]
            for future in tqdm(futures, desc="initialisations"):
                tqdm.write(future.result())
        import torch

        torch.set_num_threads(args.jobs)
        cells = [(seed, method, tag, target, k) for seed in range(args.seeds) for method in METHODS
                 for tag in chosen[method] for target in targets for k in shots]  # fmt: skip
        for seed, method, tag, target, k in tqdm(cells, desc="adaptations"):
            root = out / f"seed{seed}"
            if method == "scratch":
                make_scratch(root / "joint", root / "scratch", seed)
            base = root / (f"single_{target.task}" if method == "single" else method)
            if not (base / "metrics.json").is_file():
                continue
            folder = root / "adapt" / tag / method / f"{target.name}-k{k}"
            adapt_cell(args, tags[tag], base, target.name, k, seed, folder)
    report = build_report(args, targets, shots, chosen)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    (out / "report.md").write_text(to_markdown(report), encoding="utf-8")
    plot(report, out / "few_shot.png")
    print(to_markdown(report))
    if args.export:
        export(out, Path(args.export))
    return 0


# ---------------------------------------------------------------------------- report


def _t_interval(values: list[float]) -> list[float]:
    """[mean, low, high] over seeds: the 95 % t interval (NaN bounds for one seed)."""
    from seqil.study.report import t_interval

    interval = t_interval(values)
    low, high = interval if interval else (float("nan"), float("nan"))
    return [float(sum(values) / len(values)), low, high]


def _iqm(values: list[float]) -> dict[str, float] | None:
    """The IQM over seeds with its stratified-bootstrap 95 % interval (rliable)."""
    import numpy as np

    from seqil.study.report import interval_estimates

    if len(values) < 2:
        return None
    scores = np.asarray(values, dtype=float)[:, None]
    return interval_estimates(scores, reps=2000, seed=0, per_task=True)["iqm"]


#: The exposure-bias figures every adapted cell records (teacher-forced and free-running
#: per-token error on the scored test sentences).
ERRORS = ("tf_error", "fr_error", "error_gap")


def anchors(args: argparse.Namespace, targets: Any, shots: list[int],
            chosen: dict[str, list[str]]) -> dict[str, Any]:  # fmt: skip
    """Each target's trivial policy (all-O tagging, the scrambled source copied:
    ``seqil.study.baselines.TRIVIAL``) on the same test sentences the cells score, encoded
    with the tokenizer of one adapted cell."""
    from seqil.evaluation import load_policy
    from seqil.mdp.batching import strip_reference
    from seqil.study.baselines import TRIVIAL, score_outputs
    from seqil.tasks import get_task

    out, found = Path(args.output_dir), {}
    for target in targets:
        cells = [out / f"seed{seed}" / "adapt" / chosen["scratch"][0] / "scratch"
                 / f"{target.name}-k{shots[0]}" for seed in range(args.seeds)]  # fmt: skip
        cells = [c for c in cells if (c / "metrics.json").is_file()]
        if not cells:
            continue
        _, tokenizer = load_policy(str(cells[0]))
        task = get_task(target.task, **target.options)
        raw = task.head(task.load(target.source, split=args.eval_split), args.max_test_examples)
        encoded = task.encode(raw, tokenizer)
        eos, pad = int(tokenizer.eos_token_id), int(tokenizer.pad_token_id)
        references = [strip_reference(x, eos, pad) for x in encoded["labels"]]
        sources = [strip_reference(x, eos, pad) for x in encoded["input_ids"]]
        made = TRIVIAL[task.name]({"tokenizer": tokenizer}, references, sources)
        if made is None:
            continue
        name, outputs = made
        scores = score_outputs(task, tokenizer, raw, outputs, references)
        found[target.name] = {"trivial": name, "trivial_score": scores[target.metric],
                              "examples": len(raw)}  # fmt: skip
    return found


def build_report(args: argparse.Namespace, targets: Any, shots: list[int],
                 chosen: dict[str, list[str]]) -> dict[str, Any]:  # fmt: skip
    out = Path(args.output_dir)
    rows = []
    for target in targets:
        for method in METHODS:
            for tag in chosen[method]:
                for k in shots:
                    values, errors = [], {name: [] for name in ERRORS}
                    for seed in range(args.seeds):
                        cell = out / f"seed{seed}" / "adapt" / tag / method / f"{target.name}-k{k}"
                        if (cell / "metrics.json").is_file():
                            metrics = json.loads((cell / "metrics.json").read_text("utf-8"))
                            values.append(metrics[f"{target.name}/{target.metric}"])
                            for name in ERRORS:
                                errors[name].append(metrics[name])
                    if values:
                        rows.append({"target": target.name, "metric": target.metric,
                                     "method": method, "setting": tag, "shots": k,
                                     "seeds": len(values), "score": _t_interval(values),
                                     "iqm": _iqm(values), "values": values,
                                     **{n: _t_interval(v) for n, v in errors.items()}})  # fmt: skip
    return {"passes": args.passes, "adapt": args.adapt, "chosen_from": args.choose_from,
            "anchors": anchors(args, targets, shots, chosen),
            "chosen": chosen, "split": args.eval_split,
            "max_test_examples": args.max_test_examples, "rows": rows}  # fmt: skip


def to_markdown(report: dict[str, Any]) -> str:
    lines = []
    targets = sorted(
        {r["target"] for r in report["rows"]}, key=[r["target"] for r in report["rows"]].index
    )
    for target in targets:
        rows = [r for r in report["rows"] if r["target"] == target]
        shots = sorted({r["shots"] for r in rows})
        lines += [f"**{target}** ({rows[0]['metric']}, {report.get('split', 'test')}; "
                  "mean [95 % t CI] · IQM, seeds; the IQM's bootstrap CI is in report.json)", "",
                  "| init | " + " | ".join(f"k = {k}" for k in shots) + " |",
                  "|---|" + "---|" * len(shots)]  # fmt: skip
        for method, tag in _lines(rows):
            cells = []
            for k in shots:
                hit = [
                    r for r in rows if (r["method"], r["setting"], r["shots"]) == (method, tag, k)
                ]
                if hit:
                    mean, low, high = hit[0]["score"]
                    iqm = hit[0].get("iqm")
                    middle = f" · {iqm['point']:.3f}" if iqm else ""
                    cells.append(f"{mean:.3f} [{low:.3f}, {high:.3f}]{middle} ({hit[0]['seeds']})")
                else:
                    cells.append("–")
            lines.append(f"| {method} ({tag}) | " + " | ".join(cells) + " |")
        anchor = report.get("anchors", {}).get(target)
        if anchor:
            trivial = anchor["trivial_score"]
            lines += ["", f"The trivial policy ({anchor['trivial']}) on the same "
                      f"{anchor['examples']} sentences: {trivial:.3f}."]  # fmt: skip
        top = max(shots)
        lines += ["", f"Exposure bias at k = {top} (per-token error, mean [95 % t CI] over "
                  "seeds): teacher-forced, free-running, and the gap FR − TF.", "",
                  "| init | TF error | FR error | FR − TF |", "|---|---|---|---|"]  # fmt: skip
        for method, tag in _lines(rows):
            hit = [r for r in rows if (r["method"], r["setting"], r["shots"]) == (method, tag, top)]
            if hit and "error_gap" in hit[0]:
                cells = [_with_interval(hit[0][name]) for name in ERRORS]
                lines.append(f"| {method} ({tag}) | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _with_interval(stat: list[float]) -> str:
    mean, low, high = stat
    return f"{mean:.3f} [{low:.3f}, {high:.3f}]"


def _lines(rows: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The (initialisation, adaptation setting) pairs of ``rows``, in METHODS order."""
    pairs = {(r["method"], r.get("setting", "")) for r in rows}  # older reports: no setting
    return sorted(pairs, key=lambda pair: (METHODS.index(pair[0]), pair[1]))


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = sorted(
        {r["target"] for r in report["rows"]}, key=[r["target"] for r in report["rows"]].index
    )
    if not targets:
        return
    fig, axes = plt.subplots(1, len(targets), figsize=(4.2 * len(targets), 3.4), squeeze=False)
    for ax, target in zip(axes[0], targets, strict=True):
        rows = [r for r in report["rows"] if r["target"] == target]
        pairs = _lines(rows)
        for method, tag in pairs:
            mine = sorted((r for r in rows if (r["method"], r.get("setting", "")) == (method, tag)),
                          key=lambda r: r["shots"])  # fmt: skip
            several = sum(m == method for m, _ in pairs) > 1
            ks = [r["shots"] for r in mine]
            label = f"{method} {tag}" if several else method
            ax.plot(ks, [r["score"][0] for r in mine], marker="o", label=label)
            ax.fill_between(ks, [r["score"][1] for r in mine], [r["score"][2] for r in mine],
                            alpha=0.15)  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel("demonstrations k")
        ax.set_title(f"{target} ({rows[0]['metric']})")
        if all(abs(v) < 1e-12 for r in rows for v in r["score"] if v == v):
            # A flat zero line reads as a plotting fault: say what it means.
            ax.text(0.5, 0.55, "every initialisation scores 0\nat every k: nothing learnt",
                    transform=ax.transAxes, ha="center", va="center", fontsize=9,
                    bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.9})  # fmt: skip
    axes[0][0].legend(fontsize=8)
    seeds = max(int(r.get("seeds") or 0) for r in report["rows"])
    fig.suptitle(
        f"Few-shot study: {report.get('split', 'test')} split, first "
        f"{report.get('max_test_examples', '?')} examples per target; "
        + (f"mean and 95 % t interval over {seeds} seeds" if seeds > 1 else "one seed"),
        fontsize="medium",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def export(out: Path, target: Path) -> None:
    """Report, figure and every adaptation's and initialisation's metrics (no weights)."""
    import shutil

    target.mkdir(parents=True, exist_ok=True)
    for name in ("report.json", "report.md", "few_shot.png"):
        if (out / name).is_file():
            shutil.copy2(out / name, target / name)
    for metrics in out.glob("seed*/**/metrics.json"):
        relative = metrics.relative_to(out)
        if "rounds" in relative.parts:
            continue
        (target / relative.parent).mkdir(parents=True, exist_ok=True)
        shutil.copy2(metrics, target / relative)
        config = metrics.parent / "config.seqil.json"
        if config.is_file():
            shutil.copy2(config, target / relative.parent / "config.seqil.json")

    # The strongest floors beside the report (studies/multitask_floors.py; issue 32 §1).
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "studies"))
    from multitask_floors import main as strongest_floors

    strongest_floors([str(target)])


if __name__ == "__main__":
    sys.exit(main())
