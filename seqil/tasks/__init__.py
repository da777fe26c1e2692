"""NLP tasks as token-level MDPs: ``get_task(name, **options)`` and ``list_tasks()``.

=============  ===============  ===============================  ==============================
name           oracle           metrics                          embedded default data
=============  ===============  ===============================  ==============================
``ner``        ``hamming``      span_f1, token_accuracy,         synthetic sample (templates;
                                exact_match                      not real data)
``descramble`` ``kendall_tau``  bleu, kendall_tau, exact_match   real English: CPython's
                                                                 documentation sentences
``summarize``  ``rouge_l``      rouge1, rouge2, rougeL,          constructed sample (pydoc
                                rougeLsum                        paragraphs, lead sentence)
``multitask``  ``routed``       per task (``seqil evaluate``     none: every task's data are
               (each task's)    reports each)                    named in the family file
``pooled``     its experts'     its experts' task's (and per     none: every expert's data are
               task's           origin, ``seqil evaluate``)      named in the family file
=============  ===============  ===============================  ==============================

Each task module's docstring describes its data formats and options; ``Task`` (in
:mod:`seqil.tasks.base`) the shared interface. Importing this package is cheap: torch,
datasets and transformers are imported when a task needs them.
"""

from __future__ import annotations

import importlib
from typing import Any

from seqil.errors import UnknownNameError
from seqil.tasks.base import Task, TaskOptions, option_help

_REGISTRY: dict[str, str] = {
    "ner": "seqil.tasks.ner:NERTask",
    "descramble": "seqil.tasks.descramble:DescrambleTask",
    "summarize": "seqil.tasks.summarize:SummarizeTask",
    "multitask": "seqil.tasks.family:MultiTask",
    "pooled": "seqil.tasks.pooled:PooledTask",
}

#: Tasks over a family file (each member's data named there): no data of their own.
FAMILY_TASKS = frozenset({"multitask", "pooled"})

__all__ = [
    "FAMILY_TASKS", "Task", "TaskOptions", "get_task", "get_task_class", "list_single_tasks",
    "list_tasks", "option_help",
]  # fmt: skip


def list_tasks() -> list[str]:
    """The registered task names, sorted."""
    return sorted(_REGISTRY)


def list_single_tasks() -> list[str]:
    """The registered tasks with data of their own (not a family's), sorted."""
    return [name for name in list_tasks() if name not in FAMILY_TASKS]


def get_task_class(name: str) -> type[Task]:
    """The task class registered as ``name``; UnknownNameError for any other name."""
    key = str(name).strip().lower()
    if key not in _REGISTRY:
        raise UnknownNameError("task", name, _REGISTRY)
    module, _, attribute = _REGISTRY[key].partition(":")
    return getattr(importlib.import_module(module), attribute)


def get_task(name: str, **options: Any) -> Task:
    """A new task: ``get_task("descramble", seed=1, bag_constrained=False)``.

    Options are the fields of the task's options dataclass (``option_help(cls.Options)``
    lists them); an unknown option raises SeqilError.
    """
    return get_task_class(name)(**options)
