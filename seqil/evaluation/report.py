"""The exposure-bias report: JSON with stable keys, Markdown for people, PNG plots.

``report.json`` (``format: seqil.exposure_report``, ``version: 1``) holds:

- ``model``, ``task``, ``split``, ``data``, ``examples``, ``teacher``, ``beams``, ``seconds``;
- ``metrics``: ``{"greedy": {...}, "beam_<k>": {...}}`` — the task metrics and mean
  ``oracle_loss`` of each decode;
- ``errors``: ``tf_error``, ``fr_error``, ``error_gap`` (FR − TF, per-token 0-1 oracle
  disagreement), ``tf_nll`` (mean −log π(y*_t | y*_<t) over reference actions, EOS
  included), and with a teacher ``tf_kl`` / ``fr_kl``;
- ``curves``: ``tf`` and ``fr`` (e(t) per position, null where no example has state t),
  ``tf_counts``, ``fr_counts``;
- ``cumulative_fit``: ``{a, b, r2, lengths}`` of Σ_{t<l} e_FR(t) ≈ a·l + b·l²;
- ``accumulation``: ``{"error": "0-1" | "kl", "lengths": [{length, epsilon, accumulated,
  acc_err, ex_acc_err}, …]}`` (Arora et al. 2022);
- ``recovery``: ``{rate, states}``;
- ``regret``: ``{mean, mean_given_error, examples_with_error}``;
- ``degeneration``: repetition rates, ``length_ratio``, ``out_of_bag_rate`` (descrambling).

See docs/design.md §5.4.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from seqil.evaluation import exposure as ex
from seqil.evaluation.evaluate import ExposureResult

REPORT_FORMAT = "seqil.exposure_report"
REPORT_VERSION = 1
FAMILY_REPORT_FORMAT = "seqil.family_report"
LIFELONG_REPORT_FORMAT = "seqil.lifelong_report"
"""A multitask run's report: one exposure report per task and the summary over them."""
HEADLINE = ("tf_error", "fr_error", "error_gap", "tf_nll")


def build_report(
    result: ExposureResult,
    *,
    meta: dict[str, Any] | None = None,
    lengths: Sequence[int] | None = None,
    min_count: int = 10,
    bag_task: bool = False,
) -> dict[str, Any]:
    """Turn an :class:`ExposureResult` into the report dict described in the module doc.

    Args:
        lengths: the l of AccErr_≤l / ExAccErr_≤l (default 1, 2, 4, … and the longest
            usable length).
        min_count: positions with fewer examples than this are left out of the fit and the
            accumulation figures (their means are too noisy); the curves keep every position.
        bag_task: report ``out_of_bag_rate`` (descrambling).
    """
    tf_curve, tf_counts = ex.position_curve(result.tf_errors, result.tf_valid)
    fr_curve, fr_counts = ex.position_curve(result.fr_errors, result.fr_valid)
    usable = ex.usable_length(tf_counts, fr_counts, min_count=min(min_count, len(result.records)))
    fit = ex.cumulative_fit(fr_curve[:usable]) if usable else None
    tf = ex.per_token_error(result.tf_errors, result.tf_valid)
    fr = ex.per_token_error(result.fr_errors, result.fr_valid)
    errors: dict[str, float | None] = {
        "tf_error": tf,
        "fr_error": fr,
        "error_gap": None if tf is None or fr is None else fr - tf,
        "tf_nll": result.tf_nll_sum / max(result.tf_nll_count, 1),
    }
    kind = "0-1"
    acc_tf, acc_fr = tf_curve, fr_curve
    if result.tf_kl is not None and result.fr_kl is not None:
        kind = "kl"
        errors["tf_kl"] = ex.per_token_error(result.tf_kl, result.tf_valid)
        errors["fr_kl"] = ex.per_token_error(result.fr_kl, result.fr_valid)
        acc_tf = ex.position_curve(result.tf_kl, result.tf_valid)[0]
        acc_fr = ex.position_curve(result.fr_kl, result.fr_valid)[0]
    chosen = list(lengths) if lengths else ex.default_lengths(usable)
    accumulation = ex.accumulated_error(acc_tf[:usable], acc_fr[:usable], chosen)
    rate, states = ex.recovery_rate(result.fr_errors, result.fr_valid)
    erred = result.first_error >= 0
    report: dict[str, Any] = {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        **(meta or {}),
        "examples": len(result.records),
        "metrics": result.metrics,
        "errors": {k: ex.clean(v) for k, v in errors.items()},
        "curves": {
            "tf": [ex.clean(v) for v in tf_curve],
            "fr": [ex.clean(v) for v in fr_curve],
            "tf_counts": [int(c) for c in tf_counts],
            "fr_counts": [int(c) for c in fr_counts],
            "usable_length": usable,
            "min_count": min_count,
        },
        "cumulative_fit": fit.as_dict() if fit else None,
        "accumulation": {
            "error": kind,
            "lengths": [
                {"length": length, **{k: ex.clean(v) for k, v in values.items()}}
                for length, values in accumulation.items()
            ],
        },
        "recovery": {"rate": ex.clean(rate), "states": states},
        "regret": {
            "mean": float(result.regrets.mean()),
            "mean_given_error": float(result.regrets[erred].mean()) if erred.any() else None,
            "examples_with_error": int(erred.sum()),
        },
        "degeneration": ex.degeneration(
            result.outputs, result.references, result.sources if bag_task else None
        ),
    }
    return report


def decode_order(names: Any) -> list[str]:
    """Decode names in reading order: greedy, then beams by width (``beam_1`` is greedy)."""

    def key(name: str) -> tuple[int, int, str]:
        if name == "greedy":
            return (0, 0, name)
        width = name.removeprefix("beam_")
        return (1, int(width), name) if width.isdigit() else (2, 0, name)

    return sorted((n for n in names if n != "beam_1"), key=key)


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def family_summary(reports: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per task: its headline metric (greedy), TF / FR error and gap, examples; and the
    unweighted means over tasks (``mean``: each task counts once, whatever its size)."""
    rows = []
    for name, report in reports.items():
        metric = report.get("headline_metric") or ""
        greedy = report["metrics"].get("greedy", {})
        rows.append({
            "task": name, "metric": metric, "score": greedy.get(metric),
            "tf_error": report["errors"].get("tf_error"),
            "fr_error": report["errors"].get("fr_error"),
            "error_gap": report["errors"].get("error_gap"), "examples": report["examples"],
        })  # fmt: skip

    def mean(key: str) -> float | None:
        values = [row[key] for row in rows if row[key] is not None]
        return float(sum(values) / len(values)) if values else None

    return {
        "tasks": rows,
        "mean": {key: mean(key) for key in ("score", "tf_error", "fr_error", "error_gap")},
    }


def family_markdown(report: dict[str, Any]) -> str:
    """A multitask report for people: one row per task, the means, where each task's own
    report is."""
    lines = [
        f"# Multitask report: {report.get('model', 'policy')}",
        "",
        f"Family `{report.get('family', {}).get('name')}`, split `{report.get('split')}`, "
        f"{len(report['tasks'])} tasks (each with its own report in `<task>/report.md`).",
        "",
        "| task | headline metric | score (greedy) | TF error | FR error | FR − TF | examples |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in report["summary"]["tasks"]:
        lines.append(
            f"| {row['task']} | {row['metric']} | {_fmt(row['score'])} | "
            f"{_fmt(row['tf_error'])} | {_fmt(row['fr_error'])} | {_fmt(row['error_gap'])} | "
            f"{row['examples']} |"
        )
    mean = report["summary"]["mean"]
    lines.append(
        f"| **mean over tasks** | | {_fmt(mean['score'])} | {_fmt(mean['tf_error'])} | "
        f"{_fmt(mean['fr_error'])} | {_fmt(mean['error_gap'])} | |"
    )
    return "\n".join(lines) + "\n"


def lifelong_markdown(report: dict[str, Any]) -> str:
    """A lifelong run's report for people: each task's policy (the decode of the reward it
    ends with: Viterbi on a lattice, the best candidate in the sampled form) on the split,
    in arrival order, and the mean."""
    metric = report["metric"]
    sampled = report.get("form") == "sampled"
    decode = ("the candidate (the frozen policy's greedy output or a sample) of highest reward"
              if sampled else "the mode of its reward's CRF over its own tags")  # fmt: skip
    other = "exact_match" if sampled else "token_accuracy"
    lines = [
        f"# Lifelong report: {report.get('model', 'run')}",
        "",
        f"Method `{report['method']}`, split `{report.get('split')}`, {len(report['order'])} "
        f"tasks in arrival order; each decoded by {decode}.",
        "",
        f"| task | {metric} | {other.replace('_', ' ')} | examples |",
        "|---|---|---|---|",
    ]
    for name in report["order"]:
        row = report["tasks"][name]
        lines.append(f"| {name} | {_fmt(row[metric])} | {_fmt(row.get(other))} | "
                     f"{row['examples']} |")  # fmt: skip
    lines.append(f"| **mean over tasks** | {_fmt(report['mean'][metric])} | | |")
    return "\n".join(lines) + "\n"


def write_family_report(report: dict[str, Any], out_dir: str | os.PathLike[str]) -> Path:
    """``report.md`` and ``report.json`` (last) of a multitask report in ``out_dir``."""
    from seqil.runs import write_json_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    markdown = out / "report.md.tmp"
    markdown.write_text(family_markdown(report), encoding="utf-8")
    os.replace(markdown, out / "report.md")
    write_json_atomic(out / "report.json", report)
    return out


def to_markdown(report: dict[str, Any]) -> str:
    """The report for people: headline figures, metrics per decode, accumulation table."""
    if report.get("format") == FAMILY_REPORT_FORMAT:
        return family_markdown(report)
    if report.get("format") == LIFELONG_REPORT_FORMAT:
        return lifelong_markdown(report)
    lines = [
        f"# Exposure-bias report: {report.get('model', 'policy')}",
        "",
        f"Task `{report.get('task')}`, split `{report.get('split')}`, "
        f"{report['examples']} examples"
        + (f", teacher `{report['teacher']}`" if report.get("teacher") else "")
        + (
            # The oracle and mask options decide what the TF / FR errors count.
            ", task options " + ", ".join(f"`{k}={v}`" for k, v in sorted(options.items()))
            if (options := report.get("task_options"))
            else ""
        )
        + ".",
        "",
        *_floor_lines(report),
        "| figure | value |",
        "|---|---|",
    ]
    errors = report["errors"]
    names = {
        "tf_error": "TF per-token error (reference prefixes)",
        "fr_error": "FR per-token error (own prefixes)",
        "error_gap": "gap FR − TF",
        "tf_nll": "TF NLL per token",
        "tf_kl": "TF KL(teacher ‖ policy) per token",
        "fr_kl": "FR KL(teacher ‖ policy) per token",
    }
    for key, label in names.items():
        if key in errors:
            lines.append(f"| {label} | {_fmt(errors[key])} |")
    fit = report.get("cumulative_fit")
    if fit:
        lines.append(
            f"| cumulative FR error ≈ a·l + b·l² | a = {fit['a']:.4g}, b = {fit['b']:.3g} "
            f"(R² {fit['r2']:.3f}, l ≤ {fit['lengths']}) |"
        )
    recovery = report["recovery"]
    lines.append(
        f"| recovery rate P(optimal \\| earlier error) | {_fmt(recovery['rate'])} "
        f"({recovery['states']} states) |"
    )
    regret = report["regret"]
    lines.append(
        f"| oracle regret (mean; given an error) | {_fmt(regret['mean'])}; "
        f"{_fmt(regret['mean_given_error'])} ({regret['examples_with_error']} examples) |"
    )
    for key, value in report["degeneration"].items():
        lines.append(f"| {key.replace('_', ' ')} | {_fmt(value)} |")

    lines += ["", "## Task metrics per decode", ""]
    decodes = decode_order(report["metrics"])
    keys = [k for k in report["metrics"]["greedy"] if not k.startswith("bleu_")]
    lines.append("| decode | " + " | ".join(keys) + " |")
    lines.append("|---" * (len(keys) + 1) + "|")
    for decode in decodes:
        row = report["metrics"][decode]
        lines.append(f"| {decode} | " + " | ".join(_fmt(row.get(k)) for k in keys) + " |")

    acc = report["accumulation"]
    lines += [
        "",
        f"## Error accumulation ({acc['error']} per-step error)",
        "",
        "| l | ε_≤l | R_≤l | AccErr_≤l | ExAccErr_≤l (%) |",
        "|---|---|---|---|---|",
    ]
    for row in acc["lengths"]:
        lines.append(
            f"| {row['length']} | {_fmt(row['epsilon'])} | {_fmt(row['accumulated'])} | "
            f"{_fmt(row['acc_err'])} | {_fmt(row['ex_acc_err'])} |"
        )
    return "\n".join(lines) + "\n"


def _floor_lines(report: dict[str, Any]) -> list[str]:
    """The floors first (``seqil evaluate --floors``): the policy's headline metric beside
    the strongest policy that learns nothing and the trivial one, on the same rows."""
    floors = report.get("floors")
    if not floors:
        return []
    metric = floors["metric"]
    policy = report["metrics"]["greedy"].get(metric)
    lines = [f"| floors ({metric}, same {floors['examples']} examples) | {metric} |", "|---|---|"]
    for key, what in (("strongest", "strongest floor"), ("trivial", "trivial floor")):
        entry = floors.get(key)
        if entry:
            lines.append(f"| {what}: {entry['name']} | {_fmt(entry['metrics'].get(metric))} |")
    lines += [f"| **this policy** (greedy) | {_fmt(policy)} |", ""]
    strongest = (floors.get("strongest") or {}).get("metrics", {}).get(metric)
    if policy is not None and strongest is not None and policy <= strongest:
        lines += ["The policy is not above the strongest floor: it has not learnt the task "
                  "beyond what counting the training split gives.", ""]  # fmt: skip
    return lines


def report_title(report: dict[str, Any]) -> str:
    """What a report's figures show: the policy (run), its task and the split."""
    task = report.get("task") or "?"
    return f"{report.get('model', '?')}: {task}, {report.get('split', '?')} split"


def plot_curves(
    named: dict[str, dict[str, Any]],
    path: str | os.PathLike[str],
    *,
    with_tf: bool = True,
    title: str | None = None,
) -> None:
    """Per-position error curves of one or several reports on one PNG. FR is a wide pale
    line and TF a dashed one with markers drawn above it, so that TF stays visible where it
    equals FR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, report in named.items():
        curves = report["curves"]
        usable = curves["usable_length"] or len(curves["fr"])
        fr = np.array([np.nan if v is None else v for v in curves["fr"][:usable]])
        (line,) = ax.plot(
            range(len(fr)), fr, label=f"{name} FR" if len(named) > 1 else "FR (free running)",
            linewidth=3.0 if with_tf else 1.6, alpha=0.55 if with_tf else 1.0, zorder=2,
        )  # fmt: skip
        if with_tf:
            tf = np.array([np.nan if v is None else v for v in curves["tf"][:usable]])
            ax.plot(
                range(len(tf)), tf, linestyle="--", color=line.get_color(), marker=".",
                markersize=4, linewidth=1.2, zorder=3,
                label=f"{name} TF" if len(named) > 1 else "TF (teacher forced)",
            )  # fmt: skip
    ax.set_xlabel("position t")
    ax.set_ylabel("per-token error e(t)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    if title is None and len(named) == 1:
        title = report_title(next(iter(named.values())))
    if title:
        ax.set_title(title, fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_accumulation(report: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """ExAccErr_≤l against l."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in report["accumulation"]["lengths"] if r["ex_acc_err"] is not None]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot([r["length"] for r in rows], [r["ex_acc_err"] for r in rows], marker="o")
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_xlabel("length l")
    ax.set_ylabel("ExAccErr_≤l (%)")
    ax.set_title(report_title(report), fontsize="medium")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(
    report: dict[str, Any], records: Sequence[dict[str, Any]], out_dir: str | os.PathLike[str]
) -> Path:
    """Write ``report.json``, ``report.md``, ``predictions.jsonl``, ``error_curves.png`` and
    ``ex_acc_err.png`` into ``out_dir`` (each through a temporary file and a rename)."""
    from seqil.runs import write_json_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "predictions.jsonl.tmp"
    with tmp.open("w", encoding="utf-8") as handle:
        for record in records:
            handle.write(json.dumps(record, ensure_ascii=False) + "\n")
    os.replace(tmp, out / "predictions.jsonl")
    for name, draw in (
        ("error_curves.png", lambda p: plot_curves({"policy": report}, p)),
        ("ex_acc_err.png", lambda p: plot_accumulation(report, p)),
    ):
        tmp_png = out / f".{name}.tmp.png"
        draw(tmp_png)
        os.replace(tmp_png, out / name)
    markdown = out / "report.md.tmp"
    markdown.write_text(to_markdown(report), encoding="utf-8")
    os.replace(markdown, out / "report.md")
    # report.json last: its presence marks a complete report.
    write_json_atomic(out / "report.json", report)
    return out


def load_report(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a report.json (a folder holding one, or the file), checking its format."""
    from seqil.errors import DataFormatError

    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    if not path.is_file():
        raise DataFormatError(str(path), None, "no report.json (run `seqil evaluate` first)")
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        where = f"line {error.lineno}"
        raise DataFormatError(str(path), where, f"not JSON ({error.msg})") from None
    if not isinstance(report, dict) or report.get("format") != REPORT_FORMAT:
        raise DataFormatError(str(path), None, f"not a {REPORT_FORMAT} file")
    if report.get("version") != REPORT_VERSION:
        raise DataFormatError(
            str(path), "version", f"version {report.get('version')}, expected {REPORT_VERSION}"
        )
    return report
