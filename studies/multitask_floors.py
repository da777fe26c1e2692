"""The strongest floor of every task of the multitask studies (issue 32 §1), added after
the fact, and every row of each study gated against it, paired over seeds
(``seqil.study.report.floor_gate``). The floor is the task's strongest non-learnt policy
(``seqil.study.baselines.strongest_floor``: the lookup tagger, the position sort), fitted on
what the learners of the study saw of that task's training split, scored on the study's own
test rows. The export's ``report.json`` says which study it is:

- **joint vs single** (``tasks/multitask/joint_vs_single.py``): per member, fitted on its
  training rows (``max_train_examples``); single and joint rows gated.
- **few-shot** (``few_shot.py``): per target and k, fitted on each seed's k demonstrations
  with the cells' tokenizer (the joint initialisation's, the target's tags added)
  (``seqil.algorithms.multitask.adapt.demonstrations``, the ones every initialisation of
  that seed adapted on), paired per seed with each initialisation's score; the floor fitted
  on the target's whole training split (which no cell sees) is printed beside it.
- **lifelong** (``lifelong.py``, lattice or sampled form): per task, fitted on its
  ``max_train_examples`` demonstrations; every method's final average over the tasks
  (per order) gated against the floors' average.
- **EM over unlabelled experts** (``unlabelled_experts.py``): per expert, fitted on the
  pooled training rows (what pooled BC and EM see; the gate) and on the expert's own rows
  (what labelled BC sees), both printed; every row gated against the pooled fit.

The position sort works on token ids, so each study gets a tokenizer as its runs trained
theirs: rebuilt by a one-step run of a cell's recorded command (``add_floors.one_step_run``)
where that is cheap, trained on the same rows with the same options otherwise; the weak
floors the reports print are recomputed with it as a check (``--check`` fails on a
mismatch).

    python studies/multitask_floors.py studies/results/multitask_joint
    python studies/multitask_floors.py studies/results/multitask_fewshot
    python studies/multitask_floors.py studies/results/multitask_lifelong
    python studies/multitask_floors.py studies/results/multitask_lifelong_descramble
    python studies/multitask_floors.py studies/results/multitask_em

Writes ``EXPORT/floors.json`` and ``EXPORT/floors.md`` (one markdown table per task, pool
or target) and prints the tables.
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import shlex
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

# 1 (as "seqil.floors"): the joint-vs-single study only; 2: every multitask study kind
FLOORS_FORMAT = {"format": "seqil.multitask_floors", "version": 2}


def _gate_cell(gate: dict[str, Any]) -> str:
    mark = " ✓" if gate["beyond_noise"] else ""
    if gate["low"] is None:
        return f"{gate['difference']:+.3f}{mark}"
    return f"{gate['difference']:+.3f} [{gate['low']:+.3f}, {gate['high']:+.3f}]{mark}"


def _short(name: str) -> str:
    return name.split(" (")[0]


def _load_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _argv(command: str) -> list[str]:
    """A recorded ``seqil train …`` command as ``seqil train``'s options, without its
    output folder (``one_step_run`` gives its own)."""
    words = shlex.split(command)[2:]
    out, skip = [], False
    for word in words:
        if skip:
            skip = False
        elif word == "--output-dir":
            skip = True
        elif word != "--overwrite-output-dir":
            out.append(word)
    return out


def _run_tokenizer(command: str, what: str) -> Any:
    from add_floors import one_step_run

    from seqil.evaluation import load_policy

    with one_step_run(_argv(command), what) as run:
        return load_policy(str(run))[1]


def _pooled_task(config: dict[str, Any]) -> Any:
    """The pooled task over the family a run's config names."""
    from seqil.tasks import get_task

    family = config.get("family")
    if not family:
        options = config.get("task_options") or {}
        family = (json.loads(options) if isinstance(options, str) else options)["family"]
    return get_task("pooled", family=family)


def _pooled_tokenizer(config: dict[str, Any]) -> Any:
    """The tokenizer a pooled run trained (its options on the pooled training rows)."""
    pooled = _pooled_task(config)
    train = pooled.load(split="train")
    tokenizer = pooled.build_tokenizer(
        train,
        kind=config.get("tokenizer_kind") or "word",
        vocab_size=int(config["vocab_size"]),
        min_frequency=int(config.get("min_frequency") or 1),
    )
    return tokenizer


def _check(name: str, mine: float, reported: float | None, strict: bool) -> None:
    """The weak floor recomputed with the rebuilt tokenizer against the report's figure:
    the rows and the tokenizer are the study's if they agree."""
    if reported is None:
        return
    ok = abs(mine - float(reported)) < 1e-9
    print(f"check {name}: trivial {mine:.4f}, the report's {float(reported):.4f}"
          + ("" if ok else "  MISMATCH"), file=sys.stderr)  # fmt: skip
    if strict and not ok:
        raise SystemExit(f"{name}: the rebuilt rows or tokenizer are not the study's")


def _trivial(task: Any, tokenizer: Any, raw: Any, encoded: Any, metric: str) -> float | None:
    from seqil.mdp.batching import strip_reference
    from seqil.study.baselines import TRIVIAL, score_outputs

    eos, pad = int(tokenizer.eos_token_id), int(tokenizer.pad_token_id)
    references = [strip_reference(x, eos, pad) for x in encoded["labels"]]
    sources = [strip_reference(x, eos, pad) for x in encoded["input_ids"]]
    kind = getattr(task, "kind", task.name)
    made = TRIVIAL[kind]({"tokenizer": tokenizer}, references, sources) if kind in TRIVIAL else None
    if made is None:
        return None
    return float(score_outputs(task, tokenizer, raw, made[1], references)[metric])


# ------------------------------------------------------------------------ joint vs single
def joint_floors(export: Path, report: dict[str, Any], strict: bool) -> tuple[dict, list[str]]:
    from seqil.study.baselines import strongest_floor
    from seqil.study.report import floor_gate
    from seqil.tasks import get_task
    from seqil.tasks.family import load_family

    options = report["train_options"]
    vocab = int(re.search(r"--vocab-size (\d+)", options).group(1))
    min_frequency = int(re.search(r"--min-frequency (\d+)", options).group(1))
    family = load_family(report["family"])
    rows, out, header, policies = [], {}, "", []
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
                cell = _load_json(seed / member.name / "report.json")
                scores.append(cell["metrics"]["greedy"][member.metric])
            gates[row] = {"scores": scores, **floor_gate(scores, value)}
        out[member.name] = {"metric": member.metric, "floor": floor, "gates": gates}
        header = " | ".join(f"{row} − floor" for row in gates)
        rows.append(f"| {member.name} | {_short(floor['name'])} {value:.3f} | "
                    + " | ".join(_gate_cell(g) for g in gates.values()) + " |")  # fmt: skip
    lines = [f"| task | strongest floor | {header} |", "|---" + "|---" * (1 + len(policies)) + "|"]
    return {"study": "joint_vs_single", "tasks": out}, lines + rows


# ------------------------------------------------------------------------------- few-shot
META_TEST = "tasks/multitask/families/meta_test.yaml"


def few_shot_floors(export: Path, report: dict[str, Any], strict: bool) -> tuple[dict, list[str]]:
    from seqil.algorithms.multitask.adapt import demonstrations
    from seqil.study.baselines import strongest_floor
    from seqil.study.report import floor_gate, t_interval
    from seqil.tasks import get_task
    from seqil.tasks.family import load_family

    seeds = sorted(int(p.name[4:]) for p in export.glob("seed*") if p.name[4:].isdigit())
    joint = _load_json(export / "seed0" / "joint" / "config.seqil.json")
    joint_tokenizer = _run_tokenizer(joint["command"], "the joint initialisation's tokenizer")
    rows_by = {(r["target"], r["method"], r["setting"], r["shots"]) for r in report["rows"]}
    shots = sorted({k for _, _, _, k in rows_by})
    out, lines = {}, []
    for member in load_family(META_TEST).members:
        mine = sorted({(m, s) for t, m, s, _ in rows_by if t == member.name})
        if not mine:
            continue
        task = get_task(member.task, **dict(member.options))
        full_train = task.load(member.data, split="train")
        test = task.head(task.load(member.data, split=report["split"]),
                         report["max_test_examples"])  # fmt: skip
        # The cells' tokenizer: the joint one with the target's tags added (seqil adapt).
        tokenizer = copy.deepcopy(joint_tokenizer)
        labels = list(getattr(task, "label_names", []) or [])
        tokenizer.add_tokens([t for t in labels if t not in tokenizer.get_vocab()])
        encoded = task.encode(test, tokenizer)
        metric = member.metric
        anchor = report.get("anchors", {}).get(member.name, {})
        _check(member.name, _trivial(task, tokenizer, test, encoded, metric),
               anchor.get("trivial_score"), strict)  # fmt: skip
        whole = strongest_floor(task, tokenizer, full_train, None, test, encoded, metric)
        per_k: dict[str, Any] = {}
        for k in shots:
            floors = []
            for seed in seeds:
                demos = demonstrations(task, full_train, k, seed)
                fitted = strongest_floor(task, tokenizer, demos, None, test, encoded, metric)
                floors.append(float(fitted["metrics"][metric]))
            gates = {}
            for method, setting in mine:
                scores = []
                for seed in seeds:
                    cell = (export / f"seed{seed}" / "adapt" / setting / method
                            / f"{member.name}-k{k}" / "metrics.json")  # fmt: skip
                    scores.append(float(_load_json(cell)["score"]))
                gates[f"{method} ({setting})"] = {"scores": scores,
                                                  **floor_gate(scores, floors)}  # fmt: skip
            interval = t_interval(floors)
            per_k[str(k)] = {"floors": floors, "interval": interval, "gates": gates}
        out[member.name] = {"metric": metric, "floor_name": whole["name"],
                            "whole_training_split": float(whole["metrics"][metric]),
                            "shots": per_k}  # fmt: skip
        name = _short(whole["name"])
        lines += ["", f"**{member.name}** ({metric}, {report['split']}, "
                  f"{report['max_test_examples']} sentences; init − floor, paired over "
                  f"{len(seeds)} seeds, mean [95 % t CI]; ✓ beyond noise)", "",
                  "| init | " + " | ".join(f"k = {k}" for k in shots) + " |",
                  "|---|" + "---|" * len(shots)]  # fmt: skip
        cells = []
        for k in shots:
            record = per_k[str(k)]
            mean = sum(record["floors"]) / len(record["floors"])
            low, high = record["interval"] or (mean, mean)
            cells.append(f"{mean:.3f} [{low:.3f}, {high:.3f}]")
        lines.append(f"| {name} on the k demonstrations | " + " | ".join(cells) + " |")
        for label in per_k[str(shots[0])]["gates"]:
            lines.append(f"| {label} − floor | " + " | ".join(
                _gate_cell(per_k[str(k)]["gates"][label]) for k in shots) + " |")  # fmt: skip
        lines += ["", f"The {name} fitted on the target's whole training split "
                  f"({len(full_train)} sentences, seen by no cell): "
                  f"{out[member.name]['whole_training_split']:.3f}."]  # fmt: skip
    return {"study": "few_shot", "targets": out}, lines


# ------------------------------------------------------------------------------- lifelong
def lifelong_floors(export: Path, report: dict[str, Any], strict: bool) -> tuple[dict, list[str]]:
    from seqil.study.baselines import strongest_floor
    from seqil.study.report import floor_gate
    from seqil.tasks import get_task
    from seqil.tasks.family import load_family

    methods = [row["name"] for row in report["rows"]]
    some = export / "seed0" / methods[0]
    config = _load_json(some / "config.seqil.json")
    metric = _load_json(some / "lifelong.json")["metric"]
    tokenizer = _pooled_tokenizer(config)
    n = int(report["max_eval_examples"])
    floors, copied = {}, report.get("copied_source") or {}
    for member in load_family(config["family"]).members:
        task = get_task(member.task, **dict(member.options))
        train = task.load(member.data, split="train")
        if member.max_train_examples:
            train = task.head(train, member.max_train_examples)
        test = task.head(task.load(member.data, split=report["split"]), n)
        encoded = task.encode(test, tokenizer)
        _check(member.name, _trivial(task, tokenizer, test, encoded, metric),
               copied.get(member.name, 0.0 if member.task == "ner" else None), strict)  # fmt: skip
        floor = strongest_floor(task, tokenizer, train, None, test, encoded, metric)
        floors[member.name] = {"name": floor["name"], "score": float(floor["metrics"][metric]),
                               "fit": floor["fit"]}  # fmt: skip
    average = sum(f["score"] for f in floors.values()) / len(floors)
    gates = {}
    for method in methods:
        finals = []
        for seed in sorted(export.glob("seed*")):
            record = seed / method / "lifelong.json"
            if record.is_file():
                final = _load_json(record)["final"]
                finals.append(sum(final[t][metric] for t in floors) / len(floors))
        gates[method] = {"finals": finals, **floor_gate(finals, average)}
    name = _short(next(iter(floors.values()))["name"])
    lines = [
        f"{name} per task (fitted on its training demonstrations), "
        f"{report['split']}, {n} sentences per task:",
        "",
        "| " + " | ".join(floors) + " | average |",
        "|---" * (len(floors) + 1) + "|",
        "| " + " | ".join(f"{f['score']:.3f}" for f in floors.values()) + f" | {average:.3f} |",
        "",
        "| method | final average − floor average (paired over orders) |",
        "|---|---|",
    ]
    lines += [f"| {method} | {_gate_cell(gate)} |" for method, gate in gates.items()]
    return {"study": "lifelong", "metric": metric, "tasks": floors, "average": average,
            "gates": gates}, lines  # fmt: skip


# ------------------------------------------------------------------------------------- EM
def em_floors(export: Path, report: dict[str, Any], strict: bool) -> tuple[dict, list[str]]:
    from types import SimpleNamespace

    from seqil.study.baselines import strongest_by_origin, trivial_by_origin
    from seqil.study.report import floor_gate

    out, lines = {}, []
    for pool, record in report["pools"].items():
        config = _load_json(export / pool / "seed0" / "pooled" / "run" / "config.seqil.json")
        pooled = _pooled_task(config)
        tokenizer = _run_tokenizer(config["command"], f"pool {pool}'s tokenizer")
        train = pooled.load(split="train")
        raw = pooled.head(pooled.load(split="test"), int(report["max_test_examples"]))
        loaded = SimpleNamespace(task=pooled, tokenizer=tokenizer, raw=raw,
                                 encoded=pooled.encode(raw, tokenizer))  # fmt: skip
        metric = record["metric"]
        for expert, value in trivial_by_origin(loaded, metric).items():
            _check(f"{pool}/{expert}", value, record["experts"][expert].get("trivial"), strict)
        on_pool = strongest_by_origin(loaded, train, metric)
        on_own = strongest_by_origin(loaded, train, metric, per_origin=True)
        seeds = sorted(record["per_seed"], key=int)
        table = {}
        for expert, floor in on_pool.items():
            policies = list(record["per_seed"][seeds[0]]["scores"][expert])
            gates = {}
            for policy in policies:
                scores = [record["per_seed"][s]["scores"][expert][policy] for s in seeds]
                gates[policy] = {"scores": scores, **floor_gate(scores, floor["score"])}
            table[expert] = {"pooled_fit": floor, "own_fit": on_own[expert], "gates": gates}
        out[pool] = {"metric": metric, "experts": table}
        policies = list(next(iter(table.values()))["gates"])
        lines += ["", f"**{pool}** ({metric}, test, {report['max_test_examples']} sentences "
                  f"per expert; row − floor fitted on the pool, paired over {len(seeds)} "
                  "seeds; ✓ beyond noise)", "",
                  "| expert | floor, pooled fit | floor, own fit | "
                  + " | ".join(f"{p} − floor" for p in policies) + " |",
                  "|---" * (3 + len(policies)) + "|"]  # fmt: skip
        for expert, entry in table.items():
            lines.append(
                f"| {expert} | {_short(entry['pooled_fit']['name'])} "
                f"{entry['pooled_fit']['score']:.3f} | {entry['own_fit']['score']:.3f} | "
                + " | ".join(_gate_cell(entry["gates"][p]) for p in policies)
                + " |"
            )
    return {"study": "em", "pools": out}, lines


def main(argv: list[str] | None = None) -> int:
    from seqil.runs import write_json_atomic

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("export", help="a multitask study's export (report.json, its cells)")
    parser.add_argument(
        "--check",
        action="store_true",
        help="fail when a recomputed weak floor differs from the report's",
    )
    args = parser.parse_args(argv)
    export = Path(args.export)
    report = _load_json(export / "report.json")
    if "family" in report and "train_options" in report:
        kind = joint_floors
    elif "passes" in report:
        kind = few_shot_floors
    elif "encoder_steps" in report:
        kind = lifelong_floors
    elif "pools" in report:
        kind = em_floors
    else:
        raise SystemExit(f"{export / 'report.json'}: not a multitask study's report")
    payload, lines = kind(export, report, args.check)
    write_json_atomic(export / "floors.json", {**FLOORS_FORMAT, **payload})
    text = (f"# The strongest floors of `{export.name}` (issue 32 §1)\n\n"
            f"`python studies/multitask_floors.py {export.as_posix()}`\n\n"
            + "\n".join(lines).strip() + "\n")  # fmt: skip
    partial = export / "floors.md.partial"
    partial.write_text(text, encoding="utf-8")
    partial.replace(export / "floors.md")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
