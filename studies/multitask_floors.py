"""The strongest floor of each task of the joint-vs-single study (issue 32 §1), added after
the fact: for every member of the study's family its strongest non-learnt policy
(``seqil.study.baselines.strongest_floor``: the lookup tagger, the position sort), fitted on
the member's own training rows (its ``max_train_examples``), scored on the study's test rows
(the first ``max_test_examples`` of each task). The position sort works on token ids, so
each member gets a tokenizer trained as its single-task run's was (word level, the study's
``--vocab-size`` / ``--min-frequency``, on the member's training text): a word seen once is
``<unk>`` for the floor as for the policy. Every seed's single and joint test scores are
gated against it, paired over seeds (``seqil.study.report.floor_gate``).

    python studies/multitask_floors.py studies/results/multitask_joint

Writes ``EXPORT/floors.json`` and prints one markdown row per task.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from seqil.runs import write_json_atomic
    from seqil.study.baselines import strongest_floor
    from seqil.study.report import floor_gate
    from seqil.tasks import get_task
    from seqil.tasks.family import load_family

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("export", help="the joint-vs-single export (report.json, cells/)")
    args = parser.parse_args(argv)
    export = Path(args.export)
    report = json.loads((export / "report.json").read_text(encoding="utf-8"))
    options = report["train_options"]
    vocab = int(re.search(r"--vocab-size (\d+)", options).group(1))
    min_frequency = int(re.search(r"--min-frequency (\d+)", options).group(1))
    family = load_family(report["family"])
    rows, out = [], {}
    for member in family.members:
        task = get_task(member.task, **dict(member.options))
        train = task.load(member.data, split="train")
        if member.max_train_examples:
            train = task.head(train, member.max_train_examples)
        test = task.head(task.load(member.data, split="test"), report["max_test_examples"])
        tokenizer = task.build_tokenizer(train, kind="word", vocab_size=vocab,
                                         min_frequency=min_frequency)  # fmt: skip
        floor = strongest_floor(task, tokenizer, train, None, test, task.encode(test, tokenizer),
                                member.metric)  # fmt: skip
        value = floor["metrics"][member.metric]
        gates = {}
        policies = ["single", *sorted(p.name for p in (export / "cells").iterdir()
                                      if not p.name.startswith("single-"))]  # fmt: skip
        for row in policies:
            folder = f"single-{member.name}" if row == "single" else row
            scores = []
            for seed in sorted((export / "cells" / folder).glob("seed*")):
                cell = json.loads((seed / member.name / "report.json").read_text(encoding="utf-8"))
                scores.append(cell["metrics"]["greedy"][member.metric])
            gates[row] = {"scores": scores, **floor_gate(scores, value)}
        out[member.name] = {"metric": member.metric, "floor": floor, "gates": gates}
        cells = [f"{g['difference']:+.3f} [{g['low']:+.3f}, {g['high']:+.3f}]"
                 for g in gates.values()]  # fmt: skip
        header = " | ".join(f"{row} − floor" for row in gates)
        rows.append(
            f"| {member.name} | {floor['name'].split(' (')[0]} {value:.3f} | "
            + " | ".join(cells)
            + " |"
        )
    write_json_atomic(export / "floors.json", {"format": "seqil.floors", "version": 1,
                                               "tasks": out})  # fmt: skip
    print(f"| task | strongest floor | {header} |\n|---" + "|---" * (1 + len(gates)) + "|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
