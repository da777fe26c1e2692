"""The strongest floor of a ``benchmarks/quality.py`` study, added after the fact (issue 32
§1): those studies kept their runs' metrics (``STUDY/cells/``), not the runs, so the
tokenizer the floors need is rebuilt by a one-step run of the BC cells' own options (the
tokenizer depends on the data and the options, not on training). The strongest floor
(``seqil.study.baselines``: a lookup tagger, a position sort, lead-k with k chosen on dev)
and the trivial one are measured on the study's test rows, and the BC cells are gated
against the strongest, paired over seeds (``seqil.study.report.floor_gate``).

    python studies/quality_floors.py studies/summarize-rl --task summarize \\
        --data ../shared/data/scitldr_a --test-size 618 -- \\
        --task-options '{"no_repeat_ngram_size": 2}'
    python studies/quality_floors.py studies/ner-span --task ner \\
        --data ../shared/data/wikiann_en --test-size 1000 -- --max-train-examples 5000

Writes ``STUDY/floors.json`` and prints the floors and the gate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "studies"))
from add_floors import one_step_run  # noqa: E402  (a sibling script: the shared one-step run)


def main(argv: list[str] | None = None) -> int:
    from seqil.runs import write_json_atomic
    from seqil.study.baselines import HEADLINE, measure_floors
    from seqil.study.report import floor_gate

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", help="a quality.py study folder with cells/bc-seed*.json")
    parser.add_argument("--task", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--test-size", type=int, required=True, help="the study's test rows")
    args, rest = parser.parse_known_args(argv)
    rest = [r for r in rest if r != "--"]
    study = Path(args.study)
    metric = HEADLINE[args.task]
    cells = sorted((study / "cells").glob("bc-seed*.json"))
    if not cells:
        raise SystemExit(f"{study / 'cells'}: no bc-seed*.json")
    bc = {p.stem: json.loads(p.read_text(encoding="utf-8"))[metric] for p in cells}
    # The BC cells' command (benchmarks/quality.py's run_one), one step.
    train = ["--algo", "bc", "--config", str(REPO / f"tasks/{args.task}/configs/bc.yaml"),
             "--task", args.task, "--data", args.data, "--eval-split", "test", *rest]  # fmt: skip
    with one_step_run(train, str(study)) as run:
        floors = measure_floors(run, split="test", max_examples=args.test_size)
    gate = floor_gate(list(bc.values()), floors["strongest"]["metrics"][metric])
    payload = {"format": "seqil.floors", "version": 1, "metric": metric,
               "train_options": rest, "floors": floors, "bc": bc, "gate": gate}  # fmt: skip
    write_json_atomic(study / "floors.json", payload)
    for which in ("strongest", "trivial"):
        if floors[which] is not None:
            value = floors[which]["metrics"][metric]
            print(f"{which} floor: {floors[which]['name']}: {metric} {value:.4f}")
    low, high = gate["low"], gate["high"]
    print(f"BC − strongest floor, paired over {len(bc)} seeds: {gate['difference']:+.4f} "
          f"[{low:+.4f}, {high:+.4f}]; beyond noise: {gate['beyond_noise']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
