"""Task families: the family file, the task prefix, per-row routing of masks, the tokenizer."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from seqil.errors import SeqilError
from seqil.mdp.batching import pad_batch
from seqil.tasks import get_task
from seqil.tasks.family import (
    TASK_COLUMN,
    MultiTask,
    load_family,
    parse_family,
    prefix_token,
    task_probabilities,
)

REPO = Path(__file__).resolve().parents[2]
SMOKE = REPO / "tasks" / "multitask" / "families" / "smoke.yaml"


@pytest.fixture(scope="module")
def family() -> MultiTask:
    """The smoke family (two NER entity-type tasks and descrambling), its tokenizer built."""
    from datasets.utils.logging import disable_progress_bar

    disable_progress_bar()
    task = get_task("multitask", family=str(SMOKE))
    task.build_tokenizer(task.load(split="train"))
    return task


@pytest.fixture(scope="module")
def encoded(family: MultiTask):
    return family.encode(family.load(split="validation"))


@pytest.mark.parametrize("path", sorted((REPO / "tasks" / "multitask" / "families").glob("*.yaml")))
def test_every_family_file_validates(path: Path) -> None:
    loaded = load_family(path)
    assert loaded.members and loaded.path == str(path)
    assert len(set(loaded.names)) == len(loaded.names)


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"name": "a", "task": "parsing"}, r"tasks\[0\]\.task: expected one of"),
        ({"name": "a", "task": "multitask"}, r"tasks\[0\]\.task: expected one of"),
        ({"name": "A b", "task": "ner"}, r"tasks\[0\]\.name: expected \[a-z0-9_\]"),
        ({"name": "a", "task": "ner", "weight": 0}, r"tasks\[0\]\.weight: expected a number > 0"),
        ({"name": "a", "task": "ner", "wieght": 1}, r"tasks\[0\]: unknown field\(s\) \['wieght'\]"),
        ({"task": "ner"}, r"tasks\[0\]: missing field 'name'"),
        (
            {"name": "a", "task": "ner", "options": {"oracel": "x"}},
            r"tasks\[0\]\.options: .*oracel",
        ),
        (
            {"name": "a", "task": "ner", "max_train_examples": 0},
            r"tasks\[0\]\.max_train_examples: expected",
        ),
    ],
)
def test_bad_family_entries_name_the_file_and_field(entry: dict, message: str) -> None:
    with pytest.raises(SeqilError, match=r"f\.yaml: " + message):
        parse_family({"name": "f", "tasks": [entry]}, "f.yaml")


def test_bad_family_files(tmp_path: Path) -> None:
    with pytest.raises(SeqilError, match="no such family file"):
        load_family(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ntasks: []\n", encoding="utf-8")
    with pytest.raises(SeqilError, match=r"bad\.yaml: tasks: expected a list of tasks"):
        load_family(bad)
    bad.write_text("name: x\ntask:\n  - {name: a, task: ner}\n", encoding="utf-8")
    with pytest.raises(SeqilError, match=r"unknown field\(s\) \['task'\]"):
        load_family(bad)
    twice = {"name": "x", "tasks": [{"name": "a", "task": "ner"}, {"name": "a", "task": "ner"}]}
    with pytest.raises(SeqilError, match=r"\['a'\] appear more than once"):
        parse_family(twice)
    with pytest.raises(SeqilError, match="needs the family option"):
        get_task("multitask")


def test_load_concatenates_tasks_with_a_task_column(family: MultiTask) -> None:
    raw = family.load(split="validation")
    names = raw[TASK_COLUMN]
    assert set(names) == set(family.family.names)
    # Each task's rows are that task's own split, in order.
    for member, task in zip(family.members, family.tasks, strict=True):
        own = task.load(member.source, split="validation")
        rows = family.rows_of(raw, member.name)
        assert rows["source"] == own["source"] and rows["target"] == own["target"]
    head = family.head(raw, 3)
    assert [head[TASK_COLUMN].count(n) for n in family.family.names] == [3, 3, 3]
    with pytest.raises(SeqilError, match="named in its family file"):
        family.load("some/data", split="train")


def test_the_tokenizer_has_every_prefix_and_tag_as_one_id(family: MultiTask) -> None:
    tokenizer = family.tokenizer
    for name in family.family.names:
        ids = tokenizer(prefix_token(name), add_special_tokens=False)["input_ids"]
        assert len(ids) == 1 and ids[0] != tokenizer.unk_token_id
    for tag in ("O", "B-person", "I-person", "B-location", "I-location"):
        assert tokenizer.convert_tokens_to_ids(tag) != tokenizer.unk_token_id
    assert family.tokenizer_problem(tokenizer) is None


def test_encode_puts_the_prefix_first_and_keeps_the_order(family: MultiTask, encoded) -> None:
    raw = family.load(split="validation")
    assert encoded[TASK_COLUMN] == raw[TASK_COLUMN]
    prefix = dict(zip(family.family.names, family.prefix_ids(), strict=True))
    for member, task in zip(family.members, family.tasks, strict=True):
        rows = family.rows_of(encoded, member.name)
        alone = task.inner.encode(family.rows_of(raw, member.name), family.tokenizer)
        assert [r[0] for r in rows["input_ids"]] == [prefix[member.name]] * len(rows)
        assert [r[1:] for r in rows["input_ids"]] == alone["input_ids"]
        assert rows["labels"] == alone["labels"]
    assert family.row_tasks(encoded["input_ids"]) == [
        family.family.names.index(n) for n in encoded[TASK_COLUMN]
    ]


def _mixed_batch(family: MultiTask, encoded, per_task: int = 4) -> tuple[torch.Tensor, list[int]]:
    rows: list[int] = []
    names = encoded[TASK_COLUMN]
    for name in family.family.names:
        rows += [i for i, n in enumerate(names) if n == name][:per_task]
    rows = rows[::2] + rows[1::2]  # interleave the tasks
    pad = family.tokenizer.pad_token_id
    return pad_batch([encoded[i]["input_ids"] for i in rows], pad), rows


def test_a_tasks_mask_is_never_applied_to_another_tasks_example(family: MultiTask, encoded):
    """Every row of a mixed batch gets exactly its own task's mask, on its source without
    the prefix, at every step of its own reference; the NER tasks' tag sets differ, so a
    row given the other tagging task's mask would allow the wrong tags."""
    input_ids, rows = _mixed_batch(family, encoded)
    tokenizer, pad = family.tokenizer, family.tokenizer.pad_token_id
    index = family.route(input_ids)
    assert index.tolist() == family.row_tasks([encoded[i]["input_ids"] for i in rows])
    labels = pad_batch([encoded[i]["labels"] for i in rows], pad)
    for t in range(labels.shape[1]):
        prefix = labels[:, :t]
        mixed = family.action_mask(input_ids, prefix)
        for b in range(len(rows)):
            own = family.tasks[int(index[b])].inner
            source = torch.tensor([encoded[rows[b]]["input_ids"][1:]])
            expected = own.action_mask(source, prefix[b : b + 1], tokenizer, mixed.shape[1])
            assert torch.equal(mixed[b], expected[0]), (b, t)
        candidates = family.action_candidates(input_ids)
        assert torch.equal(family.candidate_mask(input_ids, prefix, candidates),
                           mixed.gather(1, candidates))  # fmt: skip
    person, location = family.tasks[0].inner, family.tasks[1].inner
    assert set(person.label_names) != set(location.label_names)
    # The task view refuses a row of another task instead of masking it.
    other = input_ids[index == 1]
    with pytest.raises(SeqilError, match="does not start with <task:ner_person>"):
        family.tasks[0].action_mask(other, other[:, :0])


def test_a_row_without_a_task_prefix_is_refused(family: MultiTask) -> None:
    with pytest.raises(SeqilError, match="no task prefix"):
        family.route(torch.tensor([[5, 6, 1]]))


def test_task_probabilities_by_hand() -> None:
    assert task_probabilities([100, 300], [1.0, 1.0]) == pytest.approx([0.25, 0.75])
    # T = 2: (100)^(1/2) = 10, (300 · 3)^(1/2) = 30.
    assert task_probabilities([100, 300], [1.0, 3.0], 2.0) == pytest.approx([0.25, 0.75])
    assert task_probabilities([100, 0], [1.0, 1.0]) == [1.0, 0.0]
    with pytest.raises(SeqilError, match="temperature must be > 0"):
        task_probabilities([1], [1.0], 0.0)
