"""The task registry, options, split names and the shared Task behaviour."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from seqil.errors import SeqilError, UnknownNameError
from seqil.tasks import Task, get_task, get_task_class, list_tasks, option_help
from seqil.tasks.io import normalize_split

EXPECTED = {
    "ner": ("hamming", ("span_f1", "token_accuracy", "exact_match")),
    "descramble": ("kendall_tau", ("bleu", "kendall_tau", "exact_match")),
    "summarize": ("rouge_l", ("rouge1", "rouge2", "rougeL", "rougeLsum")),
}


def test_list_and_get() -> None:
    assert list_tasks() == ["descramble", "multitask", "ner", "pooled", "summarize"]
    for name, (oracle, metrics) in EXPECTED.items():
        task = get_task(name)
        assert isinstance(task, Task) and task.name == name
        assert task.oracle_name == oracle and tuple(task.metric_names) == metrics
        assert task.max_source_length >= 2 and task.max_target_length >= 2


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(UnknownNameError) as info:
        get_task("translate")
    assert "translate" in str(
        info.value
    ) and "descramble, multitask, ner, pooled, summarize" in str(info.value)
    assert isinstance(info.value, SeqilError)


def test_options() -> None:
    task = get_task("descramble", seed=3, bag_constrained=False, max_source_length=32)
    assert (task.options.seed, task.options.bag_constrained, task.max_source_length) == (
        3,
        False,
        32,
    )
    with pytest.raises(SeqilError, match="unknown option.*'colour'"):
        get_task("ner", colour="red")
    with pytest.raises(SeqilError, match="max_target_length"):
        get_task("summarize", max_target_length=1)
    with pytest.raises(SeqilError, match="tag_scheme"):
        get_task("ner", tag_scheme="bilou")
    with pytest.raises(SeqilError, match="dev_size"):
        get_task("descramble", dev_size=1.5)


def test_every_option_has_help() -> None:
    for name in list_tasks():
        options = get_task_class(name).Options
        helps = option_help(options)
        assert set(helps) == {f.name for f in dataclasses.fields(options)}
        assert all(text for text in helps.values()), name


@pytest.mark.parametrize(
    ("alias", "split"),
    [("train", "train"), ("dev", "validation"), ("valid", "validation"), ("TEST", "test")],
)
def test_split_aliases(alias: str, split: str) -> None:
    assert normalize_split(alias) == split


def test_unknown_split() -> None:
    with pytest.raises(UnknownNameError, match="split 'holdout'"):
        get_task("ner").load(split="holdout")


def test_import_is_cheap() -> None:
    code = (
        "import sys, seqil.tasks, seqil.models; seqil.tasks.list_tasks(); "
        "print(sorted(m for m in ('torch', 'transformers', 'datasets') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_methods_without_tokenizer_explain() -> None:
    task = get_task("summarize")
    with pytest.raises(SeqilError, match="build_tokenizer"):
        task.decode([3, 4])


def test_default_load_rejects_hub_options() -> None:
    with pytest.raises(SeqilError, match="embedded default"):
        get_task("ner").load(None, revision="main")


def test_missing_local_path_is_not_sent_to_the_hub(tmp_path) -> None:
    for source in (str(tmp_path / "nothing.conll"), "./data/x", "a/b/c", tmp_path / "gone"):
        with pytest.raises(SeqilError, match="no such file or directory"):
            get_task("ner").load(source)
