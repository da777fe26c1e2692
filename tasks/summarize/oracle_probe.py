"""What the exact ROUGE-L expert says at a summariser's own states (docs/design.md §3).

For each finished ``seqil train`` run of the ``summarize`` task given, its saved greedy
outputs (``predictions.jsonl``, re-encoded with the run's tokenizer) are walked state by
state against the first reference, and the exact ROUGE-L oracle (``rouge_l``, the one
DAgger and AggreVaTe learn from) is asked at each state:

- how often stopping (EOS) is among its optimal actions, along the output and at its end;
- from the output's own end, how many more tokens its best completion appends before EOS
  is optimal (following one optimal reference token at a time) and the length ratio that
  completion reaches against the reference.

    python tasks/summarize/oracle_probe.py runs/sum-compare/init-bc-seed0 \\
        runs/sum-compare/dagger-seed2 --max-examples 300

It prints a Markdown table (``--json F`` also writes the numbers to F). The split is the
one the run's predictions were decoded on (its ``eval_split``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def probe(run: str, max_examples: int | None, max_append: int = 128) -> dict[str, Any]:
    from transformers import AutoTokenizer

    from seqil.mdp.batching import strip_reference
    from seqil.oracles import get_oracle
    from seqil.runs import read_run_config
    from seqil.tasks import get_task

    saved = read_run_config(run)
    if saved.get("task") != "summarize":
        raise SystemExit(f"{run}: not a summarisation run (task {saved.get('task')!r})")
    options = saved.get("task_options") or {}
    options = json.loads(options) if isinstance(options, str) else dict(options)
    task = get_task("summarize", **options)
    tokenizer = AutoTokenizer.from_pretrained(str(Path(run) / "tokenizer"))
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    records = [
        json.loads(line)
        for line in (Path(run) / "predictions.jsonl").read_text(encoding="utf-8").splitlines()
    ]
    if max_examples:
        records = records[:max_examples]
    raw = task.load(saved.get("data") or saved.get("dataset"), split=saved["eval_split"])
    raw = raw.select(range(len(records)))
    references = [strip_reference(x, eos, pad) for x in task.encode(raw, tokenizer)["labels"]]
    oracle = get_oracle("rouge_l", eos_id=eos)
    states = eos_states = ends = eos_at_end = 0
    appended: list[int] = []
    completed_len = reference_len = output_len = 0
    for record, reference in zip(records, references, strict=True):
        output = tokenizer(record["prediction"], add_special_tokens=False).input_ids
        output = [t for t in output if t not in (eos, pad)]
        for t in range(len(output)):
            states += 1
            eos_states += eos in oracle.optimal_actions(output[:t], reference)
        ends += 1
        prefix = list(output)
        added = 0
        while added < max_append:
            best = oracle.optimal_actions(prefix, reference)
            if eos in best:
                break
            prefix.append(min(best))  # one optimal reference token (all tie)
            added += 1
        eos_at_end += added == 0
        appended.append(added)
        completed_len += len(prefix)
        reference_len += len(reference)
        output_len += len(output)
    return {
        "run": run,
        "examples": ends,
        "states": states,
        "eos_optimal_along_output": eos_states / max(states, 1),
        "eos_optimal_at_end": eos_at_end / max(ends, 1),
        "mean_tokens_appended": sum(appended) / max(ends, 1),
        "output_length_ratio": output_len / max(reference_len, 1),
        "completed_length_ratio": completed_len / max(reference_len, 1),
    }


def to_markdown(rows: Sequence[dict[str, Any]]) -> str:
    lines = [
        "| run | examples | EOS optimal along the output | EOS optimal at its end | tokens "
        "the expert appends | output length ratio | after the expert's completion |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['examples']} | {r['eos_optimal_along_output']:.3f} | "
            f"{r['eos_optimal_at_end']:.3f} | {r['mean_tokens_appended']:.1f} | "
            f"{r['output_length_ratio']:.2f} | {r['completed_length_ratio']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="finished summarisation run folders")
    parser.add_argument("--max-examples", type=int, default=None, help="first N predictions")
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args(argv)
    rows = [probe(run, args.max_examples) for run in args.runs]
    text = to_markdown(rows)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
