"""Paired seed differences between rows of the span-oracle study (the control that
isolates the oracle: the same learner and budget with the Hamming expert), from cells/.

    python studies/ner-span/paired.py > studies/ner-span/paired.md
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import stats

HERE = Path(__file__).resolve().parent
PAIRS = [
    ("dagger_span", "dagger"),
    ("aggrevate_span", "aggrevate"),
    ("dagger_span_k1", "dagger_k1"),
    ("aggrevate_span_iob2", "aggrevate_span"),
    ("dagger_span_iob2", "dagger_span"),
    ("dagger", "bc"),
    ("aggrevate", "bc"),
    ("dagger_k1", "bc_e3"),
    ("dagger_span_k1", "bc_e3"),
]
METRICS = ("span_f1", "span_precision", "span_recall")


def cell(row: str, seed: int) -> dict:
    return json.loads((HERE / "cells" / f"{row}-seed{seed}.json").read_text(encoding="utf-8"))


def main() -> None:
    seeds = range(5)
    print("| row − control | " + " | ".join(f"Δ{m} [95 % t over 5 seeds]" for m in METRICS) + " |")
    print("|---|" + "---|" * len(METRICS))
    for row, control in PAIRS:
        cells = []
        for metric in METRICS:
            diff = np.array([cell(row, s)[metric] - cell(control, s)[metric] for s in seeds])
            half = stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff))
            cells.append(
                f"{diff.mean():+.4f} [{diff.mean() - half:+.4f}, {diff.mean() + half:+.4f}]"
            )
        print(f"| {row} − {control} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
