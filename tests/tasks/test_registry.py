"""The task registry, options, split names and the shared Task behaviour."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import warnings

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


def test_option_types_are_checked_in_the_python_api() -> None:
    """`get_task("descramble", bag_constrained="yes please")` used to be accepted (only YAML
    and the command line checked types)."""
    cases = [
        (
            "descramble",
            {"bag_constrained": "yes please"},
            "bag_constrained: expected true or false",
        ),
        ("descramble", {"dev_size": "10%"}, "dev_size: expected an integer or a number"),
        ("descramble", {"max_words": 2.5}, "max_words: expected an integer or None"),
        ("ner", {"entity_types": "PER"}, r"entity_types: expected Sequence\[str\] or None"),
        ("summarize", {"lowercase": 1}, "lowercase: expected true or false"),
    ]
    for name, options, message in cases:
        with pytest.raises(SeqilError, match=message):
            get_task(name, **options)
    # Values of the right types pass, lists standing in for tuples as JSON gives them.
    get_task("descramble", dev_size=0.2, max_words=None, bag_constrained=False)
    get_task("ner", entity_types=["PER"], synthetic_sizes=[4, 2, 2])


@pytest.mark.parametrize("name", ["descramble", "ner", "summarize"])
def test_a_cut_example_is_warned_about_once(name: str) -> None:
    """A 3,000-word source used to be cut to the length limit without a word."""
    from seqil.tasks.base import make_dataset

    task = get_task(name, max_source_length=16, max_target_length=16)
    tokenizer = task.build_tokenizer(task.load(split="train").select(range(8)))
    words = ["the"] * 3000
    short = {"descramble": ("of the", "the of"), "ner": ("of the", "O O"),
             "summarize": ("the of the", "the")}[name]  # fmt: skip
    long = {"descramble": (" ".join(words), " ".join(words)),
            "ner": (" ".join(words), " ".join(["O"] * len(words))),
            "summarize": (" ".join(words), "the")}[name]  # fmt: skip
    rows = [short, short, long]
    dataset = make_dataset({"source": [r[0] for r in rows], "target": [r[1] for r in rows],
                            "references": [[r[1]] for r in rows]})  # fmt: skip
    with pytest.warns(UserWarning, match=r"1 of 3 examples were longer than max_source_length 16"):
        encoded = task.encode(dataset, tokenizer)
    assert len(encoded[2]["input_ids"]) <= 16
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing cut: no warning
        task.encode(dataset.select(range(2)), tokenizer)
