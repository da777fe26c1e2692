"""Span precision against recall of every cell of the span-oracle study (one point per seed,
rows by colour), from studies/ner-span/cells/*.json: studies/ner-span/precision_recall.png.

    python studies/ner-span/plot.py
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent


def main() -> None:
    rows: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for path in sorted((HERE / "cells").glob("*.json")):
        name = re.sub(r"-seed\d+$", "", path.stem)
        metrics = json.loads(path.read_text(encoding="utf-8"))
        rows[name].append((metrics["span_recall"], metrics["span_precision"]))
    figure, axis = plt.subplots(figsize=(7, 5))
    for index, (name, points) in enumerate(sorted(rows.items())):
        recall, precision = zip(*points, strict=True)
        marker = "s" if "span" in name else ("^" if name.startswith("bc") else "o")
        axis.scatter(recall, precision, label=name, marker=marker, color=f"C{index % 10}")
    axis.set_xlabel("span recall (test, 1,000 sentences)")
    axis.set_ylabel("span precision")
    axis.set_title("WikiANN-en, 314 / 470 steps: one point per seed")
    axis.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    figure.savefig(HERE / "precision_recall.png", dpi=120)


if __name__ == "__main__":
    main()
