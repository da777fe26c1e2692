"""``seqil compare``: several exposure-bias reports side by side."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from seqil.errors import SeqilError
from seqil.evaluation.report import _fmt, decode_order, load_report, plot_curves

# (section, key, label) rows of the comparison table, in order.
ROWS = (
    ("errors", "tf_error", "TF error"),
    ("errors", "fr_error", "FR error"),
    ("errors", "error_gap", "gap FR − TF"),
    ("errors", "tf_nll", "TF NLL"),
    ("errors", "tf_kl", "TF KL"),
    ("errors", "fr_kl", "FR KL"),
    ("cumulative_fit", "b", "fit b (l² term)"),
    ("recovery", "rate", "recovery rate"),
    ("regret", "mean", "oracle regret"),
    ("degeneration", "repeat_rate", "repeat rate"),
    ("degeneration", "length_ratio", "length ratio"),
    ("degeneration", "out_of_bag_rate", "out-of-bag rate"),
)


def _names(paths: Sequence[str], names: Sequence[str] | None) -> list[str]:
    if names is not None:
        if len(names) != len(paths):
            raise SeqilError(f"--names gives {len(names)} names for {len(paths)} reports")
        return list(names)
    out = []
    for path in paths:
        p = Path(path)
        out.append((p.parent if p.name == "report.json" else p).name or str(p))
    return out


def compare_reports(
    paths: Sequence[str],
    *,
    names: Sequence[str] | None = None,
    output: str | os.PathLike[str] | None = None,
) -> str:
    """The Markdown comparison of the reports at ``paths``; with ``output`` also written to
    ``compare.md`` with ``fr_error_curves.png`` (every report's FR curve on one plot)."""
    if not paths:
        raise SeqilError("compare needs at least one report")
    reports = [load_report(p) for p in paths]
    labels = _names(paths, names)
    tasks = {r.get("task") for r in reports}
    header = "| | " + " | ".join(labels) + " |"
    rule = "|---" * (len(labels) + 1) + "|"
    lines = ["# Exposure-bias comparison", ""]
    if len(tasks) > 1:
        lines += [f"Note: the reports are on different tasks ({', '.join(map(str, tasks))}).", ""]
    lines += [header, rule]
    lines.append("| examples | " + " | ".join(str(r["examples"]) for r in reports) + " |")
    decodes = decode_order({d for r in reports for d in r["metrics"]})
    for decode in decodes:
        keys: list[str] = []
        for report in reports:
            for key in report["metrics"].get(decode, {}):
                if not key.startswith("bleu_") and key not in keys:
                    keys.append(key)
        for key in keys:
            cells = [_fmt(r["metrics"].get(decode, {}).get(key)) for r in reports]
            lines.append(f"| {key} ({decode}) | " + " | ".join(cells) + " |")
    for section, key, label in ROWS:
        values = [(r.get(section) or {}).get(key) for r in reports]
        if all(v is None for v in values):
            continue
        lines.append(f"| {label} | " + " | ".join(_fmt(v) for v in values) + " |")
    lengths = sorted({row["length"] for r in reports for row in r["accumulation"]["lengths"]})
    for length in lengths:
        cells = []
        for report in reports:
            match = [row for row in report["accumulation"]["lengths"] if row["length"] == length]
            cells.append(_fmt(match[0]["ex_acc_err"]) if match else "—")
        lines.append(f"| ExAccErr_≤{length} (%) | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    if output is not None:
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        tmp_png = out / ".fr_error_curves.tmp.png"
        tasks = sorted({str(r.get("task")) for r in reports})
        splits = sorted({str(r.get("split")) for r in reports})
        title = f"Free-running error: {', '.join(tasks)}, {', '.join(splits)} split"
        plot_curves(dict(zip(labels, reports, strict=True)), tmp_png, with_tf=False, title=title)
        os.replace(tmp_png, out / "fr_error_curves.png")
        tmp = out / "compare.md.tmp"
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out / "compare.md")
    return text
