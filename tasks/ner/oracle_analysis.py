"""Hamming against span oracle on a NER policy's own roll-ins (docs/design.md §3.11).

Two reports over finished ``seqil train`` runs of the ``ner`` task:

- ``errors``: the teacher-forced and free-running per-token errors of every run judged by
  BOTH oracles (``seqil evaluate`` with ``--task-options '{"oracle": …}'`` for each), so
  learners trained with different experts are compared under the same judge;
- ``mechanism``: on the runs' greedy outputs (use the validation split: this is where
  choices are made), which states the two experts label differently, which labels each
  gives there, what the policy did, and how each run's gold entities are lost (never
  started at the gold start, started with the wrong type, or started right with the wrong
  extent), split by whether the prefix was still on track (no span error yet).

    python tasks/ner/oracle_analysis.py mechanism runs/ner-span-study/{bc,dagger}-seed0 \\
        --split validation --max-examples 1000
    python tasks/ner/oracle_analysis.py errors runs/ner-span-study/*-seed* --max-examples 1000

Each prints a Markdown table and, with ``--json F``, writes the numbers to F.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _kind(tag: str, gold: str | None = None) -> str:
    """``O``, ``B``, ``I`` — with ``=`` / ``≠`` for the type against ``gold``'s when given."""
    if tag == "O" or tag in ("</s>", "EOS"):
        return "EOS" if tag in ("</s>", "EOS") else "O"
    same = ""
    if gold is not None and gold != "O":
        same = "=" if tag[2:] == gold[2:] else "≠"
    return tag[0] + same


def _load(run: str, options: dict[str, Any], split: str, max_examples: int | None):
    from seqil.evaluation import load_policy
    from seqil.runs import read_run_config
    from seqil.tasks import get_task

    saved = read_run_config(run)
    raw_options = saved.get("task_options") or {}
    base = json.loads(raw_options) if isinstance(raw_options, str) else dict(raw_options)
    task = get_task("ner", **{**base, **options})
    raw = task.load(saved.get("data") or saved.get("dataset"), split=split)
    if max_examples:
        raw = raw.select(range(min(max_examples, len(raw))))
    model, tokenizer = load_policy(run)
    return task, tokenizer, model, task.encode(raw, tokenizer), raw


def mechanism(runs: Sequence[str], split: str, max_examples: int | None) -> dict[str, Any]:
    import torch
    from seqeval.metrics.sequence_labeling import get_entities

    from seqil.evaluation.policies import ModelPolicy
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.batching import pad_batch, strip_reference

    out: dict[str, Any] = {}
    for run in runs:
        task, tok, model, encoded, _ = _load(run, {"oracle": "span"}, split, max_examples)
        from seqil.oracles import get_oracle

        oracles = {"hamming": get_oracle("hamming", tok.eos_token_id), "span": task.oracle(tok)}
        eos, pad = tok.eos_token_id, tok.pad_token_id
        policy = ModelPolicy(model, pad)
        actions = TaskActions(task, tok, int(model.config.vocab_size))
        pairs: Counter = Counter()
        states = Counter()
        lost = Counter()
        gold_total = predicted_total = 0
        for start in range(0, len(encoded), 128):
            rows = encoded[start : start + 128]
            sources = pad_batch(rows["input_ids"], pad)
            with torch.no_grad():
                outputs = policy.greedy(
                    sources, (sources != pad).long(), actions=actions,
                    max_length=task.max_target_length, eos_id=eos, pad_id=pad,
                )  # fmt: skip
            refs = [strip_reference(x, eos, pad) for x in rows["labels"]]
            prefix = pad_batch(outputs, pad)
            lengths = torch.tensor([len(o) for o in outputs])
            references = pad_batch(refs, pad)
            ref_lengths = torch.tensor([len(r) for r in refs])
            labels = {
                name: oracle.label(prefix, lengths, references, ref_lengths)
                for name, oracle in oracles.items()
            }
            targets = {name: lab.targets(ignore_index=eos) for name, lab in labels.items()}
            on_track = labels["span"].min_cost() == 0
            for b, (output, ref) in enumerate(zip(outputs, refs, strict=True)):
                names = tok.convert_ids_to_tokens(output)
                gold = tok.convert_ids_to_tokens(ref)
                for t in range(min(len(output), len(ref))):
                    track = "on track" if bool(on_track[b, t]) else "off track"
                    states[track] += 1
                    h = tok.convert_ids_to_tokens(int(targets["hamming"][b, t]))
                    s = tok.convert_ids_to_tokens(int(targets["span"][b, t]))
                    if h != s:
                        pairs[
                            track, _kind(h, gold[t]), _kind(s, gold[t]), _kind(names[t], gold[t])
                        ] += 1
                predicted = set(get_entities(names[: len(gold)]))
                gold_chunks = set(get_entities(gold))
                gold_total += len(gold_chunks)
                predicted_total += len(predicted)
                starts = {(s, kind) for kind, s, _ in predicted}
                starts_at = {s for kind, s, _ in predicted}
                for chunk in gold_chunks - predicted:
                    kind, s, _ = chunk
                    track = "on track" if bool(on_track[b, s]) else "off track"
                    if s not in starts_at:
                        lost[track, "not started at the gold start"] += 1
                    elif (s, kind) not in starts:
                        lost[track, "started with the wrong type"] += 1
                    else:
                        lost[track, "right start and type, wrong end"] += 1
        out[run] = {
            "states": dict(states),
            "disagreements": {" | ".join(k): v for k, v in pairs.most_common()},
            "lost_gold_chunks": {" | ".join(k): v for k, v in lost.most_common()},
            "gold_chunks": gold_total,
            "predicted_chunks": predicted_total,
        }
    return out


def errors(runs: Sequence[str], split: str, max_examples: int | None) -> dict[str, Any]:
    from seqil.evaluation import run_evaluation
    from seqil.runs import write_json_atomic

    out: dict[str, Any] = {}
    for run in runs:
        # Kept in the run folder, so a rerun over more runs evaluates only the new ones.
        cache = Path(run) / "oracle_errors.json"
        key = {"split": split, "max_examples": max_examples}
        if cache.is_file():
            saved = json.loads(cache.read_text(encoding="utf-8"))
            if saved.get("key") == key:
                out[run] = saved["errors"]
                continue
        out[run] = {}
        for oracle in ("hamming", "span"):
            report = run_evaluation(
                run, split=split, max_examples=max_examples,
                task_options={"oracle": oracle}, progress=False,
            )  # fmt: skip
            found = report["errors"]
            out[run][oracle] = {k: found[k] for k in ("tf_error", "fr_error", "error_gap")}
        write_json_atomic(cache, {"key": key, "errors": out[run]})
    return out


def _mechanism_table(result: dict[str, Any]) -> str:
    lines = []
    for run, r in result.items():
        lines += [f"### {run}", "",
                  f"gold chunks {r['gold_chunks']}, predicted {r['predicted_chunks']}; "
                  f"states on track {r['states'].get('on track', 0)}, off track "
                  f"{r['states'].get('off track', 0)}", "",
                  "| prefix | Hamming label | span label | policy's tag | states |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for key, count in list(r["disagreements"].items())[:8]:
            lines.append("| " + " | ".join(key.split(" | ")) + f" | {count} |")
        lines += ["", "| prefix at the gold start | how the gold chunk was lost | chunks |",
                  "|---|---|---|"]  # fmt: skip
        for key, count in r["lost_gold_chunks"].items():
            lines.append("| " + " | ".join(key.split(" | ")) + f" | {count} |")
        lines.append("")
    return "\n".join(lines)


def _errors_table(result: dict[str, Any]) -> str:
    import statistics

    rows: dict[str, list[dict[str, Any]]] = {}
    for run, r in result.items():
        rows.setdefault(re.sub(r"-seed\d+$", "", Path(run).name), []).append(r)
    lines = ["| learner | seeds | TF / FR / gap (Hamming judge) | TF / FR / gap (span judge) |",
             "|---|---|---|---|"]  # fmt: skip
    for name, runs in rows.items():
        cells = []
        for oracle in ("hamming", "span"):
            parts = []
            for key in ("tf_error", "fr_error", "error_gap"):
                values = [r[oracle][key] for r in runs]
                parts.append(f"{statistics.mean(values):.3f}")
            cells.append(" / ".join(parts))
        lines.append(f"| {name} | {len(runs)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("report", choices=("mechanism", "errors"))
    parser.add_argument("runs", nargs="+", help="seqil train run folders of the ner task")
    parser.add_argument("--split", default=None, help="mechanism: validation; errors: test")
    parser.add_argument("--max-examples", type=int, default=1000)
    parser.add_argument("--json", default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    split = args.split or ("validation" if args.report == "mechanism" else "test")
    if args.report == "mechanism":
        result = mechanism(args.runs, split, args.max_examples)
        text = _mechanism_table(result)
    else:
        result = errors(args.runs, split, args.max_examples)
        text = _errors_table(result)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, ensure_ascii=False), "utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
