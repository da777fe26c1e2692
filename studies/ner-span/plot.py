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
    figure, axis = plt.subplots(figsize=(7.6, 5))
    ordered = sorted(rows.items())
    for index, (name, points) in enumerate(ordered):
        recall, precision = zip(*points, strict=True)
        marker = "s" if "span" in name else ("^" if name.startswith("bc") else "o")
        # A row equal to an earlier one at every seed (bc_iob2 = bc: the IOB2 mask changed no
        # output) would hide it: hollow markers, later rows larger, and the legend says so.
        same = [other for other, theirs in ordered[:index] if sorted(theirs) == sorted(points)]
        label = f"{name} (= {same[0]} at every seed)" if same else name
        size = 36 + 40 * len(same)
        axis.scatter(recall, precision, label=label, marker=marker, facecolors="none",
                     edgecolors=f"C{index % 10}", s=size, linewidths=1.4)  # fmt: skip
    axis.set_xlabel("span recall")
    axis.set_ylabel("span precision")
    axis.set_title(
        "Span-oracle study: WikiANN-en, test split (1,000 sentences), 314 / 470 steps;\n"
        "one point per seed",
        fontsize="medium",
    )
    axis.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    figure.tight_layout()
    figure.savefig(HERE / "precision_recall.png", dpi=120)


if __name__ == "__main__":
    main()
