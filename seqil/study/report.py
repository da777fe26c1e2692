"""A study's report: per-task and aggregate statistics with intervals, as the talk reports.

From the finished cells' test scores and the normalisation anchors (``baselines.py``), for
each share of the demonstrations (docs/design.md §11.1):

- per task: raw and normalised scores of every learner, the mean, median, interquartile
  mean (IQM) and optimality gap over seeds with stratified-bootstrap 95 % intervals;
- whether behaviour cloning has learnt each task (every BC seed above the random and the
  trivial policy, mean normalised score at least ``learnt_margin``, and, where measured,
  above the task's strongest floor beyond noise, paired over seeds) and BC's exposure gap
  FR − TF with a t interval over seeds — the study rule of §11: a task where BC is not
  above its strongest floor ranks nothing (``rank_unlearnt`` overrides that for a smoke
  study);
- aggregated over tasks on normalised scores: mean, median, IQM and optimality gap with
  stratified-bootstrap intervals (rliable: Agarwal et al. 2021, "Deep RL at the Edge of the
  Statistical Precipice"), performance profiles (the share of runs above each normalised
  score τ), and the probability of improvement P(X > Y) of every ``bc_X`` over ``X`` and of
  every learner over ``bc``.

The statistics are rliable's (``rliable.metrics``, ``rliable.library``), not re-derived;
rliable's bootstrap draws from numpy's global generator, so each call runs under a seed
derived from ``bootstrap_seed`` and what is estimated, and a report is reproducible.
``report.json`` has stable keys (``format: seqil.study_report``, ``version``), ``report.md``
the tables, and the PNG figures are drawn with matplotlib's Agg backend.
"""

from __future__ import annotations

import contextlib
import math
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from seqil.errors import SeqilError
from seqil.study.baselines import anchor_key, normalise
from seqil.study.config import StudyConfig

REPORT_FORMAT = "seqil.study_report"
REPORT_VERSION = 1
STATISTICS = ("mean", "median", "iqm", "optimality_gap")
# Below these counts a statistic is not what its name says: an IQM of < 4 runs trims
# nothing (it is their mean), and a bootstrap over < 5 seeds is too narrow to stand alone.
IQM_MIN_RUNS = 4
FEW_SEEDS = 5
LABELS = {"mean": "Mean", "median": "Median", "iqm": "IQM", "optimality_gap": "Optimality gap"}


# ---------------------------------------------------------------------- rliable, seeded
@contextlib.contextmanager
def _numpy_seed(seed: int) -> Iterator[None]:
    """rliable's resampling uses numpy's global generator: seed it, then put it back."""
    state = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(state)


def _seed_for(base: int, *parts: Any) -> int:
    return (base * 1_000_003 + zlib.crc32("|".join(map(str, parts)).encode())) % 2**32


def _aggregate_functions(per_task: bool) -> list[Callable[[np.ndarray], float]]:
    """rliable's estimators, in STATISTICS order. Over one task (``per_task``) the median is
    the median over seeds (rliable's is the median over tasks of the per-task means)."""
    from rliable import metrics

    median = (lambda x: float(np.median(x))) if per_task else metrics.aggregate_median
    return [metrics.aggregate_mean, median, metrics.aggregate_iqm, metrics.aggregate_optimality_gap]


def interval_estimates(
    scores: np.ndarray, *, reps: int, seed: int, per_task: bool = False
) -> dict[str, dict[str, float]]:
    """{statistic: {point, low, high}} of a [runs, tasks] array of normalised scores, with
    stratified-bootstrap 95 % intervals (``rly.get_interval_estimates``)."""
    from rliable import library as rly

    functions = _aggregate_functions(per_task)

    def estimate(x: np.ndarray) -> np.ndarray:
        return np.array([f(x) for f in functions])

    with _numpy_seed(seed):
        points, intervals = rly.get_interval_estimates(
            {"x": np.asarray(scores, dtype=float)}, estimate, reps=reps
        )
    return {
        name: {
            "point": float(points["x"][i]),
            "low": float(intervals["x"][0, i]),
            "high": float(intervals["x"][1, i]),
        }  # fmt: skip
        for i, name in enumerate(STATISTICS)
    }


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, *, reps: int, seed: int
) -> dict[str, float]:
    """P(X > Y) averaged over tasks (Mann–Whitney per task) with a stratified independent
    bootstrap 95 % interval; x, y: [runs, tasks] on the same tasks."""
    from rliable import library as rly

    def estimate(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([mann_whitney_improvement(a, b)])

    with _numpy_seed(seed):
        points, intervals = rly.get_interval_estimates(
            {"pair": [np.asarray(x, dtype=float), np.asarray(y, dtype=float)]},
            estimate,
            reps=reps,
        )
    return {"point": float(points["pair"][0]), "low": float(intervals["pair"][0, 0]),
            "high": float(intervals["pair"][1, 0])}  # fmt: skip


def mann_whitney_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """``rliable.metrics.probability_of_improvement`` (Agarwal et al. 2021, eq. in §4.3: the
    mean over tasks of U / (m n), U the Mann–Whitney statistic of X over Y), counted over
    all pairs at once: scipy's per-task test made the bootstrap most of a study report's
    time. x: [m, tasks], y: [n, tasks]."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    above = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(above + 0.5 * ties))


def performance_profiles(
    score_dict: dict[str, np.ndarray], *, reps: int, seed: int, points: int = 81
) -> dict[str, Any]:
    """Score distributions (the share of runs with normalised score > τ) with intervals
    (``rly.create_performance_profile``), over τ from min(0, lowest) to max(1, highest)."""
    from rliable import library as rly

    values = np.concatenate([v.ravel() for v in score_dict.values()])
    tau = np.linspace(min(0.0, float(values.min())), max(1.0, float(values.max())), points)
    with _numpy_seed(seed):
        profiles, cis = rly.create_performance_profile(score_dict, tau, reps=reps)
    return {
        "tau": [float(t) for t in tau],
        "learners": {
            name: {
                "profile": [float(v) for v in profiles[name]],
                "low": [float(v) for v in cis[name][0]],
                "high": [float(v) for v in cis[name][1]],
            }  # fmt: skip
            for name in score_dict
        },
    }


# ---------------------------------------------------------------------- the report dict
def build_report(
    config: StudyConfig, cells: Sequence[Any], anchors: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """The report as a dict with stable keys (what ``report.json`` holds)."""
    from dataclasses import asdict

    from seqil.study.runner import tokenizer_digest

    statuses = {c.name: c.status() for c in cells}
    failures = []
    for cell in cells:
        if statuses[cell.name] == "failed":
            info = cell.read_failure()
            failures.append({"cell": cell.name, "stage": info.get("stage"),
                             "returncode": info.get("returncode"), "log": info.get("log"),
                             "tail": info.get("tail", "")})  # fmt: skip
    conditions = []
    for fraction in config.train_fractions:
        conditions.append(_condition(config, cells, anchors, fraction, tokenizer_digest))
    study = asdict(config)
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "study": study,
        "cells": {
            "total": len(cells),
            "finished": sum(s in ("done", "stale") for s in statuses.values()),
            "failed": sum(s == "failed" for s in statuses.values()),
            "not_run": sum(s not in ("done", "stale", "failed") for s in statuses.values()),
            "stale": sorted(name for name, s in statuses.items() if s == "stale"),
        },
        "failures": failures,
        "conditions": conditions,
    }


def _condition(
    config: StudyConfig,
    cells: Sequence[Any],
    anchors: dict[str, dict[str, Any]],
    fraction: float,
    digest: Callable[[Any], str | None],
) -> dict[str, Any]:
    reps, seed0 = config.bootstrap_reps, config.bootstrap_seed
    # normalised[learner][task] = {seed: value}
    normalised: dict[str, dict[str, dict[int, float]]] = {lr.name: {} for lr in config.learners}
    tasks_out = []
    for task in config.tasks:
        key = anchor_key(task.name, fraction, config.shares_in_paths)
        mine = [c for c in cells if c.task.name == task.name and c.fraction == fraction]
        finished = [c for c in mine if c.finished]
        anchor = anchors.get(key)
        entry: dict[str, Any] = {"name": task.name, "task": task.task, "metric": task.metric,
                                 "anchors": None, "bc_check": None, "learners": [],
                                 "tokenizer_mismatch": []}  # fmt: skip
        tasks_out.append(entry)
        if not finished or anchor is None:
            continue
        random_score = _metric(anchor["random"], task.metric, key, "random policy")
        oracle_score = _metric(anchor["oracle"], task.metric, key, "oracle")
        trivial = anchor.get("trivial")
        trivial_score = None
        if trivial and task.metric in trivial["metrics"]:
            trivial_score = float(trivial["metrics"][task.metric])
        strongest = anchor.get("strongest")
        strongest_score = None
        if strongest and task.metric in strongest["metrics"]:
            strongest_score = float(strongest["metrics"][task.metric])
        reference = anchor.get("reference")
        reference_score = None
        if reference and task.metric in reference["metrics"]:
            reference_score = float(reference["metrics"][task.metric])
        entry["anchors"] = {
            "random": random_score, "oracle": oracle_score,
            "trivial": None if trivial_score is None else
            {"name": trivial["name"], "score": trivial_score,
             "normalised": normalise(trivial_score, random_score, oracle_score)},
            "reference": None if reference_score is None else
            {"name": reference["name"], "score": reference_score,
             "normalised": normalise(reference_score, random_score, oracle_score)},
            "strongest": None if strongest_score is None else
            {"name": strongest["name"], "score": strongest_score,
             "normalised": normalise(strongest_score, random_score, oracle_score)},
            "examples": anchor.get("examples"), "run": anchor.get("run"),
        }  # fmt: skip
        anchor_digest = anchor.get("signature", {}).get("tokenizer_digest")
        for learner in config.learners:
            rows = [c for c in finished if c.learner.name == learner.name]
            rows.sort(key=lambda c: c.seed)
            if not rows:
                entry["learners"].append({"name": learner.name, "seeds": [], "raw": [],
                                          "normalised": [], "stats": None})  # fmt: skip
                continue
            scores = [c.read_score() for c in rows]
            raw = [float(s["test_metrics"][task.metric]) for s in scores]
            norm = [normalise(v, random_score, oracle_score) for v in raw]
            normalised[learner.name][task.name] = dict(
                zip([c.seed for c in rows], norm, strict=True)
            )
            entry["tokenizer_mismatch"] += [
                c.name for c, s in zip(rows, scores, strict=True)
                if anchor_digest and s.get("tokenizer_digest") not in (None, anchor_digest)
            ]  # fmt: skip
            errors = [s.get("errors") or {} for s in scores]
            entry["learners"].append(
                {
                    "name": learner.name,
                    "seeds": [c.seed for c in rows],
                    "raw": raw,
                    "normalised": norm,
                    "raw_mean": float(np.mean(raw)),
                    "raw_std": float(np.std(raw, ddof=1)) if len(raw) > 1 else 0.0,
                    "train_steps": _mean([s.get("train_steps") for s in scores]),
                    "total_steps": _mean(
                        [s.get("total_steps", s.get("train_steps")) for s in scores]
                    ),
                    "tf_error": _mean([e.get("tf_error") for e in errors]),
                    "fr_error": _mean([e.get("fr_error") for e in errors]),
                    "error_gap": _mean([e.get("error_gap") for e in errors]),
                    "error_gaps": [e.get("error_gap") for e in errors],
                    "stats": interval_estimates(
                        np.array(norm)[:, None],
                        reps=reps,
                        per_task=True,
                        seed=_seed_for(seed0, fraction, task.name, learner.name),
                    ),  # fmt: skip
                    # A percentile bootstrap over < 5 seeds undercovers (about 76 % at 3
                    # seeds): the t interval over seeds is printed beside it.
                    "t_interval": t_interval(norm) if len(norm) < FEW_SEEDS else None,
                }
            )
        bc = next((row for row in entry["learners"] if row["name"] == "bc" and row["seeds"]), None)
        if bc is not None:
            entry["bc_check"] = _bc_check(bc, entry["anchors"], config.learnt_margin)

    # Aggregate over the tasks: every learner on the same tasks, each with the seeds it
    # finished on all of them (rliable wants [runs, tasks] per learner).
    # A task where BC is not above its strongest floor ranks nothing (it is listed, with
    # the verdict, but left out of the aggregates).
    task_names = [
        t["name"] for t in tasks_out
        if t["anchors"] is not None and (config.rank_unlearnt or not below_floor(t["bc_check"]))
    ]  # fmt: skip
    matrices: dict[str, np.ndarray] = {}
    seeds_used: dict[str, list[int]] = {}
    excluded: dict[str, str] = {}
    for learner in config.learners:
        per_task = normalised[learner.name]
        missing = [t for t in task_names if t not in per_task]
        if not task_names or missing:
            excluded[learner.name] = (
                f"no finished cell on {', '.join(missing)}" if missing else "no task has anchors"
            )
            continue
        common = sorted(set.intersection(*(set(per_task[t]) for t in task_names)))
        if not common:
            excluded[learner.name] = "no seed finished on every task"
            continue
        seeds_used[learner.name] = common
        matrices[learner.name] = np.array([[per_task[t][s] for t in task_names] for s in common])
    aggregate = {
        "tasks": task_names,
        "excluded": excluded,
        "learners": [
            {
                "name": name,
                "seeds": seeds_used[name],
                "stats": interval_estimates(
                    matrix, reps=reps, seed=_seed_for(seed0, fraction, "aggregate", name)
                ),
                # Per seed, the mean over tasks; its t interval over seeds (< 5 seeds).
                "t_interval": (
                    t_interval(matrix.mean(axis=1)) if len(matrix) < FEW_SEEDS else None
                ),
            }
            for name, matrix in matrices.items()
        ],  # fmt: skip
    }
    improvement = []
    for x, y, kind in _pairs([lr.name for lr in config.learners]):
        if x not in matrices or y not in matrices:
            continue
        improvement.append(
            {"x": x, "y": y, "kind": kind, "tasks": task_names,
             "seeds_x": seeds_used[x], "seeds_y": seeds_used[y],
             **probability_of_improvement(matrices[x], matrices[y], reps=config.improvement_reps,
                                          seed=_seed_for(seed0, fraction, "poi", x, y))}
        )  # fmt: skip
    profiles = None
    if matrices:
        profiles = performance_profiles(
            matrices, reps=config.profile_reps, seed=_seed_for(seed0, fraction, "profiles")
        )
    return {
        "train_fraction": fraction,
        "label": _share_text(fraction),
        "tasks": tasks_out,
        "aggregate": aggregate,
        "improvement": improvement,
        "profiles": profiles,
    }


#: The row name of the equal-steps BC control (see ``_pairs``).
BC_CONTINUED = "bc_continued"


def _pairs(names: Sequence[str]) -> list[tuple[str, str, str]]:
    """(X, Y, kind): every ``bc_X`` over its ``X``; every other ``bc_X`` over ``bc_cr``, the
    control (on a fixed-length task cr's reward is constant, so bc_cr is BC at half the BC
    steps: a bc_X at or below it says X's RL half adds nothing or hurts); then every
    learner over ``bc``; and where the study has a ``bc_continued`` row (BC trained on from
    the BC init for the other rows' extra steps: studies/talk.yaml), every learner over it,
    the equal-steps comparison with BC."""
    present = set(names)
    from seqil.algorithms import ALGORITHMS

    # bc_X: a BC-regularised form of a learner X (bc_rl, a sequence-level learner, is not).
    bc_x = [n for n in names if n.startswith("bc_") and (n[3:] in present or n[3:] in ALGORITHMS)]
    pairs = [(n, n[3:], "bc_X over X") for n in bc_x if n[3:] in present]
    if "bc_cr" in present:
        pairs += [(n, "bc_cr", "bc_X over bc_cr") for n in bc_x if n != "bc_cr"]
    if "bc" in present:
        pairs += [(n, "bc", "X over bc") for n in names if n != "bc"]
    if BC_CONTINUED in present:
        pairs += [(n, BC_CONTINUED, f"X over {BC_CONTINUED}") for n in names
                  if n not in ("bc", BC_CONTINUED)]  # fmt: skip
    return pairs


def _bc_check(bc: dict[str, Any], anchors: dict[str, Any], margin: float) -> dict[str, Any]:
    """Has BC learnt the task? Every seed above the random policy (0) and the trivial policy,
    and a mean normalised score of at least ``margin``; plus its exposure gap over seeds."""
    floor = 0.0
    trivial = anchors.get("trivial")
    if trivial is not None:
        floor = max(floor, trivial["normalised"])
    norm = bc["normalised"]
    learnt = bool(min(norm) > floor and float(np.mean(norm)) >= margin)
    strongest = None
    if anchors.get("strongest") is not None:
        best = anchors["strongest"]
        strongest = {"name": best["name"], **floor_gate(bc["raw"], best["score"])}
        learnt = learnt and strongest["beyond_noise"]
    return {
        "learnt": learnt,
        "strongest": strongest,
        "floor_normalised": floor,
        "floor_policy": trivial["name"] if trivial is not None and floor > 0 else "random policy",
        "mean_normalised": float(np.mean(norm)),
        "min_normalised": float(min(norm)),
        "margin": margin,
        "gap": _gap_interval(bc),
    }


def floor_gate(scores: Sequence[float], floor: float | Sequence[float]) -> dict[str, Any]:
    """BC's per-seed ``scores`` against a floor: one deterministic ``floor`` score (fitted
    on the training split, no seed), or one per seed, paired with ``scores`` (a floor fitted
    on each seed's own demonstrations). The mean difference, its 95 % t interval over seeds
    (None with one seed) and whether it is beyond noise (the interval above 0; one seed:
    the difference above 0). The gate of every learner comparison (issue 32 §1)."""
    floors = [float(floor)] * len(scores) if np.isscalar(floor) else [float(f) for f in floor]
    if len(floors) != len(scores):
        raise ValueError(f"{len(scores)} scores paired with {len(floors)} per-seed floors")
    diffs = [float(v) - f for v, f in zip(scores, floors, strict=True)]
    interval = t_interval(diffs)
    beyond = bool(interval[0] > 0) if interval is not None else bool(min(diffs) > 0)
    return {"score": float(np.mean(floors)), "difference": float(np.mean(diffs)),
            "low": interval[0] if interval else None,
            "high": interval[1] if interval else None, "beyond_noise": beyond}  # fmt: skip


def below_floor(check: dict[str, Any] | None) -> bool:
    """BC measured against its task's strongest floor and not learnt: the task ranks
    nothing (unless the study sets ``rank_unlearnt``)."""
    return check is not None and check.get("strongest") is not None and not check["learnt"]


def _gap_interval(bc: dict[str, Any]) -> dict[str, Any] | None:
    """BC's FR − TF error gap on the test split: mean, and a two-sided 95 % t interval over
    seeds (None with one seed: no claim that it exceeds noise)."""
    gaps = [float(g) for g in bc.get("error_gaps", []) if isinstance(g, (int, float))]
    if not gaps:
        return None
    out: dict[str, Any] = {"mean": float(np.mean(gaps)), "low": None, "high": None,
                           "beyond_noise": None}  # fmt: skip
    interval = t_interval(gaps)
    if interval is not None:
        out.update(low=interval[0], high=interval[1], beyond_noise=bool(interval[0] > 0))
    return out


def t_interval(values: Sequence[float]) -> tuple[float, float] | None:
    """The two-sided 95 % Student-t interval of the mean of ``values`` (runs over seeds):
    mean ± t_{0.975, n−1} · s / √n; None for fewer than 2 values."""
    values = [float(v) for v in values]
    if len(values) < 2:
        return None
    from scipy import stats

    mean = float(np.mean(values))
    half = float(stats.t.ppf(0.975, len(values) - 1) * np.std(values, ddof=1))
    half /= math.sqrt(len(values))
    return mean - half, mean + half


def _mean(values: Sequence[Any]) -> float | None:
    kept = [float(v) for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return float(np.mean(kept)) if kept else None


def _metric(metrics: dict[str, Any], metric: str, key: str, what: str) -> float:
    if metric not in metrics:
        raise SeqilError(
            f"{key}: the {what}'s metrics lack {metric!r} (have: {', '.join(sorted(metrics))})"
        )
    return float(metrics[metric])


def _share_text(fraction: float) -> str:
    if fraction == 1.0:
        return "all training demonstrations"
    return f"{fraction * 100:g} % of the training demonstrations"


# ---------------------------------------------------------------------- Markdown
def _ci(stat: dict[str, float] | None) -> str:
    if not stat:
        return "—"
    return f"{stat['point']:.3f} [{stat['low']:.3f}, {stat['high']:.3f}]"


def _t_text(interval: Sequence[float] | None) -> str:
    """`` · t [lo, hi]``: the t interval over seeds, shown beside a few-seed bootstrap."""
    return "" if interval is None else f" · t [{interval[0]:.3f}, {interval[1]:.3f}]"


def _iqm_text(stats: dict[str, Any], runs: int) -> str:
    """The IQM cell, or what it is when it cannot be one: over < 4 runs a task's IQM trims
    nothing and is the mean of the runs."""
    if runs < IQM_MIN_RUNS:
        return f"= mean ({runs} runs < {IQM_MIN_RUNS}: nothing to trim)"
    return _ci(stats["iqm"])


def _num(value: Any, digits: int = 4) -> str:
    return "—" if value is None else f"{value:.{digits}g}"


def to_markdown(report: dict[str, Any], figures: dict[str, dict[str, str]] | None = None) -> str:
    """The report's tables (and links to its figures) as Markdown."""
    study, cells = report["study"], report["cells"]
    figures = figures or {}
    lines = [
        f"# Study `{study['name']}`" + (f" ({study['path']})" if study.get("path") else ""),
        "",
        f"{cells['total']} cells ({len(study['tasks'])} tasks × {len(study['learners'])} "
        f"learners × {len(study['seeds'])} seeds × {len(study['train_fractions'])} "
        f"share(s) of the demonstrations): {cells['finished']} finished, {cells['failed']} "
        f"failed, {cells['not_run']} not run. Scores are on the `{study['test_split']}` split"
        + (f" (first {study['max_test_examples']} examples)" if study["max_test_examples"] else "")
        + ", normalised per task: 0 = a uniformly random allowed-action policy, 1 = the oracle "
        "(the expert's output, the encoded reference, so tokenisation loss counts against it). "
        f"Intervals: 95 %, stratified bootstrap over seeds ({study['bootstrap_reps']} "
        f"resamples; {study['improvement_reps']} for the probabilities of improvement, "
        f"{study['profile_reps']} for the profiles; rliable). Median per task = median over "
        "seeds; aggregate median = median over tasks of the per-task means; optimality gap = "
        "1 − mean(min(score, 1)).",
        "",
    ]
    if cells["stale"]:
        lines += [
            f"**{len(cells['stale'])} finished cells ran under other settings than the "
            "config now gives** (delete them to rerun): " + ", ".join(cells["stale"]),
            "",
        ]
    for condition in report["conditions"]:
        lines += _condition_markdown(
            condition, study, figures.get(str(condition["train_fraction"]), {})
        )
    if report["failures"]:
        lines += [
            "## Failed cells",
            "",
            "| cell | stage | exit status | log |",
            "|---|---|---|---|",
        ]
        for failure in report["failures"]:
            lines.append(f"| {failure['cell']} | {failure['stage']} | {failure['returncode']} | "
                         f"{failure['log']} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines) + "\n"


def _condition_markdown(
    condition: dict[str, Any], study: dict[str, Any], figures: dict[str, str]
) -> list[str]:
    lines = [f"## {condition['label'][0].upper()}{condition['label'][1:]}", ""]
    tasks = [t for t in condition["tasks"] if t["anchors"] is not None]
    if not tasks:
        return [*lines, "No finished cell yet.", ""]
    strong = any(t["anchors"].get("strongest") for t in tasks)
    if strong:  # the strongest floor first: BC's gate; the weak trivial one beside it
        lines += ["### Anchors", "", "| task | metric | strongest floor (BC's gate) | trivial "
                  "policy | reference policy (not a gate) | random policy | oracle | examples |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    else:
        lines += ["### Anchors", "", "| task | metric | random policy | trivial policy (BC's "
                  "floor) | reference policy (not a gate) | oracle | examples |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip

    def shown(policy: dict[str, Any] | None) -> str:
        if policy is None:
            return "—"
        return (f"{policy['score']:.4g} ({policy['name']}; normalised "
                f"{policy['normalised']:.3f})")  # fmt: skip

    for task in tasks:
        a = task["anchors"]
        if strong:
            lines.append(f"| {task['name']} | {task['metric']} | {shown(a.get('strongest'))} | "
                         f"{shown(a['trivial'])} | {shown(a.get('reference'))} | "
                         f"{a['random']:.4g} | {a['oracle']:.4g} | {a['examples']} |")  # fmt: skip
            continue
        lines.append(f"| {task['name']} | {task['metric']} | {a['random']:.4g} | "
                     f"{shown(a['trivial'])} | {shown(a.get('reference'))} | "
                     f"{a['oracle']:.4g} | {a['examples']} |")  # fmt: skip
    lines.append("")

    lines += ["### Has behaviour cloning learnt each task?", "",
              "The study rule (docs/design.md §11): a comparison of learners says something only "
              "where BC has learnt the task — here, every BC seed above the random and the "
              "trivial policy and a mean normalised score of at least the margin — and BC's "
              "free-running error exceeds its teacher-forced one beyond noise.", "",
              "| task | BC raw (mean ± std) | BC normalised (mean, min) | floor | learnt? | "
              "BC gap FR − TF [95 % t over seeds] |", "|---|---|---|---|---|---|"]  # fmt: skip
    for task in tasks:
        check = task["bc_check"]
        if check is None:
            lines.append(f"| {task['name']} | no finished BC cell | | | unknown | |")
            continue
        bc = next(row for row in task["learners"] if row["name"] == "bc")
        gap = check["gap"]
        if gap is None:
            gap_text = "—"
        elif gap["low"] is None:
            gap_text = f"{gap['mean']:+.4f} (one seed: no interval)"
        else:
            verdict = "beyond noise" if gap["beyond_noise"] else "NOT beyond noise"
            gap_text = f"{gap['mean']:+.4f} [{gap['low']:+.4f}, {gap['high']:+.4f}] {verdict}"
        verdict = "yes" if check["learnt"] else "**NO**: comparisons on this task say little"
        best = check.get("strongest")
        if best is not None:
            if not check["learnt"]:
                verdict = f"**NO**: BC has not learnt {task['name']}: no learner comparison"
            span = (f" [{best['low']:+.4f}, {best['high']:+.4f}]" if best["low"] is not None
                    else " (one seed)")  # fmt: skip
            verdict += (f"; BC − {best['name']} ({best['score']:.4g}): "
                        f"{best['difference']:+.4f}{span}")  # fmt: skip
        lines.append(
            f"| {task['name']} | {bc['raw_mean']:.4g} ± {bc['raw_std']:.2g} | "
            f"{check['mean_normalised']:.3f}, {check['min_normalised']:.3f} | "
            f"{check['floor_policy']} ({check['floor_normalised']:.3f}); margin "
            f"{check['margin']:g} | {verdict} | {gap_text} |"
        )
    lines.append("")
    if strong:
        lines += ["Where the strongest floor is measured, BC has learnt a task only if its "
                  "paired difference from that floor over seeds (95 % t interval) is above 0; "
                  "a task where it is not ranks nothing and is left out of the aggregates.",
                  ""]  # fmt: skip

    for task in tasks:
        check = task["bc_check"]
        if below_floor(check) and not study.get("rank_unlearnt"):
            lines += [f"### {task['name']} ({task['metric']})", "",
                      f"BC has not learnt {task['name']}: no learner comparison (BC is not "
                      f"above {check['strongest']['name']} beyond noise). The cells' raw scores "
                      "are in report.json.", ""]  # fmt: skip
            continue
        lines += [f"### {task['name']} ({task['metric']})", "",
                  "| learner | seeds | raw mean ± std | normalised mean | median | IQM | "
                  "optimality gap | steps (all / policy) | TF / FR error |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for row in task["learners"]:
            if not row["seeds"]:
                lines.append(f"| {row['name']} | 0 | — | — | — | — | — | — | — |")
                continue
            stats = row["stats"]
            lines.append(
                f"| {row['name']} | {len(row['seeds'])} | {row['raw_mean']:.4g} ± "
                f"{row['raw_std']:.2g} | {_ci(stats['mean'])}{_t_text(row.get('t_interval'))} | "
                f"{_ci(stats['median'])} | {_iqm_text(stats, len(row['seeds']))} | "
                f"{_ci(stats['optimality_gap'])} | "
                f"{_num(row['total_steps'], 5)} / {_num(row['train_steps'], 5)} | "
                f"{_num(row['tf_error'], 3)} / "
                f"{_num(row['fr_error'], 3)} |"
            )
        if task["tokenizer_mismatch"]:
            lines += [
                "",
                "Cells whose tokenizer differs from the anchors' (their normalised "
                "scores are approximate): " + ", ".join(task["tokenizer_mismatch"]),
            ]
        lines.append("")

    aggregate = condition["aggregate"]
    lines += [f"### Aggregate over tasks ({', '.join(aggregate['tasks'])}; normalised)", "",
              "| learner | seeds | mean | median | IQM | optimality gap |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for row in aggregate["learners"]:
        s = row["stats"]
        lines.append(
            f"| {row['name']} | {len(row['seeds'])} | {_ci(s['mean'])}"
            f"{_t_text(row.get('t_interval'))} | {_ci(s['median'])} | "
            f"{_iqm_text(s, len(row['seeds']) * len(aggregate['tasks']))} | "
            f"{_ci(s['optimality_gap'])} |"
        )
    for name, why in aggregate["excluded"].items():
        lines.append(f"| {name} | left out: {why} | | | | |")
    lines.append("")
    if "aggregates" in figures:
        lines += [f"![aggregate statistics]({figures['aggregates']})", ""]
    if condition["improvement"]:
        lines += ["### Probability of improvement", "",
                  "P(X > Y): the probability that a run of X on a task scores above a run of Y, "
                  "averaged over tasks, with a stratified independent-bootstrap 95 % interval.",
                  "", "| X | Y | P(X > Y) [95 % CI] | comparison |",
                  "|---|---|---|---|"]  # fmt: skip
        for pair in condition["improvement"]:
            lines.append(
                f"| {pair['x']} | {pair['y']} | {pair['point']:.3f} "
                f"[{pair['low']:.3f}, {pair['high']:.3f}] | {pair['kind']} |"
            )
        lines.append("")
        if "improvement" in figures:
            lines += [f"![probability of improvement]({figures['improvement']})", ""]
    if "profiles" in figures:
        lines += ["### Performance profiles", "",
                  "The share of runs (over tasks and seeds) with a normalised score above τ.", "",
                  f"![performance profiles]({figures['profiles']})", ""]  # fmt: skip
    return lines


# ---------------------------------------------------------------------- figures
def write_figures(report: dict[str, Any], out_dir: str | Path) -> dict[str, dict[str, str]]:
    """aggregates / profiles / improvement PNGs per share; {share: {figure: file name}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    out_dir = Path(out_dir)
    written: dict[str, dict[str, str]] = {}
    study = report.get("study") or {}
    tasks = ", ".join(t["name"] for t in study.get("tasks", [])) or "its tasks"
    for condition in report["conditions"]:
        title = (
            f"Study {study.get('name', '?')}: {tasks}, {study.get('test_split', 'test')} split "
            f"({condition['label']})"
        )
        suffix = (
            "" if condition["train_fraction"] == 1.0 else f"-train-{condition['train_fraction']:g}"
        )
        mine: dict[str, str] = {}
        rows = condition["aggregate"]["learners"]
        names_all = [r["name"] for r in rows] or list(
            (condition["profiles"] or {}).get("learners", {})
        )
        colors, linestyles = learner_styles(names_all)
        if rows:
            names = [r["name"] for r in rows]
            points = {
                r["name"]: np.array([r["stats"][s]["point"] for s in STATISTICS]) for r in rows
            }
            intervals = {
                r["name"]: np.array([[r["stats"][s]["low"] for s in STATISTICS],
                                     [r["stats"][s]["high"] for s in STATISTICS]])
                for r in rows
            }  # fmt: skip
            row_height = max(0.45, 2.4 / len(names))
            # Three ticks a panel and wider panels: adjacent panels' end labels collided.
            fig, _ = plot_utils.plot_interval_estimates(
                points, intervals, metric_names=[LABELS[s] for s in STATISTICS],
                algorithms=names, xlabel="Normalised score", row_height=row_height,
                xlabel_y_coordinate=-0.5 / (row_height * len(names)), colors=colors,
                max_ticks=3, subfigure_width=4.0,
            )  # fmt: skip
            fig.suptitle(title, y=1.02)
            mine["aggregates"] = _save(fig, out_dir / f"aggregates{suffix}.png", plt)
        profiles = condition["profiles"]
        if profiles:
            fig, ax = plt.subplots(figsize=(7, 4.5))
            tau = np.array(profiles["tau"])
            curves = {n: np.array(p["profile"]) for n, p in profiles["learners"].items()}
            # "τ" would read as Kendall τ, a task metric here: the threshold is s.
            plot_utils.plot_performance_profiles(
                curves, tau,
                performance_profile_cis={
                    n: (np.array(p["low"]), np.array(p["high"]))
                    for n, p in profiles["learners"].items()
                },
                ax=ax, xlabel="Normalised score threshold s",
                ylabel="Fraction of runs with normalised score > s",
                colors={n: colors[n] for n in curves},
                linestyles={n: linestyles[n] for n in curves},
            )  # fmt: skip
            reached = [float(tau[c > 0].max()) for c in curves.values() if (c > 0).any()]
            if reached:  # the axis ends past the best run, not at 1 when every curve is at 0.3
                step = float(tau[1] - tau[0]) if len(tau) > 1 else 0.05
                ax.set_xlim(float(tau.min()), min(float(tau.max()), max(reached) + 3 * step))
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
            ax.set_title(title, fontsize="medium")
            mine["profiles"] = _save(fig, out_dir / f"profiles{suffix}.png", plt)
        pairs = condition["improvement"]
        if pairs:
            fig, ax = plt.subplots(figsize=(5, max(2.0, 0.45 * len(pairs) + 1)))
            plot_utils.plot_probability_of_improvement(
                {f"{p['x']}|{p['y']}": p["point"] for p in pairs},
                {f"{p['x']}|{p['y']}": np.array([p["low"], p["high"]]) for p in pairs},
                pair_separator="|", ax=ax,
            )  # fmt: skip
            ax.set_title(title, fontsize="small")
            mine["improvement"] = _save(fig, out_dir / f"improvement{suffix}.png", plt)
        written[str(condition["train_fraction"])] = mine
    return written


def learner_styles(names: Sequence[str]) -> tuple[dict[str, Any], dict[str, str]]:
    """One colour and line style per learner, distinct up to 20 learners (tab20's colours,
    solid and dashed in turn); the colour-blind palette of 10 recycled its colours."""
    from matplotlib import colormaps

    palette = colormaps["tab20"].colors
    order = [*range(0, 20, 2), *range(1, 20, 2)]  # the strong shades first
    colors = {name: palette[order[i % 20]] for i, name in enumerate(names)}
    styles = {name: ("solid", "dashed", "dotted")[(i // 2) % 3] if i >= 10 else
              ("solid" if i % 2 == 0 else "dashed") for i, name in enumerate(names)}  # fmt: skip
    return colors, styles


def _save(fig: Any, path: Path, plt: Any) -> str:
    """Save through a temporary file and a rename; the name relative to the report."""
    import os

    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path.name


def write_study_report(
    config: StudyConfig, cells: Sequence[Any], *, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Anchors (measured once, cached), report.json, report.md and the figures in the
    study's output folder; returns the report dict."""
    import json
    import os

    from seqil.runs import write_json_atomic
    from seqil.study.baselines import study_anchors

    out = Path(config.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    anchors = study_anchors(config, cells, log=log)
    report = build_report(config, cells, anchors)
    figures = write_figures(report, out)
    report["figures"] = figures
    payload = _finite(json.loads(json.dumps(report, default=_json_default)))
    write_json_atomic(out / "report.json", payload)
    tmp = out / "report.md.tmp"
    tmp.write_text(to_markdown(report, figures), encoding="utf-8")
    os.replace(tmp, out / "report.md")
    return report


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _finite(value: Any) -> Any:
    """NaN and infinities as null: JSON has no spelling for them."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
