"""A recipe sweep: one short BC learning curve per variant of a recipe, side by side, and
the table that compares them at equal steps and per CPU-minute (issue 32 §2: "sweep short
first, then confirm the best at length").

Each ``--variant NAME=OPTIONS`` is ``benchmarks/learning_curve.py`` on the recipe with
``seqil train`` OPTIONS added (``base=`` is the recipe itself), one seed, one thread a run,
``--jobs`` runs at a time; ``OUT/NAME/curve.json`` is each variant's record (a variant
already there is not rerun). Options after ``--`` go to every variant.

    python benchmarks/sweep.py --task ner --data ../shared/data/wikiann_en \\
        --config tasks/ner/configs/bc.yaml --points 750,1500 --out runs/sweep/ner \\
        --variant base= --variant "layers3=--num-layers 3" --variant "heads8=--num-heads 8" \\
        -- --max-eval-examples 1000
    python benchmarks/sweep.py --out runs/sweep/ner --table

The table: each variant's dev metric at every point, its training minutes (one thread), the
difference from ``base`` at the last point and at equal minutes (both curves linearly
interpolated in minutes, at the faster run's last minute: the per-CPU-minute comparison),
and the strongest floor.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

BASE = "base"


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``NAME=OPTIONS`` → (NAME, the options split as a shell would)."""
    name, sep, options = text.partition("=")
    if not sep or not name or "/" in name:
        raise ValueError(f"--variant {text!r}: expected NAME=OPTIONS (NAME without '/')")
    return name, shlex.split(options)


def _metric(record: dict[str, Any]) -> str:
    return record["floors"]["metric"]


def _at_minutes(rows: list[dict[str, Any]], metric: str, minutes: float) -> float | None:
    """``rows``' metric linearly interpolated at ``minutes`` (None outside the curve)."""
    points = sorted((r["minutes"], r[metric]) for r in rows)
    if not points or minutes < points[0][0] or minutes > points[-1][0]:
        return None
    for (m0, v0), (m1, v1) in zip(points, points[1:], strict=False):
        if m0 <= minutes <= m1:
            return v0 + (v1 - v0) * (minutes - m0) / (m1 - m0) if m1 > m0 else v1
    return points[-1][1]


def table(out: Path) -> str:
    """The comparison of every variant under ``out`` (module docstring)."""
    records = {p.parent.name: json.loads(p.read_text(encoding="utf-8"))
               for p in sorted(out.glob("*/curve.json"))}  # fmt: skip
    if BASE not in records:
        raise SystemExit(f"{out}: no {BASE}/curve.json to compare the variants with")
    base = records[BASE]
    metric, points = _metric(base), base["points"]
    shared = list(base["options"])  # every variant's options begin with the shared ones
    lines = [f"dev {metric} ({base['examples']} sentences, seed 0); Δ base: at the last point "
             f"({points[-1]:,} steps), and at equal minutes (the faster run's last)", "",
             "| variant | options | " + " | ".join(f"{p:,} steps" for p in points)
             + " | minutes | Δ base | Δ base at equal minutes |",
             "|---|---|" + "---|" * (len(points) + 3)]  # fmt: skip
    last_row = next(r for r in base["rows"] if r["steps"] == points[-1])
    last_base, last_minutes = last_row[metric], last_row["minutes"]
    for name in [BASE, *sorted(n for n in records if n != BASE)]:
        record = records[name]
        rows = {r["steps"]: r for r in record["rows"]}
        if record["points"] != points or set(rows) != set(points):
            lines.append(
                f"| {name} | (other points: {record['points']}) |" + " |" * (len(points) + 3)
            )
            continue
        last = rows[points[-1]]
        own = record["options"]
        own = own[len(shared) :] if own[: len(shared)] == shared else own
        options = " ".join(own) or "the recipe"
        # at the minutes of whichever run is faster, the other's curve interpolated
        minutes = min(last["minutes"], last_minutes)
        mine, theirs = (_at_minutes(record["rows"], metric, minutes),
                        _at_minutes(base["rows"], metric, minutes))  # fmt: skip
        delta = "–" if name == BASE else f"{last[metric] - last_base:+.3f}"
        at_minutes = ("–" if name == BASE or mine is None or theirs is None
                      else f"{mine - theirs:+.3f} ({minutes:.1f} min)")  # fmt: skip
        lines.append(f"| {name} | `{options}` | "
                     + " | ".join(f"{rows[p][metric]:.3f}" for p in points)
                     + f" | {last['minutes']:.1f} | {delta} | {at_minutes} |")  # fmt: skip
    strongest = base["floors"].get("strongest")
    if strongest:
        lines += ["", f"Strongest floor on the same dev rows: {strongest['name']} "
                  f"{strongest['metrics'][metric]:.3f}."]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task")
    parser.add_argument("--data", default=None)
    parser.add_argument("--config", default=None, help="the recipe (YAML)")
    parser.add_argument("--points", default="750,1500")
    parser.add_argument("--variant", action="append", default=[], help="NAME=OPTIONS")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", required=True)
    parser.add_argument("--table", action="store_true", help="print the table of OUT only")
    args, rest = parser.parse_known_args(argv)
    rest = [r for r in rest if r != "--"]
    out = Path(args.out)
    if not args.table:
        if not args.task or not args.variant:
            parser.error("--task and at least one --variant are needed to run a sweep")
        try:
            variants = [parse_variant(v) for v in args.variant]
        except ValueError as error:
            parser.error(str(error))
        script = Path(__file__).resolve().parent / "learning_curve.py"

        def run(variant: tuple[str, list[str]]) -> int:
            name, options = variant
            folder = out / name
            if (folder / "curve.json").is_file():
                return 0
            folder.mkdir(parents=True, exist_ok=True)
            command = [sys.executable, str(script), "--task", args.task, "--points",
                       args.points, "--seeds", "0", "--out", str(folder)]  # fmt: skip
            command += ["--data", args.data] if args.data else []
            command += ["--config", args.config] if args.config else []
            command += ["--", *rest, *options]
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            with open(out / f"{name}.log", "w", encoding="utf-8") as log:
                code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, env=env)
            print(f"{name}: {'done' if code == 0 else f'failed ({code}), see {name}.log'}",
                  flush=True)  # fmt: skip
            return code

        out.mkdir(parents=True, exist_ok=True)
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            codes = list(pool.map(run, variants))
        if any(codes):
            return 1
    print(table(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
