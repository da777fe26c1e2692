"""The normalisation anchors: the random allowed-action policy, the oracle, the trivial policy."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from seqil.study.baselines import measure_anchors, score_outputs, study_anchors
from seqil.study.random_policy import RandomPolicy


def make_run(folder: Path, task_name: str, train_rows: int = 120) -> Path:
    """A run folder as `seqil train` leaves it, untrained (the anchors read only its task,
    data and tokenizer)."""
    from seqil.models import build_default_model
    from seqil.tasks import get_task

    task = get_task(task_name)
    train = task.load(split="train").select(range(train_rows))
    tokenizer = task.build_tokenizer(train)
    model = build_default_model(
        len(tokenizer), pad_id=tokenizer.pad_token_id, eos_id=tokenizer.eos_token_id
    )
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder / "tokenizer")
    config = {"task": task_name, "data": None, "max_train_examples": train_rows}
    if task_name == "descramble":
        config["bag_constrained"] = True
    (folder / "config.seqil.json").write_text(json.dumps(config), encoding="utf-8")
    return folder


def test_the_random_policy_draws_uniformly_from_the_allowed_actions() -> None:
    allowed = torch.zeros(4, 10, dtype=torch.bool)
    allowed[:, [2, 5, 7]] = True
    allowed[:, 1] = True  # EOS, allowed: a row may stop at any step

    def actions(source: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        return allowed[: source.shape[0]]

    policy = RandomPolicy(10, seed=0)
    counts = torch.zeros(10)
    for _ in range(200):
        for row in policy.greedy(torch.ones(4, 3, dtype=torch.long), torch.ones(4, 3),
                                 actions=actions, max_length=5, eos_id=1, pad_id=0):  # fmt: skip
            for token in row:
                counts[token] += 1
    assert set(torch.nonzero(counts).ravel().tolist()) == {2, 5, 7}
    shares = counts[[2, 5, 7]] / counts.sum()
    assert torch.all((shares - 1 / 3).abs() < 0.05), shares
    again = RandomPolicy(10, seed=0).greedy(
        torch.ones(4, 3, dtype=torch.long),
        torch.ones(4, 3),
        actions=actions,
        max_length=5,
        eos_id=1,
        pad_id=0,
    )
    first = RandomPolicy(10, seed=0).greedy(
        torch.ones(4, 3, dtype=torch.long),
        torch.ones(4, 3),
        actions=actions,
        max_length=5,
        eos_id=1,
        pad_id=0,
    )
    assert again == first  # seeded


def test_descrambling_anchors(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", "descramble")
    anchors = measure_anchors(run, split="test", max_examples=30, seeds=2)
    assert anchors["examples"] == 30 and len(anchors["random_seeds"]) == 2
    # The oracle's output is the encoded reference: token Kendall tau exactly 1.
    assert anchors["oracle"]["token_kendall_tau"] == 1.0
    random_tau = anchors["random"]["token_kendall_tau"]
    assert -0.3 < random_tau < 0.5  # a random order of the bag
    assert random_tau == pytest.approx(
        sum(s["token_kendall_tau"] for s in anchors["random_seeds"]) / 2
    )
    assert anchors["trivial"]["name"] == "source order copied"
    assert anchors["trivial"]["metrics"]["token_kendall_tau"] < 1.0


def test_ner_anchors(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", "ner")
    anchors = measure_anchors(run, split="test", max_examples=40, seeds=1)
    assert anchors["oracle"]["span_f1"] == pytest.approx(1.0)
    assert anchors["trivial"]["name"] == "all-O (majority tag)"
    assert anchors["trivial"]["metrics"]["span_f1"] == 0.0
    assert 0.0 <= anchors["random"]["span_f1"] < 0.5
    assert anchors["random"]["token_accuracy"] < anchors["oracle"]["token_accuracy"]


def test_random_extract() -> None:
    from seqil.study.baselines import random_extract

    sources = [list(range(10, 30)), [5, 6, 7], []]
    first = random_extract(sources, 6, seed=0)
    assert first == random_extract(sources, 6, seed=0)  # seeded
    assert first[1] == [5, 6, 7] and first[2] == []  # short sources whole
    assert len(first[0]) == 6 and first[0] == sorted(first[0])  # in source order
    assert set(first[0]) <= set(sources[0]) and first[0] != sources[0][:6]  # not lead-k


def test_summarisation_anchors_gate_on_the_random_extract(tmp_path: Path) -> None:
    """The trivial policy (BC's floor) is a random extract of the mean summary length;
    lead-k is measured beside it as the reference policy."""
    run = make_run(tmp_path / "run", "summarize", train_rows=40)
    anchors = measure_anchors(run, split="test", max_examples=12, seeds=1)
    assert anchors["trivial"]["name"].startswith("random extract (")
    assert anchors["reference"]["name"].startswith("lead-")
    k = int(anchors["reference"]["name"].split("-")[1].split()[0])
    assert f"({k} source words in order)" in anchors["trivial"]["name"]
    for policy in ("trivial", "reference"):
        assert 0.0 < anchors[policy]["metrics"]["rougeL"] < anchors["oracle"]["rougeL"]


def test_scoring_outputs_matches_the_evaluation(tmp_path: Path) -> None:
    """The oracle and trivial anchors are scored as the evaluation scores a policy."""
    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.study.baselines import load_test_split

    run = make_run(tmp_path / "run", "descramble")
    loaded = load_test_split(run, "test", 20)
    result = evaluate_exposure(
        RandomPolicy(loaded["vocab_size"], seed=3, start_id=loaded["tokenizer"].pad_token_id),
        loaded["task"], loaded["tokenizer"], loaded["encoded"], loaded["raw"], progress=False,
        vocab_size=loaded["vocab_size"],
    )  # fmt: skip
    again = score_outputs(loaded["task"], loaded["tokenizer"], loaded["raw"], result.outputs,
                          result.references)  # fmt: skip
    expected = {k: v for k, v in result.metrics["greedy"].items() if k != "oracle_loss"}
    assert again == pytest.approx(expected)


def test_anchors_are_measured_once(tmp_path: Path, monkeypatch) -> None:
    from seqil.study import baselines
    from seqil.study.config import parse_study
    from seqil.study.runner import SCORE_FILE, plan

    config = parse_study({"output_dir": str(tmp_path), "tasks": ["descramble"],
                          "learners": ["bc"], "seeds": [0, 1]})  # fmt: skip
    cells = plan(config, check=False)
    for cell in cells:
        cell.directory.mkdir(parents=True)
        (cell.directory / SCORE_FILE).write_text("{}", encoding="utf-8")
    calls = []

    def measure(run, **kwargs):
        calls.append(run)
        return {"examples": 1, "random": {"m": 0.0}, "oracle": {"m": 1.0}, "trivial": None}

    monkeypatch.setattr(baselines, "measure_anchors", measure)
    first = study_anchors(config, cells, log=lambda _: None)
    assert calls == [cells[0].directory] and set(first) == {"descramble"}
    assert study_anchors(config, cells, log=lambda _: None) == first
    assert len(calls) == 1  # cached in anchors.json
    changed = parse_study(
        {
            "output_dir": str(tmp_path),
            "tasks": ["descramble"],
            "learners": ["bc"],
            "seeds": [0, 1],
            "max_test_examples": 5,
        }
    )
    study_anchors(changed, cells, log=lambda _: None)
    assert len(calls) == 2  # another test split: measured again


def test_the_trivial_policy_by_origin_copies_each_origins_sources(tmp_path: Path) -> None:
    """On a pool of two descrambling experts, each origin's score is the copied source's,
    scored on that origin's rows alone by ``score_outputs``."""
    from types import SimpleNamespace

    from seqil.mdp.batching import strip_reference
    from seqil.study.baselines import trivial_by_origin
    from seqil.tasks import get_task
    from seqil.tasks.pooled import ORIGIN_COLUMN

    family = tmp_path / "pool.yaml"
    family.write_text(
        "name: p\ntasks:\n  - {name: long, task: descramble}\n"
        "  - {name: short, task: descramble, options: {max_source_length: 6}}\n"
    )
    task = get_task("pooled", family=str(family))
    raw = task.load(split="validation")
    tok = task.build_tokenizer(task.load(split="train"))
    encoded = task.encode(raw, tok)
    loaded = SimpleNamespace(task=task, tokenizer=tok, raw=raw, encoded=encoded)
    scores = trivial_by_origin(loaded, "token_kendall_tau")
    assert set(scores) == {"long", "short"}
    eos, pad = tok.eos_token_id, tok.pad_token_id
    for origin, value in scores.items():
        mine = [i for i, o in enumerate(raw[ORIGIN_COLUMN]) if o == origin]
        sources = [strip_reference(encoded[i]["input_ids"], eos, pad) for i in mine]
        references = [strip_reference(encoded[i]["labels"], eos, pad) for i in mine]
        expected = score_outputs(task, tok, raw.select(mine), sources, references)
        assert value == pytest.approx(expected["token_kendall_tau"])
    # A trivial policy is not the reference: the copied source is not the sentence.
    assert all(value < 1.0 for value in scores.values())


def test_the_strongest_floor_by_origin_fits_on_the_pool_or_on_each_origin(
    tmp_path: Path,
) -> None:
    """On a pool of two descrambling experts: fitted on the pooled training rows, each
    origin's score is the position sort fitted on every training target, applied to that
    origin's test sources; with ``per_origin`` the sort is fitted on that origin's training
    targets alone."""
    import random
    from types import SimpleNamespace

    from seqil.mdp.batching import strip_reference
    from seqil.study.baselines import PositionSort, strongest_by_origin
    from seqil.tasks import get_task
    from seqil.tasks.pooled import ORIGIN_COLUMN

    rng = random.Random(0)
    for name, words in (("a", "the cat sat on a mat by the door"),
                        ("b", "we ran fast to catch an early train home")):  # fmt: skip
        pool = words.split()
        lines = [" ".join(rng.sample(pool, rng.randint(3, 7))) for _ in range(40)]
        (tmp_path / f"{name}.txt").write_text("\n".join(lines) + "\n")
    family = tmp_path / "pool.yaml"
    options = "options: {dev_size: 8, test_size: 8}"
    family.write_text(
        f"name: p\ntasks:\n  - {{name: long, task: descramble, data: {tmp_path / 'a.txt'}, "
        f"{options}}}\n  - {{name: short, task: descramble, data: {tmp_path / 'b.txt'}, "
        f"{options}}}\n"
    )
    task = get_task("pooled", family=str(family))
    train = task.load(split="train")
    tok = task.build_tokenizer(train)
    raw = task.load(split="validation")
    encoded = task.encode(raw, tok)
    loaded = SimpleNamespace(task=task, tokenizer=tok, raw=raw, encoded=encoded)
    pooled = strongest_by_origin(loaded, train, "token_kendall_tau")
    own = strongest_by_origin(loaded, train, "token_kendall_tau", per_origin=True)
    assert set(pooled) == set(own) == {"long", "short"}
    eos, pad = tok.eos_token_id, tok.pad_token_id
    train_encoded = task.encode(train, tok)
    targets = [strip_reference(x, eos, pad) for x in train_encoded["labels"]]
    for origin in pooled:
        mine = [i for i, o in enumerate(raw[ORIGIN_COLUMN]) if o == origin]
        sources = [strip_reference(encoded[i]["input_ids"], eos, pad) for i in mine]
        references = [strip_reference(encoded[i]["labels"], eos, pad) for i in mine]
        for fit, scores in (("pool", pooled), ("own", own)):
            rows = [t for t, o in zip(targets, train[ORIGIN_COLUMN], strict=True)
                    if fit == "pool" or o == origin]  # fmt: skip
            sorter = PositionSort.fit(rows, tok.unk_token_id)
            expected = score_outputs(task, tok, raw.select(mine),
                                     [sorter.order(s) for s in sources], references)  # fmt: skip
            assert scores[origin]["score"] == pytest.approx(expected["token_kendall_tau"])
            assert scores[origin]["name"].startswith("position sort")
    # The short sentences' own fit knows fewer words than the pool's.
    assert own["short"]["fit"]["tokens"] < pooled["short"]["fit"]["tokens"]
