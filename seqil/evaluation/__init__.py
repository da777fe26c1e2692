"""Exposure-bias evaluation: how much worse a policy does on its own prefixes (docs/design.md §5).

- :mod:`seqil.evaluation.exposure`: the figures as pure functions of per-state errors;
- :mod:`seqil.evaluation.evaluate`: the batched teacher-forced / free-running / beam passes;
- :mod:`seqil.evaluation.report`: ``report.json`` / ``report.md`` / PNG plots;
- :mod:`seqil.evaluation.policies`: the policy interface (a model, or one written by hand);
- :func:`run_evaluation`: all of it for a saved model folder (what ``seqil evaluate`` runs).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from seqil.errors import SeqilError
from seqil.runs import LIFELONG_FILE, MIXTURE_FILE
from seqil.tasks.family import MultiTask
from seqil.tasks.pooled import ORIGIN_COLUMN

__all__ = [
    "LATTICE_DECODE",
    "RunSplit",
    "lattice_policy_outputs",
    "load_policy",
    "load_run_split",
    "run_evaluation",
]


def load_policy(model_dir: str, *, trust_remote_code: bool = False) -> tuple[Any, Any]:
    """(model, tokenizer) from a seqil run folder, a ``save_pretrained`` folder or a hub name."""
    from seqil.models import load_model, load_tokenizer

    tokenizer_dir = Path(model_dir) / "tokenizer"
    tokenizer = load_tokenizer(
        str(tokenizer_dir if tokenizer_dir.is_dir() else model_dir),
        trust_remote_code=trust_remote_code,
    )
    model = load_model(model_dir, trust_remote_code=trust_remote_code).eval()
    return model, tokenizer


def _check_model_path(model: str, task: str | None) -> None:
    """Say what ``model`` is when it cannot be evaluated: a missing folder, a file, or the
    report folder ``seqil evaluate --output`` writes (not a run)."""
    path = Path(model).expanduser()
    if not path.exists():
        # "name" or "org/name" may be a hub model (which needs --task); a path that starts
        # in a folder that is here, or with . / ~, is a missing local folder.
        parts = model.split("/")
        hub_like = not model.startswith((".", "/", "~")) and len(parts) <= 2
        hub_like = hub_like and not (len(parts) == 2 and Path(parts[0]).is_dir())
        if task is None or not hub_like:
            hint = " (a hub model name also needs --task)" if hub_like else ""
            raise SeqilError(f"no such directory: {model}{hint}")
        return
    if not path.is_dir():
        raise SeqilError(f"{model} is a file: pass a run folder, a saved model or a hub name")
    if (path / "report.json").is_file() and not (path / "config.json").is_file():
        try:
            evaluated = json.loads((path / "report.json").read_text(encoding="utf-8"))["model"]
        except (OSError, ValueError, KeyError, TypeError):
            evaluated = None
        hint = f" (it evaluated {evaluated}: pass that folder)" if evaluated else ""
        raise SeqilError(f"{model} is an evaluation report, not a run{hint}")


@dataclass(frozen=True)
class RunSplit:
    """A saved policy with the split it is evaluated on (``load_run_split``)."""

    task: Any
    task_name: str
    options: dict[str, Any]
    raw: Any
    encoded: Any
    model: Any
    tokenizer: Any
    data: str | None
    dataset: str | None


def load_run_split(
    model: str,
    *,
    task: str | None = None,
    data: str | None = None,
    dataset: str | None = None,
    split: str = "test",
    max_examples: int | None = None,
    task_options: dict[str, Any] | None = None,
    trust_remote_code: bool = False,
    beams: Sequence[int] = (1,),
) -> RunSplit:
    """The policy of a run folder (or a saved / hub model with ``task``), and a split of its
    task's data — the task, options and data saved with the run unless given — raw and
    encoded with the policy's tokenizer, the first ``max_examples`` rows."""
    from seqil.runs import read_run_config
    from seqil.tasks import get_task

    _check_model_path(model, task)
    saved = read_run_config(model)
    task_name = task or saved.get("task")
    if not task_name:
        raise SeqilError(
            f"{model} is not a seqil run folder (no config.seqil.json): pass --task to "
            "evaluate a plain saved or hub model"
        )
    options: dict[str, Any] = {}
    if task_name == saved.get("task"):
        raw_options = saved.get("task_options") or {}
        options.update(json.loads(raw_options) if isinstance(raw_options, str) else raw_options)
        if task_name == "descramble" and "bag_constrained" in saved:
            options.setdefault("bag_constrained", saved["bag_constrained"])
    options.update(task_options or {})
    if data is None and dataset is None and task_name == saved.get("task"):
        data, dataset = saved.get("data"), saved.get("dataset")
    source: Any = None
    if data:
        parts = [p.strip() for p in str(data).split(",") if p.strip()]
        source = parts if len(parts) > 1 else parts[0]
    elif dataset:
        source = dataset
    the_task = get_task(task_name, **options)
    if max_examples is not None and max_examples < 1:
        raise SeqilError(f"--max-examples must be >= 1, got {max_examples}")
    raw = the_task.load(source, split=split)
    if max_examples is not None:
        raw = the_task.head(raw, max_examples)  # a family: the first N of each task

    policy_model, tokenizer = load_policy(model, trust_remote_code=trust_remote_code)
    widths = sorted(set(int(b) for b in beams))
    if widths and widths[-1] > 1 and not getattr(policy_model, "supports_beam_search", True):
        # Before any pass: a greedy decode of the whole split would be wasted otherwise.
        raise SeqilError(
            f"{model} holds a {type(policy_model).__name__}, which has no beam search: "
            f"evaluate it with --beams 1 (asked for {','.join(map(str, widths))})"
        )
    problem = the_task.tokenizer_problem(tokenizer)
    if problem:
        trained = saved.get("task")
        why = f": it was trained for task {trained!r}" if trained and trained != task_name else ""
        raise SeqilError(f"the tokenizer of {model} {problem}{why}")
    encoded = the_task.encode(raw, tokenizer)
    return RunSplit(the_task, task_name, options, raw, encoded, policy_model, tokenizer,
                    data, dataset)  # fmt: skip


#: The report's name for a MaxEnt IRL run's lattice policy (the CRF of its reward, Viterbi).
LATTICE_DECODE = "lattice_viterbi"


def lattice_policy_outputs(
    run: str, policy_model: Any, task: Any, tokenizer: Any, encoded: Any, batch_size: int = 64
) -> dict[str, list[list[int]]]:
    """{``lattice_viterbi``: outputs} when ``run`` is a run folder whose reward model is an
    exact MaxEnt IRL lattice reward (its CRF decoded beside the seq2seq policy, design
    §4.13); {} for every other run or model."""
    from seqil.models.crf_tagger import decode_all, load_crf_tagger
    from seqil.runs import REWARD_MODEL_FILE

    path = Path(run) / REWARD_MODEL_FILE
    if not path.is_file():
        return {}
    lattice = task.lattice(tokenizer)
    if lattice is None:
        return {}
    vocab = int(policy_model.config.vocab_size)
    tagger = load_crf_tagger(path, policy_model, lattice, vocab)
    if tagger is None:
        return {}
    tagger.to(next(policy_model.parameters()).device)
    return {LATTICE_DECODE: decode_all(tagger, encoded, int(tokenizer.pad_token_id), batch_size)}


def run_evaluation(
    model: str,
    *,
    task: str | None = None,
    data: str | None = None,
    dataset: str | None = None,
    split: str = "test",
    beams: Sequence[int] = (1,),
    max_examples: int | None = None,
    output: str | None = None,
    teacher: str | None = None,
    task_options: dict[str, Any] | None = None,
    batch_size: int = 64,
    min_count: int = 10,
    trust_remote_code: bool = False,
    progress: bool = True,
    floors: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate a saved policy on a split and (with ``output``) write the report folder.

    ``floors`` (``seqil.study.baselines.measure_floors`` of the same run and rows, which
    ``seqil evaluate --floors`` computes) is kept in the report and shown first in its
    Markdown: the strongest policy that learns nothing, beside the trivial one.

    The task, its options and the data default to those saved with a seqil run
    (``config.seqil.json``), so ``run_evaluation("runs/dagger")`` evaluates a run on the
    test split of the data it was trained on. Returns the report dict.
    """
    import torch

    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.evaluation.policies import ModelPolicy
    from seqil.evaluation.report import build_report, write_report
    from seqil.runs import check_report_folder

    if output:
        check_report_folder(output)  # before any work: a run's own files are never replaced
    started = time.perf_counter()
    if (Path(model) / LIFELONG_FILE).is_file():
        return _evaluate_lifelong(
            model, task=task, data=data, dataset=dataset, split=split,
            max_examples=max_examples, output=output, task_options=task_options,
            started=started,
        )  # fmt: skip
    if (Path(model) / MIXTURE_FILE).is_file():
        return _evaluate_mixture(
            model, task=task, data=data, dataset=dataset, split=split, beams=beams,
            max_examples=max_examples, output=output, task_options=task_options,
            batch_size=batch_size, min_count=min_count, progress=progress, started=started,
        )  # fmt: skip
    loaded = load_run_split(
        model, task=task, data=data, dataset=dataset, split=split, max_examples=max_examples,
        task_options=task_options, trust_remote_code=trust_remote_code, beams=beams,
    )  # fmt: skip
    the_task, task_name, options = loaded.task, loaded.task_name, loaded.options
    raw, encoded = loaded.raw, loaded.encoded
    policy_model, tokenizer = loaded.model, loaded.tokenizer
    data, dataset = loaded.data, loaded.dataset
    vocab = int(policy_model.config.vocab_size)
    teacher_policy = None
    if teacher is not None:
        teacher_model, teacher_tokenizer = load_policy(teacher, trust_remote_code=trust_remote_code)
        if teacher_tokenizer.get_vocab() != tokenizer.get_vocab():
            raise SeqilError(f"the teacher {teacher} uses another tokenizer than {model}")
        teacher_policy = ModelPolicy(teacher_model, tokenizer.pad_token_id)
    if isinstance(the_task, MultiTask):
        return _evaluate_family(
            loaded, model, split=split, beams=beams, teacher=teacher_policy,
            batch_size=batch_size, min_count=min_count, output=output, progress=progress,
            started=started, teacher_name=teacher,
        )  # fmt: skip
    with torch.no_grad():
        others = lattice_policy_outputs(model, policy_model, the_task, tokenizer, encoded,
                                        batch_size=batch_size)  # fmt: skip
        result = evaluate_exposure(
            ModelPolicy(policy_model, tokenizer.pad_token_id),
            the_task,
            tokenizer,
            encoded,
            raw,
            beams=beams,
            teacher=teacher_policy,
            batch_size=batch_size,
            vocab_size=vocab,
            progress=progress,
            other_outputs=others,
        )
    meta = {
        "model": str(model),
        "task": task_name,
        "task_options": options,
        "split": split,
        "data": data or dataset,
        "teacher": teacher,
        "beams": sorted(set(int(b) for b in beams)),
    }
    report = build_report(
        result, meta=meta, min_count=min_count,
        bag_task=getattr(the_task, "kind", task_name) == "descramble",  # a pool: its experts'
    )  # fmt: skip
    origins = per_origin_metrics(the_task, tokenizer, raw, result.outputs, result.references)
    if origins is not None:
        report["per_origin"] = origins  # a pooled task's split: each hidden expert apart
    if floors is not None:
        report["floors"] = floors
    report["seconds"] = time.perf_counter() - started
    if output:
        write_report(report, result.records, output)
    return report


def per_origin_metrics(
    task: Any,
    tokenizer: Any,
    raw: Any,
    outputs: Sequence[Sequence[int]],
    encoded_references: Sequence[Sequence[int]],
) -> dict[str, dict[str, Any]] | None:
    """The greedy outputs' task metrics and token scores (against the encoded references)
    on each origin's rows of a pooled split (None for a split without the hidden ``origin``
    column), origins in their first-seen order."""
    if ORIGIN_COLUMN not in raw.column_names:
        return None
    origins = list(raw[ORIGIN_COLUMN])
    predictions = [task.decode(o, tokenizer) for o in outputs]
    references = [list(r) for r in raw["references"]]
    out: dict[str, dict[str, Any]] = {}
    for origin in dict.fromkeys(origins):
        mine = [i for i, o in enumerate(origins) if o == origin]
        scores = dict(task.compute_metrics([predictions[i] for i in mine],
                                           [references[i] for i in mine]))  # fmt: skip
        tokens = task.token_scores([outputs[i] for i in mine],
                                   [encoded_references[i] for i in mine])  # fmt: skip
        scores.update({name: sum(v) / max(len(v), 1) for name, v in tokens.items()})
        out[origin] = {"examples": len(mine), **{k: float(v) for k, v in scores.items()}}
    return out


def _evaluate_mixture(
    model: str, *, split: str, beams: Sequence[int], output: str | None, batch_size: int,
    min_count: int, progress: bool, started: float, **load: Any,
) -> dict[str, Any]:  # fmt: skip
    """An ``em_mixture`` run: every input routed by the run's rule (the cluster most sure
    of its own greedy output), the routed mixture evaluated as one policy (one report), with
    the routes and — where the split keeps its hidden origin — their agreement with it and
    each origin's metrics beside it."""
    import torch

    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.evaluation.policies import MixturePolicy
    from seqil.evaluation.report import build_report, write_report
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.mixture import route_by_confidence
    from seqil.metrics.clustering import cluster_agreement

    mixture = json.loads((Path(model) / MIXTURE_FILE).read_text(encoding="utf-8"))
    folders = [str(Path(model) / d) for d in mixture.get("cluster_dirs", [])]
    if not folders:
        raise SeqilError(f"{Path(model) / MIXTURE_FILE}: no cluster_dirs")
    loaded = load_run_split(folders[0], beams=beams, **load)
    models = [loaded.model] + [load_policy(f)[0] for f in folders[1:]]
    the_task, tokenizer, raw, encoded = loaded.task, loaded.tokenizer, loaded.raw, loaded.encoded
    pad, eos = int(tokenizer.pad_token_id), int(tokenizer.eos_token_id)
    vocab = int(loaded.model.config.vocab_size)
    with torch.no_grad():
        routes, _, _ = route_by_confidence(
            models, TaskActions(the_task, tokenizer, vocab), encoded,
            max_length=the_task.max_target_length, eos_id=eos, pad_id=pad,
            batch_size=batch_size, progress=progress,
        )  # fmt: skip
        keys = {tuple(t for t in row if t != pad): r
                for row, r in zip(encoded["input_ids"], routes, strict=True)}  # fmt: skip
        result = evaluate_exposure(
            MixturePolicy(models, keys, pad), the_task, tokenizer, encoded, raw, beams=beams,
            batch_size=batch_size, vocab_size=vocab, progress=progress,
        )  # fmt: skip
    for record, route in zip(result.records, routes, strict=True):
        record["cluster"] = route
    block: dict[str, Any] = {
        "clusters": len(models), "priors": mixture.get("priors"),
        "routing": mixture.get("routing"),
        "routed": [sum(r == j for r in routes) for j in range(len(models))],
    }  # fmt: skip
    if ORIGIN_COLUMN in raw.column_names:
        origins = list(raw[ORIGIN_COLUMN])
        block["routing_agreement"] = cluster_agreement(routes, origins)
        block["per_origin"] = per_origin_metrics(
            the_task, tokenizer, raw, result.outputs, result.references
        )
        for origin, row in block["per_origin"].items():
            mine = [r for r, o in zip(routes, origins, strict=True) if o == origin]
            row["routed"] = [mine.count(j) for j in range(len(models))]
    meta = {
        "model": str(model), "task": loaded.task_name, "task_options": loaded.options,
        "split": split, "data": loaded.data or loaded.dataset, "teacher": None,
        "beams": sorted(set(int(b) for b in beams)),
    }  # fmt: skip
    report = build_report(result, meta=meta, min_count=min_count,
                          bag_task=getattr(the_task, "kind", None) == "descramble")  # fmt: skip
    report["mixture"] = block
    report["seconds"] = time.perf_counter() - started
    if output:
        write_report(report, result.records, output)
    return report


def load_lifelong_split(model: str, *, split: str, **load: Any) -> tuple[dict, dict, Any]:
    """(the run's lifelong record, each task's final θ, the tasks of ``split`` over the run's
    frozen policy: on the union lattice, or — the sampled form — as feature counts with the
    candidates drawn as training drew its evaluation split's) of an ``elirl`` run folder."""
    from seqil.mdp.lifelong import (
        LifelongTasks,
        SampledTasks,
        final_thetas,
        split_counts,
        split_rows,
    )

    record, thetas = final_thetas(model)
    loaded = load_run_split(model, split=split, **load)
    task, tokenizer = loaded.task, loaded.tokenizer
    if record.get("form", "lattice") == "sampled":
        from seqil.models.features import StateFeatures

        features = StateFeatures(loaded.model, int(tokenizer.pad_token_id))
        counts, references = split_counts(task, tokenizer, loaded.model, features, loaded.raw,
                                          loaded.encoded, samples=int(record["candidates"]),
                                          seed=int(record["candidate_seed"]))  # fmt: skip
        tasks = SampledTasks(list(task.origins), counts, counts, references, task, tokenizer,
                             record["metric"])  # fmt: skip
        return record, thetas, tasks
    rows, references, own = split_rows(task, tokenizer, loaded.model, loaded.raw, loaded.encoded)
    lattice = task.lattice(tokenizer)
    tasks = LifelongTasks(list(task.origins), rows, rows, own, references, tuple(lattice.tag_ids),
                          lattice.pair_allowed, task, tokenizer, record["metric"])  # fmt: skip
    return record, thetas, tasks


def _evaluate_lifelong(
    model: str, *, split: str, output: str | None, started: float, **load: Any
) -> dict[str, Any]:
    """An ``elirl`` run (or one of its comparisons): every task decoded on ``split`` by the
    reward it ends with (ELIRL: L s^(t)), over the run's frozen encoder, the task's own tags."""
    from seqil.evaluation.report import LIFELONG_REPORT_FORMAT, to_markdown
    from seqil.runs import write_json_atomic

    record, thetas, tasks = load_lifelong_split(model, split=split, **load)
    per_task: dict[str, dict[str, Any]] = {}
    for name in record["order"]:
        scores = tasks.score(thetas[name], name)
        per_task[name] = {"examples": len(tasks.references[name]), **scores}
    names = list(next(iter(per_task.values())).keys())
    mean = {k: sum(float(r[k]) for r in per_task.values()) / len(per_task) for k in names}
    report = {
        "format": LIFELONG_REPORT_FORMAT, "model": str(model), "method": record["method"],
        "form": record.get("form", "lattice"),
        "split": split, "metric": record["metric"], "order": record["order"],
        "tasks": per_task, "mean": mean, "training": {
            k: record[k] for k in ("results", "baseline", "average_after", "bwt", "fwt")},
        "seconds": time.perf_counter() - started,
    }  # fmt: skip
    if output:
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md.tmp").write_text(to_markdown(report), encoding="utf-8")
        (out / "report.md.tmp").replace(out / "report.md")
        write_json_atomic(out / "report.json", report)
    return report


def _evaluate_family(
    loaded: RunSplit,
    model: str,
    *,
    split: str,
    beams: Sequence[int],
    teacher: Any,
    batch_size: int,
    min_count: int,
    output: str | None,
    progress: bool,
    started: float,
    teacher_name: str | None,
) -> dict[str, Any]:
    """A multitask run: one exposure-bias report per task (each task's rows, its own
    mask, oracle and metrics; under ``output/<task>/``) and the family report over them
    (``output/report.json`` with every task's report and the summary table)."""
    import torch

    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.evaluation.policies import ModelPolicy
    from seqil.evaluation.report import (
        FAMILY_REPORT_FORMAT,
        REPORT_VERSION,
        build_report,
        family_summary,
        write_family_report,
        write_report,
    )

    family = loaded.task
    policy = ModelPolicy(loaded.model, loaded.tokenizer.pad_token_id)
    vocab = int(loaded.model.config.vocab_size)
    reports: dict[str, Any] = {}
    for member in family.members:
        task = family.member_task(member.name)
        raw = family.rows_of(loaded.raw, member.name)
        encoded = family.rows_of(loaded.encoded, member.name)
        if len(raw) == 0:
            raise SeqilError(f"task {member.name!r} has no {split!r} examples to evaluate")
        with torch.no_grad():
            result = evaluate_exposure(
                policy, task, loaded.tokenizer, encoded, raw, beams=beams, teacher=teacher,
                batch_size=batch_size, vocab_size=vocab, progress=progress,
            )  # fmt: skip
        meta = {
            "model": str(model), "task": member.name, "seqil_task": member.task,
            "task_options": dict(member.options), "split": split, "data": member.data,
            "teacher": teacher_name, "beams": sorted(set(int(b) for b in beams)),
            "headline_metric": member.metric,
        }  # fmt: skip
        report = build_report(
            result, meta=meta, min_count=min_count, bag_task=member.task == "descramble"
        )
        reports[member.name] = report
        if output:
            write_report(report, result.records, Path(output) / member.name)
    family_report = {
        "format": FAMILY_REPORT_FORMAT,
        "version": REPORT_VERSION,
        "model": str(model),
        "task": family.name,
        "family": family.family.as_dict(),
        "split": split,
        "beams": sorted(set(int(b) for b in beams)),
        "tasks": reports,
        "summary": family_summary(reports),
        "seconds": time.perf_counter() - started,
    }
    if output:
        write_family_report(family_report, output)
    return family_report
