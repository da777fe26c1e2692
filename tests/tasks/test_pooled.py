"""The pooled task: several experts of one task as one task whose rows hide their origin."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from seqil.errors import SeqilError
from seqil.mdp.batching import pad_batch
from seqil.tasks import get_task
from seqil.tasks.pooled import ORIGIN_COLUMN, PooledTask, origins_of

REPO = Path(__file__).resolve().parents[2]
POOL = REPO / "tasks" / "multitask" / "families" / "pool_smoke.yaml"
SHARED = REPO.parent / "shared" / "data"


@pytest.fixture(scope="module")
def pool() -> PooledTask:
    from datasets.utils.logging import disable_progress_bar

    disable_progress_bar()
    task = get_task("pooled", family=str(POOL))
    task.build_tokenizer(task.load(split="train"))
    return task


def test_rows_keep_their_expert_and_each_experts_own_annotation(pool: PooledTask) -> None:
    train = pool.load(split="train")
    assert pool.origins == ["persons", "locations"]
    assert list(dict.fromkeys(train[ORIGIN_COLUMN])) == ["persons", "locations"]
    persons = pool.rows_of(train, "persons")
    locations = pool.rows_of(train, "locations")
    assert persons["source"] == locations["source"]  # two annotators of the same sentences
    assert all("location" not in t for t in persons["target"])
    assert all("person" not in t for t in locations["target"])
    assert any("B-person" in t for t in persons["target"])
    assert any("B-location" in t for t in locations["target"])
    alone = get_task("ner", entity_types=["person"]).load(split="train")
    assert persons["target"] == alone["target"]  # loaded by the expert's own task
    assert [len(pool.rows_of(pool.head(train, 5), o)) for o in pool.origins] == [5, 5]


def test_one_action_space_with_every_experts_tags(pool: PooledTask) -> None:
    assert pool.label_names == ["O", "B-person", "I-person", "B-location", "I-location"]
    assert pool.tokenizer_problem(pool.tokenizer) is None
    encoded = pool.encode(pool.load(split="validation"))
    assert ORIGIN_COLUMN in encoded.column_names
    source = pad_batch(encoded["input_ids"][:4], pool.tokenizer.pad_token_id)
    prefix = torch.zeros(4, 0, dtype=torch.long)
    allowed = pool.action_mask(source, prefix)
    tags = [pool.tokenizer.convert_tokens_to_ids(t) for t in pool.label_names]
    assert allowed[:, tags].all()  # no row is told its expert: every expert's tag is allowed
    assert int(allowed.sum()) == 4 * len(tags)
    # The sources are the sentences alone (no task prefix to read the expert from).
    first = pool.load(split="validation")[0]["source"]
    assert pool.tokenizer.decode(encoded[0]["input_ids"][:-1]) == first


def test_mixed_kinds_and_data_options_are_refused(tmp_path: Path) -> None:
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("name: m\ntasks:\n  - {name: a, task: ner}\n  - {name: b, task: descramble}\n")
    with pytest.raises(SeqilError, match="one task"):
        get_task("pooled", family=str(mixed))
    with pytest.raises(SeqilError, match="family option"):
        get_task("pooled")
    with pytest.raises(SeqilError, match="named in its family file"):
        get_task("pooled", family=str(POOL)).load("some/file.conll")


def test_origins_of_a_split_without_them_is_a_clear_error() -> None:
    plain = get_task("ner").load(split="validation")
    with pytest.raises(SeqilError, match="not a pooled task's split"):
        origins_of(plain)


@pytest.mark.skipif(not (SHARED / "wnut17").is_dir(), reason="needs ../shared/data")
def test_wikiann_and_wnut17_pool_has_both_schemes() -> None:
    task = get_task("pooled", family=str(REPO / "tasks/multitask/families/pool_ner.yaml"))
    train = task.load(split="train")
    assert {o: len(task.rows_of(train, o)) for o in task.origins} == {
        "wikiann": 3394, "wnut17": 3394,
    }  # fmt: skip
    assert {"B-PER", "B-person", "B-corporation", "I-ORG"} <= set(task.label_names)
    assert len(task.label_names) == 1 + 2 * (3 + 6)
