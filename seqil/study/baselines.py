"""Normalisation anchors of a study: what a random policy and the oracle score on each task.

A study's scores are normalised per task (docs/design.md §11.1) so that tasks with different
metrics can be aggregated: 0 = a **random allowed-action policy** (uniform over the task's
allowed actions at every step, EOS included where allowed: a random tag per word, a random
order of the bag, random words), 1 = **the oracle** (the expert's output, which for every
task is the encoded reference, scored by the task's own metrics against the raw
references — so words lost to ``<unk>`` or truncation count against it, as they do against
every policy). Beside them a task's **trivial policy** (all-``O`` tagging, the source order
copied, a random extract of k source words in order, k the mean training summary length) is
measured for the "has BC learnt the task?" check, and for summarisation lead-k (the first k
source words) as the **reference policy** a user compares with, printed but not a gate.

All are measured on the study's test split with the tokenizer of one finished cell of the
task (every cell of a task trains the same tokenizer on the same data; the report flags a
cell whose tokenizer differs), through the same evaluation as the cells
(``seqil.evaluation.evaluate.evaluate_exposure`` for the random policy), and cached in
``OUT/anchors.json`` with what they depend on, so a rerun measures nothing twice.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from seqil.errors import SeqilError
from seqil.study.config import StudyConfig

ANCHORS_FILE = "anchors.json"
ANCHORS_FORMAT = "seqil.study_anchors"
ANCHORS_VERSION = 2  # 2: summarisation's trivial policy is the random extract


def anchor_key(task: str, fraction: float, shares_in_paths: bool) -> str:
    """``ner`` or ``ner/train-0.1``: one anchor set per task and share (the share changes the
    training split, hence the tokenizer the anchors are measured with)."""
    from seqil.study.runner import share_label

    return f"{task}/{share_label(fraction)}" if shares_in_paths else task


def study_anchors(
    config: StudyConfig, cells: Sequence[Any], *, log: Callable[[str], None] = print
) -> dict[str, dict[str, Any]]:
    """Anchors of every (task, share) with a finished cell, measured or read from the cache."""
    from seqil.runs import write_json_atomic
    from seqil.study.runner import tokenizer_digest

    path = Path(config.output_dir) / ANCHORS_FILE
    cached: dict[str, Any] = {}
    if path.is_file():
        try:
            payload = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            payload = {}
        if payload.get("format") == ANCHORS_FORMAT and payload.get("version") == ANCHORS_VERSION:
            cached = payload.get("anchors", {})
    anchors: dict[str, dict[str, Any]] = {}
    changed = False
    for fraction in config.train_fractions:
        for task in config.tasks:
            key = anchor_key(task.name, fraction, config.shares_in_paths)
            finished = [
                c for c in cells if c.task.name == task.name and c.fraction == fraction
                and c.finished
            ]  # fmt: skip
            if not finished:
                continue
            run = finished[0].directory
            signature = {
                "run_config": _run_signature(run),
                "split": config.test_split,
                "max_examples": config.max_test_examples,
                "anchor_seeds": config.anchor_seeds,
                "tokenizer_digest": tokenizer_digest(run),
            }
            if cached.get(key, {}).get("signature") == signature:
                anchors[key] = cached[key]
                if "strongest" not in anchors[key] and _has_tokenizer(run):
                    # Cached before the strongest floors existed: measure them alone.
                    log(f"measuring the strongest floor of {key} ...")
                    anchors[key] = {**anchors[key], "strongest": measure_floors(
                        run, split=config.test_split, max_examples=config.max_test_examples
                    )["strongest"]}  # fmt: skip
                    changed = True
                continue
            log(f"measuring the normalisation anchors of {key} (random, oracle, trivial) ...")
            started = time.perf_counter()
            measured = measure_anchors(
                run, split=config.test_split, max_examples=config.max_test_examples,
                seeds=config.anchor_seeds, threads=config.threads,
            )  # fmt: skip
            anchors[key] = {"signature": signature, "run": str(run), **measured,
                            "seconds": time.perf_counter() - started}  # fmt: skip
            changed = True
    if changed:
        write_json_atomic(
            path,
            {"format": ANCHORS_FORMAT, "version": ANCHORS_VERSION,
             "anchors": {**cached, **anchors}},
        )  # fmt: skip
    return anchors


def _has_tokenizer(run: Path) -> bool:
    """Whether ``run`` still holds its tokenizer (an exported study's records do not)."""
    return (run / "tokenizer").is_dir() or (run / "tokenizer.json").is_file()


def _run_signature(run: Path) -> dict[str, Any]:
    """What of a run's config decides its test split and tokenizer."""
    from seqil.runs import read_run_config

    saved = read_run_config(run)
    keys = ("task", "data", "dataset", "task_options", "bag_constrained", "max_train_examples",
            "tokenizer_kind", "vocab_size", "model")  # fmt: skip
    return {key: saved.get(key) for key in keys}


# ---------------------------------------------------------------------- measuring
def load_test_split(run_dir: str | Path, split: str, max_examples: int | None) -> dict[str, Any]:
    """The task, tokenizer and split of a run, loaded as ``run_evaluation`` loads them (the
    task options and data saved with the run; the first ``max_examples`` rows)."""
    from seqil.models import load_tokenizer
    from seqil.runs import read_run_config
    from seqil.tasks import get_task

    run_dir = Path(run_dir)
    saved = read_run_config(run_dir)
    if not saved.get("task"):
        raise SeqilError(f"{run_dir} is not a seqil run folder (no config.seqil.json)")
    raw_options = saved.get("task_options") or {}
    options = dict(json.loads(raw_options) if isinstance(raw_options, str) else raw_options)
    if saved["task"] == "descramble" and "bag_constrained" in saved:
        options.setdefault("bag_constrained", saved["bag_constrained"])
    task = get_task(saved["task"], **options)
    source: Any = saved.get("dataset")
    if saved.get("data"):
        parts = [p.strip() for p in str(saved["data"]).split(",") if p.strip()]
        source = parts if len(parts) > 1 else parts[0]
    raw = task.load(source, split=split)
    if max_examples is not None:
        raw = raw.select(range(min(max_examples, len(raw))))
    tokenizer_dir = run_dir / "tokenizer"
    tokenizer = load_tokenizer(str(tokenizer_dir if tokenizer_dir.is_dir() else run_dir))
    vocab = len(tokenizer)
    model_config = run_dir / "config.json"
    if model_config.is_file():
        vocab = int(json.loads(model_config.read_text(encoding="utf-8")).get("vocab_size", vocab))
    encoded = task.encode(raw, tokenizer)
    return {"task": task, "tokenizer": tokenizer, "raw": raw, "encoded": encoded,
            "source": source, "saved": saved, "vocab_size": vocab}  # fmt: skip


def measure_anchors(
    run_dir: str | Path,
    *,
    split: str = "test",
    max_examples: int | None = None,
    seeds: int = 3,
    threads: int | None = None,
    batch_size: int = 64,
) -> dict[str, Any]:
    """The random policy's metrics (mean over ``seeds`` seeds, and each seed's), the
    oracle's and the task's trivial policy's on a run's test split.

    Returns ``{"examples", "random": {metric: value}, "random_seeds": [...], "oracle": {...},
    "trivial": {"name", "metrics"} or None, "reference": the same or None, "strongest":
    the strongest floor (``strongest_floor``) or None}`` — the strongest floor gates "has
    BC learnt the task?", the trivial one is shown beside it, the reference policy (lead-k of
    the mean summary length) is printed too.
    """
    import datasets
    import torch

    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.mdp.batching import strip_reference
    from seqil.study.random_policy import RandomPolicy

    if threads:
        torch.set_num_threads(threads)
    datasets.disable_progress_bars()
    loaded = load_test_split(run_dir, split, max_examples)
    task, tokenizer, raw, encoded = (loaded[k] for k in ("task", "tokenizer", "raw", "encoded"))
    eos, pad = int(tokenizer.eos_token_id), int(tokenizer.pad_token_id)
    references = [strip_reference(x, eos, pad) for x in encoded["labels"]]
    sources = [strip_reference(x, eos, pad) for x in encoded["input_ids"]]

    per_seed = []
    for seed in range(seeds):
        policy = RandomPolicy(loaded["vocab_size"], seed=seed, start_id=pad)
        with torch.no_grad():
            result = evaluate_exposure(
                policy, task, tokenizer, encoded, raw, batch_size=batch_size,
                vocab_size=loaded["vocab_size"], progress=False,
            )  # fmt: skip
        per_seed.append(result.metrics["greedy"])
    random_mean = {
        key: float(np.mean([m[key] for m in per_seed]))
        for key in per_seed[0]
        if all(isinstance(m.get(key), (int, float)) for m in per_seed)
    }
    oracle = score_outputs(task, tokenizer, raw, references, references)
    policies: dict[str, dict[str, Any] | None] = {}
    for kind, table in (("trivial", TRIVIAL), ("reference", REFERENCES)):
        policies[kind] = None
        make = table.get(task.name)
        made = make(loaded, references, sources) if make is not None else None
        if made is not None:
            name, outputs = made
            policies[kind] = {
                "name": name,
                "metrics": score_outputs(task, tokenizer, raw, outputs, references),
            }
    strongest = split_floors(loaded, split=split)["strongest"]  # the split loaded above
    return {"examples": len(raw), "random": random_mean, "random_seeds": per_seed,
            "oracle": oracle, **policies, "strongest": strongest}  # fmt: skip


def score_outputs(
    task: Any,
    tokenizer: Any,
    raw: Any,
    outputs: Sequence[Sequence[int]],
    references: Sequence[Sequence[int]],
) -> dict[str, float]:
    """The task's metrics of token-id outputs, as the evaluation computes them for a policy:
    the decoded outputs against the raw references, and the token scores (mean) against the
    encoded references."""
    predictions = [task.decode(list(o), tokenizer) for o in outputs]
    metrics = {
        key: float(value)
        for key, value in task.compute_metrics(
            predictions, [list(r) for r in raw["references"]]
        ).items()
    }
    for name, values in task.token_scores([list(o) for o in outputs], references).items():
        metrics[name] = float(np.mean(values))
    return metrics


def trivial_by_origin(loaded: Any, metric: str) -> dict[str, float]:
    """The task's trivial policy (``TRIVIAL``: all-O tagging, the scrambled source copied, a
    random extract) on each origin's rows of a pooled split, scored by ``metric`` as
    ``score_outputs`` scores a policy. ``loaded``: a ``seqil.evaluation.RunSplit`` of a
    pooled run ({} when the task has no trivial policy)."""
    from seqil.mdp.batching import strip_reference
    from seqil.tasks.pooled import ORIGIN_COLUMN

    task, tokenizer, raw, encoded = loaded.task, loaded.tokenizer, loaded.raw, loaded.encoded
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    references = [strip_reference(x, eos, pad) for x in encoded["labels"]]
    sources = [strip_reference(x, eos, pad) for x in encoded["input_ids"]]
    made = TRIVIAL[task.kind]({"tokenizer": tokenizer}, references, sources)
    if made is None:
        return {}
    outputs = made[1]
    origins = list(raw[ORIGIN_COLUMN])
    out = {}
    for origin in dict.fromkeys(origins):
        mine = [i for i, o in enumerate(origins) if o == origin]
        scores = score_outputs(task, tokenizer, raw.select(mine), [outputs[i] for i in mine],
                               [references[i] for i in mine])  # fmt: skip
        out[origin] = float(scores[metric])
    return out


def strongest_by_origin(
    loaded: Any, train_raw: Any, metric: str, *, per_origin: bool = False
) -> dict[str, dict[str, Any]]:
    """The task's strongest floor (``strongest_floor``) on each origin's rows of a pooled
    split, scored by ``metric``: fitted on the whole pooled ``train_raw`` (what a policy
    trained on the pool sees), or with ``per_origin`` on that origin's training rows alone
    (what a policy told the origins sees). ``loaded``: a pooled task's split as in
    ``trivial_by_origin``; ``{origin: {"name", "score", "fit"}}`` ({} without a floor)."""
    from seqil.tasks.pooled import ORIGIN_COLUMN

    task, tokenizer, raw, encoded = loaded.task, loaded.tokenizer, loaded.raw, loaded.encoded
    origins, train_origins = list(raw[ORIGIN_COLUMN]), list(train_raw[ORIGIN_COLUMN])
    out: dict[str, dict[str, Any]] = {}
    for origin in dict.fromkeys(origins):
        mine = [i for i, o in enumerate(origins) if o == origin]
        train = train_raw
        if per_origin:
            train = train_raw.select([i for i, o in enumerate(train_origins) if o == origin])
        floor = strongest_floor(task, tokenizer, train, None, raw.select(mine),
                                encoded.select(mine), metric)  # fmt: skip
        if floor is None:
            return {}
        out[origin] = {"name": floor["name"], "score": float(floor["metrics"][metric]),
                       "fit": floor["fit"]}  # fmt: skip
    return out


# ---------------------------------------------------------------------- trivial policies
def _all_o(loaded: dict[str, Any], references: list, sources: list) -> tuple[str, list] | None:
    tokenizer = loaded["tokenizer"]
    if "O" not in tokenizer.get_vocab():
        return None
    o_id = int(tokenizer.convert_tokens_to_ids("O"))
    return "all-O (majority tag)", [[o_id] * len(r) for r in references]


def _copy_source(loaded: dict[str, Any], references: list, sources: list) -> tuple[str, list]:
    return "source order copied", [list(s) for s in sources]


def summary_length(loaded: dict[str, Any]) -> int:
    """k = the mean word count of the run's training summaries (the test split chooses
    nothing)."""
    task, saved = loaded["task"], loaded["saved"]
    train = task.load(loaded["source"], split="train")
    if saved.get("max_train_examples"):
        train = train.select(range(min(int(saved["max_train_examples"]), len(train))))
    return max(1, round(float(np.mean([len(refs[0].split()) for refs in train["references"]]))))


def random_extract(sources: Sequence[Sequence[int]], k: int, seed: int = 0) -> list[list[int]]:
    """k tokens of each source drawn uniformly without replacement, kept in source order
    (all of a source shorter than k): the summariser that has learnt nothing."""
    rng = np.random.default_rng(seed)
    out = []
    for source in sources:
        keep = np.sort(rng.choice(len(source), size=min(k, len(source)), replace=False))
        out.append([source[i] for i in keep.tolist()])
    return out


def _random_extract(loaded: dict[str, Any], references: list, sources: list) -> tuple[str, list]:
    k = summary_length(loaded)
    return f"random extract ({k} source words in order)", random_extract(sources, k)


def _lead(loaded: dict[str, Any], references: list, sources: list) -> tuple[str, list]:
    """The source's first k tokens: the extractive reference a user compares with."""
    k = summary_length(loaded)
    return f"lead-{k} (first {k} source words)", [list(s[:k]) for s in sources]


#: The trivial policy of each task, the floor BC must clear: (name, token-id outputs).
TRIVIAL: dict[str, Callable[[dict[str, Any], list, list], tuple[str, list] | None]] = {
    "ner": _all_o,
    "descramble": _copy_source,
    "summarize": _random_extract,
}
#: Policies printed beside the trivial one as a reference, not as a gate (DEVELOPERS.md →
#: Studies: lead-k for summarisation).
REFERENCES: dict[str, Callable[[dict[str, Any], list, list], tuple[str, list] | None]] = {
    "summarize": _lead,
}


def normalise(score: float, random: float, oracle: float) -> float:
    """(score − random) / (oracle − random): 0 = the random policy, 1 = the oracle."""
    span = oracle - random
    if not np.isfinite(span) or abs(span) < 1e-12:
        raise SeqilError(
            f"the oracle ({oracle:.4g}) and the random policy ({random:.4g}) score the same: "
            "this metric cannot be normalised on this task; choose another metric"
        )
    return (score - random) / span


# ---------------------------------------------------------------------- strongest floors
# The strongest policy that learns nothing beyond counting the training split (issue 32:
# BC below a lookup table has not learnt its task, whatever a comparison on it says). Each
# is fitted on the training split only and acts in the policy's own action space: tags, the
# encoded bag, the encoded source's first tokens.


@dataclass(frozen=True)
class LookupTagger:
    """NER's floor: each word gets its form's most frequent training tag, backing off to
    the lower-cased form, then ``O``; the sequence is then repaired to valid IOB2 by the
    tags' types: a run of adjacent words of one type is one entity (``B-X I-X …``). Ties go
    to the tag first in sorted order.

    The repair by runs is the stronger of the two readings of "repair" (WikiANN-en test,
    fitted on its 20,000 training sentences: span F1 0.185; keeping each looked-up ``B-``,
    which splits a multi-word name whose words were each seen first in a name, 0.160)."""

    by_form: dict[str, str]
    by_lower: dict[str, str]

    @classmethod
    def fit(cls, sources: Iterable[str], targets: Iterable[str]) -> LookupTagger:
        from collections import Counter, defaultdict

        forms: dict[str, Counter] = defaultdict(Counter)
        lowers: dict[str, Counter] = defaultdict(Counter)
        for source, target in zip(sources, targets, strict=True):
            words, tags = source.split(), target.split()
            if len(words) != len(tags):
                raise SeqilError(f"{len(words)} words but {len(tags)} tags in {source!r}")
            for word, tag in zip(words, tags, strict=True):
                forms[word][tag] += 1
                lowers[word.lower()][tag] += 1

        def best(counts: dict[str, Counter]) -> dict[str, str]:
            return {w: min(c, key=lambda t: (-c[t], t)) for w, c in counts.items()}

        return cls(best(forms), best(lowers))

    def tag(self, words: Sequence[str]) -> list[str]:
        out, previous = [], None
        for word in words:
            tag = self.by_form.get(word) or self.by_lower.get(word.lower()) or "O"
            kind = None if tag == "O" else tag.split("-", 1)[-1]
            out.append("O" if kind is None else ("I-" if kind == previous else "B-") + kind)
            previous = kind
        return out


@dataclass(frozen=True)
class PositionSort:
    """Descrambling's floor: each token of the bag goes by its mean relative position
    j / (n − 1) in the training targets (0.5 in a one-token target); tokens never seen in a
    training target (``<unk>`` among them) keep their source positions, and the seen ones
    fill the other positions in order of their means (source order among equal means)."""

    mean_position: dict[int, float]

    @classmethod
    def fit(cls, targets: Iterable[Sequence[int]], unk_id: int | None = None) -> PositionSort:
        from collections import defaultdict

        sums: dict[int, list[float]] = defaultdict(lambda: [0.0, 0.0])
        for target in targets:
            n = len(target)
            for j, token in enumerate(target):
                cell = sums[int(token)]
                cell[0] += j / (n - 1) if n > 1 else 0.5
                cell[1] += 1.0
        means = {t: s / c for t, (s, c) in sums.items() if t != unk_id}
        return cls(means)

    def order(self, source: Sequence[int]) -> list[int]:
        source = [int(t) for t in source]
        seen = [i for i, t in enumerate(source) if t in self.mean_position]
        ranked = sorted(seen, key=lambda i: (self.mean_position[source[i]], i))
        out = list(source)
        for slot, index in zip(seen, ranked, strict=True):
            out[slot] = source[index]
        return out


def lead(sources: Sequence[Sequence[int]], k: int) -> list[list[int]]:
    """lead-k, the one definition: the first k tokens of each encoded source (what a policy
    that copies the opening words can emit; a word outside the vocabulary is ``<unk>`` for
    it as for any policy)."""
    return [list(s[:k]) for s in sources]


#: The k that lead-k tries on the dev split (and the training summaries' mean length).
LEAD_GRID = (5, 10, 15, 20, 25, 30, 40, 50)


def strongest_floor(
    task: Any, tokenizer: Any, train_raw: Any, dev_raw: Any, raw: Any, encoded: Any, metric: str
) -> dict[str, Any] | None:
    """The task's strongest floor (above), fitted on ``train_raw`` (lead-k's k chosen on
    ``dev_raw`` by ``metric``), scored on ``raw`` / ``encoded`` as ``score_outputs`` scores
    a policy. ``{"name", "metrics", "fit"}``, or None for a task without one."""
    from seqil.mdp.batching import strip_reference

    kind = getattr(task, "kind", task.name)
    eos, pad = int(tokenizer.eos_token_id), int(tokenizer.pad_token_id)

    def ids(column: Any) -> list[list[int]]:
        return [strip_reference(x, eos, pad) for x in column]

    references, sources = ids(encoded["labels"]), ids(encoded["input_ids"])
    if kind == "ner":
        tagger = LookupTagger.fit(train_raw["source"], train_raw["target"])
        outputs = []
        for source, reference in zip(raw["source"], references, strict=True):
            tags = tagger.tag(source.split()[: len(reference)])  # the words the policy sees
            outputs.append([int(t) for t in tokenizer.convert_tokens_to_ids(tags)])
        name, fit = (
            "lookup tagger (most frequent training tag per word)",
            {"forms": len(tagger.by_form)},
        )
    elif kind == "descramble":
        train = task.encode(train_raw, tokenizer)
        sorter = PositionSort.fit(ids(train["labels"]), tokenizer.unk_token_id)
        outputs = [sorter.order(s) for s in sources]
        name, fit = (
            "position sort (mean relative training position)",
            {"tokens": len(sorter.mean_position)},
        )
    elif kind == "summarize":
        dev = task.encode(dev_raw, tokenizer)
        dev_refs, dev_sources = ids(dev["labels"]), ids(dev["input_ids"])
        mean_length = max(1, round(float(np.mean([len(r[0].split()) for r in
                                                   train_raw["references"]]))))  # fmt: skip
        grid = sorted({*LEAD_GRID, mean_length})
        on_dev = {
            k: score_outputs(task, tokenizer, dev_raw, lead(dev_sources, k), dev_refs)[metric]
            for k in grid
        }
        k = max(grid, key=lambda g: (on_dev[g], -g))
        outputs = lead(sources, k)
        name, fit = (
            f"lead-{k} (first {k} source tokens; k chosen on dev)",
            {"k": k, "dev": {str(g): float(v) for g, v in on_dev.items()}},
        )
    else:
        return None
    return {"name": name, "metrics": score_outputs(task, tokenizer, raw, outputs, references),
            "fit": fit}  # fmt: skip


def measure_floors(
    run_dir: str | Path, *, split: str = "test", max_examples: int | None = None
) -> dict[str, Any]:
    """A run's floors on ``split`` (``load_test_split``'s rows), by :func:`split_floors`."""
    return split_floors(load_test_split(run_dir, split, max_examples), split=split)


def split_floors(loaded: dict[str, Any], *, split: str = "test") -> dict[str, Any]:
    """The floors on a loaded split (``load_test_split``'s dict: task, tokenizer, raw,
    encoded, saved, source): the strongest (``strongest_floor``, fitted on the run's own
    training split, ``max_train_examples`` included; dev only for lead-k's k) and the weak
    trivial one (``TRIVIAL``), each ``{"name", "metrics"}`` or None, and ``metric``."""
    from seqil.mdp.batching import strip_reference

    task, tokenizer, raw, encoded = (loaded[k] for k in ("task", "tokenizer", "raw", "encoded"))
    train = task.load(loaded["source"], split="train")
    if loaded["saved"].get("max_train_examples"):
        train = task.head(train, int(loaded["saved"]["max_train_examples"]))
    dev = task.load(loaded["source"], split="validation") if task.name == "summarize" else None
    metric = HEADLINE.get(task.name, task.metric_names[0])
    strongest = strongest_floor(task, tokenizer, train, dev, raw, encoded, metric)
    eos, pad = int(tokenizer.eos_token_id), int(tokenizer.pad_token_id)
    references = [strip_reference(x, eos, pad) for x in encoded["labels"]]
    sources = [strip_reference(x, eos, pad) for x in encoded["input_ids"]]
    made = TRIVIAL[task.name](loaded, references, sources) if task.name in TRIVIAL else None
    trivial = None
    if made is not None:
        trivial = {"name": made[0],
                   "metrics": score_outputs(task, tokenizer, raw, made[1], references)}  # fmt: skip
    return {"metric": metric, "split": split, "examples": len(raw), "strongest": strongest,
            "trivial": trivial}  # fmt: skip


#: The metric each task's floors are judged by (the studies' headline metrics).
HEADLINE = {"ner": "span_f1", "descramble": "token_kendall_tau", "summarize": "rougeL"}
