"""Learner quality on real data: BC vs DAgger vs scheduled sampling vs AggreVaTe.

Trains every learner for every seed at equal gradient steps (each run is ``seqil train``
in its own process; finished runs are skipped, so the script resumes), evaluates on the test
split, and reports per learner: mean ± std over seeds of the test metrics and of the
teacher-forced / free-running per-token errors, and against BC a paired bootstrap 95 %
confidence interval of the test-metric difference: test examples are resampled with
replacement, the same resample scores the learner and BC of every seed (paired by seed and
example), and the difference of their corpus values is averaged over seeds.

    python benchmarks/quality.py --task descramble \\
        --data ../shared/data/sentence_polarity,../shared/data/opennmt_en \\
        --task-options '{"dev_size": 1000, "test_size": 2000}' --seeds 0,1,2 --jobs 2

``--report-only`` re-reads finished runs without training. ``--init bc --init-args "…"``
first trains one run per seed (``init-bc-seed<s>``) and starts every learner from it — RL
from a maximum-likelihood model, at equal extra steps::

    python benchmarks/quality.py --task summarize --data ../shared/data/scitldr_a \
        --init bc --init-args "--num-train-epochs 12 --learning-rate 0.002" \
        --algos bc,mixed,scst,bc_rl --max-steps 200 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from seqil.runs import has_run_state
from seqil.study.report import floor_gate, t_interval

ALGOS = ("bc", "dagger", "scheduled_sampling", "aggrevate")
# The per-example score bootstrapped for each task, and the corpus metrics shown.
# Descrambling is judged on the token order against the encoded reference (per-example
# ``token_kendall_tau`` in predictions.jsonl): the text τ also charges every <unk> and every
# word cut by truncation, which no ordering can fix.
PRIMARY = {"descramble": "token_kendall_tau", "ner": "span_f1", "summarize": "rougeL"}
SHOWN = {
    "descramble": ("token_kendall_tau", "kendall_tau", "bleu", "exact_match", "oracle_loss"),
    "ner": (
        "span_f1",
        "span_precision",
        "span_recall",
        "token_accuracy",
        "exact_match",
        "oracle_loss",
    ),
    "summarize": ("rouge1", "rouge2", "rougeL", "oracle_loss"),
}
ERRORS = ("tf_error", "fr_error", "error_gap")


def parse_variants(text: str) -> dict[str, tuple[str, list[str]]]:
    """``"dagger_k1=dagger:--round-epochs 1;aggrevate_k1=aggrevate:--round-epochs 1"`` ->
    {row name: (learner, its extra options)}: a learner run with other options, as its own row."""
    out: dict[str, tuple[str, list[str]]] = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, sep, rest = part.partition("=")
        algo, _, options = rest.partition(":")
        if not sep or not name.strip() or not algo.strip():
            raise SystemExit(f"--variants: expected NAME=ALGO:OPTIONS, got {part!r}")
        out[name.strip()] = (algo.strip(), shlex.split(options))
    return out


def run_one(
    args: argparse.Namespace, algo: str, seed: int, extra: Sequence[str], name: str | None = None
) -> Path:
    out = Path(args.out) / (name or f"{algo}-seed{seed}")
    if (out / "metrics.json").exists():
        return out
    label = algo
    if name is None and algo in args.variants:
        algo, options = args.variants[algo]
        extra = [*extra, *options]
    config = Path(args.configs or f"tasks/{args.task}/configs") / f"{algo}.yaml"
    cmd = [
        sys.executable, "-m", "seqil.cli.main", "train", "--algo", algo,
        "--config", str(config), "--task", args.task, "--output-dir", str(out),
        "--seed", str(seed), "--eval-split", "test", "--max-eval-examples", str(args.test_size),
        "--disable-tqdm", "true", *extra,
    ]  # fmt: skip
    if has_run_state(out):  # finished or killed: continue it (--resume needs a run)
        cmd.append("--resume")
    if args.init and name is None:
        # Stage 2: every learner starts from this seed's stage-1 run.
        cmd += ["--model", str(Path(args.out) / f"init-{args.init}-seed{seed}")]
    if args.data:
        cmd += ["--data", args.data]
    if args.task_options:
        cmd += ["--task-options", args.task_options]
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    with (out / "train.log").open("w", encoding="utf-8") as log:
        result = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False)
    if result.returncode != 0:
        raise SystemExit(
            f"{label} seed {seed} failed (exit {result.returncode}); see {out}/train.log"
        )
    print(f"  {label:<19} seed {seed}: {time.time() - started:7.1f} s", flush=True)
    return out


def per_example_scores(task: str, records: list[dict]) -> np.ndarray:
    """The primary metric per test example (span F1 as per-sentence counts for the bootstrap)."""
    from seqil.metrics import get_metric

    if task == "ner":
        from seqeval.metrics.sequence_labeling import get_entities

        counts = []
        for r in records:
            pred = set(get_entities(r["prediction"].split()))
            gold = set(get_entities(r["references"][0].split()))
            counts.append((len(pred & gold), len(pred), len(gold)))
        return np.array(counts, dtype=float)  # [N, 3]: tp, predicted, gold
    if PRIMARY[task] in records[0]:  # a per-example token score saved by the run
        return np.array([r[PRIMARY[task]] for r in records], dtype=float)
    metric = get_metric(PRIMARY[task])
    return np.array([metric.score(r["prediction"], r["references"]) for r in records])


def corpus_value(task: str, scores: np.ndarray) -> float:
    if task == "ner":
        tp, predicted, gold = scores.sum(axis=0)
        return 2 * tp / (predicted + gold) if predicted + gold else 1.0
    return float(scores.mean())


def paired_bootstrap(
    task: str, learner: list[np.ndarray], baseline: list[np.ndarray], samples: int, seed: int
) -> tuple[float, float, float]:
    """Mean difference (learner − BC) of the seed-averaged metric and its 95 % interval."""
    rng = np.random.default_rng(seed)
    n = len(learner[0])
    diffs = []
    point = np.mean(
        [
            corpus_value(task, a) - corpus_value(task, b)
            for a, b in zip(learner, baseline, strict=True)
        ]
    )
    for _ in range(samples):
        index = rng.integers(0, n, n)
        diffs.append(
            np.mean(
                [
                    corpus_value(task, a[index]) - corpus_value(task, b[index])
                    for a, b in zip(learner, baseline, strict=True)
                ]
            )
        )
    low, high = np.percentile(diffs, [2.5, 97.5])
    return float(point), float(low), float(high)


def mean_std(values: Sequence[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.4g}"
    return f"{statistics.mean(values):.4g} ± {statistics.stdev(values):.2g}"


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean over seeds (Agarwal et al. 2021): the mean of the middle 50 %."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(values, dtype=float), 0.25))


def _run_task(run: Path):
    """(task, tokenizer, encoded test split, raw test split, data source) of a finished run."""
    from transformers import AutoTokenizer

    from seqil.tasks import get_task

    config = json.loads((run / "config.seqil.json").read_text(encoding="utf-8"))
    options = config.get("task_options") or {}
    options = json.loads(options) if isinstance(options, str) else dict(options)
    if config["task"] == "descramble":
        options.setdefault("bag_constrained", config.get("bag_constrained", True))
    task = get_task(config["task"], **options)
    data = config.get("data")
    parts = [x for x in str(data).split(",") if x] if data else None
    source = (parts if len(parts) > 1 else parts[0]) if parts else config.get("dataset")
    raw = task.load(source, split="test")
    raw = raw.select(range(min(config.get("max_eval_examples") or len(raw), len(raw))))
    tokenizer = AutoTokenizer.from_pretrained(str(run / "tokenizer"))
    return task, tokenizer, task.encode(raw, tokenizer), raw, source


def run_floors(run: Path) -> dict:
    """The task's floors on a finished run's test rows (``seqil.study.baselines``, the one
    definition every study uses): the strongest non-learnt policy fitted on the run's
    training split (a lookup tagger, a position sort, lead-k with k chosen on dev) and the
    weak trivial one (all-O, the copied source, a random extract)."""
    from seqil.study.baselines import measure_floors

    saved = json.loads((run / "config.seqil.json").read_text(encoding="utf-8"))
    return measure_floors(run, split="test", max_examples=saved.get("max_eval_examples"))


def degeneration_stats(run: Path) -> dict[str, float | None]:
    """Repeat rate and length ratio of a run's test predictions (``seqil evaluate``'s
    degeneration block: the predictions re-encoded with the run's tokenizer, against the
    first reference's encoding) — ROUGE-optimising RL is known to game both."""
    from seqil.evaluation.exposure import degeneration
    from seqil.mdp.batching import strip_reference

    _, tokenizer, encoded, _, _ = _run_task(run)
    path = run / "predictions.jsonl"
    records = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
    outputs = [tokenizer(r["prediction"], add_special_tokens=False).input_ids for r in records]
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    refs = [strip_reference(x, eos, pad) for x in encoded["labels"]][: len(outputs)]
    return degeneration(outputs, refs)


def report(args: argparse.Namespace, seeds: list[int], algos: list[str]) -> str:
    task = args.task
    metrics = {
        (a, s): json.loads((Path(args.out) / f"{a}-seed{s}" / "metrics.json").read_text())
        for a in algos
        for s in seeds
    }
    scores = {}
    for a in algos:
        for s in seeds:
            path = Path(args.out) / f"{a}-seed{s}" / "predictions.jsonl"
            records = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
            scores[a, s] = per_example_scores(task, records)
    primary = PRIMARY[task]
    n = len(next(iter(scores.values())))
    out = [
        f"{task}: {len(seeds)} seeds ({', '.join(map(str, seeds))}), {n} test examples, "
        f"{args.bootstrap} bootstrap resamples.",
        "",
    ]
    learnt = True
    if "bc" in algos:
        # First: has BC learnt the task, and is its exposure gap real?
        bc_scores = [corpus_value(task, scores["bc", s]) for s in seeds]
        out += ["Has behaviour cloning learnt the task? (test, " + primary + ")", "",
                "| policy | " + primary + " |", "|---|---|",
                f"| BC (mean ± std over seeds) | {mean_std(bc_scores)} |"]  # fmt: skip
        floors = run_floors(Path(args.out) / f"bc-seed{seeds[0]}")
        for which in ("strongest", "trivial"):
            if floors[which] is not None:
                name, value = floors[which]["name"], floors[which]["metrics"][primary]
                out.append(f"| {which} floor: {name} | {value:.4g} |")
        if floors["strongest"] is not None:
            gate = floor_gate(bc_scores, floors["strongest"]["metrics"][primary])
            interval = (f"[{gate['low']:+.4f}, {gate['high']:+.4f}]" if gate["low"] is not None
                        else "(one seed: no interval)")  # fmt: skip
            out += ["", f"BC − the strongest floor, paired over seeds: "
                    f"{gate['difference']:+.4f} {interval}."]  # fmt: skip
            learnt = gate["beyond_noise"]
            if not learnt:
                out += ["", f"**BC has not learnt {task}: no learner comparison.** The rows "
                        "below are measurements, not a ranking (no Δ is shown)."]  # fmt: skip
        gaps = [metrics["bc", s]["error_gap"] for s in seeds]
        if len(gaps) < 2:
            out += ["", f"BC's exposure gap (FR − TF error): {gaps[0]:.4g} (one seed: no "
                    "interval, so no claim that it exceeds noise).", ""]  # fmt: skip
        else:
            low, high = t_interval(gaps)
            verdict = "beyond noise" if low > 0 else "NOT beyond noise"
            out += ["", f"BC's exposure gap (FR − TF error): {mean_std(gaps)}, 95 % t interval "
                    f"over seeds [{low:+.4f}, {high:+.4f}] — {verdict}.", ""]  # fmt: skip
    shown = SHOWN[task]
    degenerate: dict[tuple[str, int], dict] = {}
    extra_heads = ""
    if task == "summarize":
        runs = Path(args.out)
        degenerate = {
            (a, s): degeneration_stats(runs / f"{a}-seed{s}") for a in algos for s in seeds
        }
        refs_rate = next(iter(degenerate.values()))["reference_repeat_rate"]
        extra_heads = f" | repeat rate (references {refs_rate:.3g}) | length ratio"
    lines = [
        f"| learner | {' | '.join(shown)}{extra_heads} | IQM {primary} | TF error | FR error"
        f" | gap (FR − TF) | steps | Δ{primary} vs BC [95 % CI] | Δ over seeds [95 % t] |",
        "|---" * (len(shown) + 8 + 2 * bool(degenerate)) + "|",
    ]
    for a in algos:
        cells = [mean_std([metrics[a, s][k] for s in seeds]) for k in shown]
        if degenerate:
            cells += [
                mean_std([degenerate[a, s][k] for s in seeds])
                for k in ("repeat_rate", "length_ratio")
            ]
        cells.append(f"{iqm([corpus_value(task, scores[a, s]) for s in seeds]):.4g}")
        cells += [mean_std([metrics[a, s][k] for s in seeds]) for k in ERRORS]
        cells.append(f"{statistics.mean(metrics[a, s]['train_steps'] for s in seeds):.0f}")
        reference = args.against.get(a, "bc")
        if a == reference or reference not in algos or a == "bc" or not learnt:
            cells.append("—")
        else:
            point, low, high = paired_bootstrap(
                task,
                [scores[a, s] for s in seeds],
                [scores[reference, s] for s in seeds],
                args.bootstrap,
                seed=0,
            )
            against = "" if reference == "bc" else f" (vs {reference})"
            cells.append(f"{point:+.4f} [{low:+.4f}, {high:+.4f}]{against}")
        if a == reference or reference not in algos or a == "bc" or len(seeds) < 2 or not learnt:
            cells.append("—")
        else:
            # The bootstrap above resamples test examples at fixed seeds; this interval is
            # over the seeds themselves (the same seed's learner − reference, t interval).
            per_seed = [
                corpus_value(task, scores[a, s]) - corpus_value(task, scores[reference, s])
                for s in seeds
            ]
            low, high = t_interval(per_seed)
            cells.append(f"{np.mean(per_seed):+.4f} [{low:+.4f}, {high:+.4f}]")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    return "\n".join(out + lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, choices=sorted(PRIMARY))
    parser.add_argument("--data", default=None, help="data path(s), comma-separated")
    parser.add_argument("--task-options", default=None, help="JSON task options")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--out", default=None, help="runs folder (default runs/quality-<task>)")
    parser.add_argument("--configs", default=None, help="folder of <algo>.yaml configs")
    parser.add_argument("--test-size", type=int, default=2000, help="test examples evaluated")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    parser.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument(
        "--init",
        default=None,
        help="train this learner first (run init-<algo>-seed<s>) and start every --algos "
        "run from it (RL from an MLE model); the unknown options go to the second stage",
    )
    parser.add_argument("--init-args", default="", help="options of the first stage, one string")
    parser.add_argument(
        "--variants",
        default="",
        help="extra rows NAME=ALGO:OPTIONS separated by ';' (e.g. "
        "'dagger_k1=dagger:--round-epochs 1'); name them in --algos",
    )
    parser.add_argument(
        "--against",
        default="",
        help="rows whose Δ is taken against another row than bc, ROW=REFERENCE,… (e.g. "
        "'dagger_k1=bc_e3': a learner with another step budget against BC at that budget)",
    )
    args, extra = parser.parse_known_args(argv)
    args.out = args.out or f"runs/quality-{args.task}"
    args.variants = parse_variants(args.variants)
    args.against = dict(
        pair.split("=", 1) for pair in filter(None, (x.strip() for x in args.against.split(",")))
    )
    seeds = [int(s) for s in args.seeds.split(",")]
    algos = [a.strip() for a in args.algos.split(",")]
    if not args.report_only:
        jobs = [(a, s) for s in seeds for a in algos]
        print(f"training {len(jobs)} runs into {args.out} ({args.jobs} at a time)", flush=True)
        if args.init:
            init_extra = shlex.split(args.init_args)
            with ThreadPoolExecutor(max_workers=args.jobs) as pool:
                list(
                    pool.map(
                        lambda s: run_one(
                            args, args.init, s, init_extra, name=f"init-{args.init}-seed{s}"
                        ),
                        seeds,
                    )
                )
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            list(pool.map(lambda job: run_one(args, job[0], job[1], extra), jobs))
    text = report(args, seeds, algos)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "report.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
