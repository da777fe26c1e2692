"""seqil's metrics as Hugging Face ``evaluate`` modules, loaded from this package (no hub).

Every name of :func:`seqil.metrics.list_metrics` has a folder here holding a script of the
same name (``hf/span_f1/span_f1.py``), which is the layout ``evaluate.load`` expects of a
local module. Each script is a few lines: a class that names its metric and mixes
:class:`seqil.metrics.hf.module.SeqilEvaluateMetric` into ``evaluate.Metric``; the scores
come from ``get_metric(name)``, so the two can never disagree.

``evaluate`` takes seconds to import, so this module does not import it; only
:func:`evaluate_module` (and ``evaluate.load`` itself, running a script) does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent


def evaluate_module_path(name: str) -> str:
    """The absolute path of metric ``name``'s ``evaluate`` module folder.

    ``evaluate.load(path)`` on it loads the script in it. The path is absolute on purpose:
    ``evaluate.load`` takes a bare relative name such as ``"bleu"`` for a hub module and
    would go to the network for it.
    """
    from seqil.errors import UnknownNameError
    from seqil.metrics import _REGISTRY

    if name not in _REGISTRY:
        raise UnknownNameError("metric", name, _REGISTRY)
    return str(_HERE / name)


def evaluate_module(name: str, **options: Any) -> Any:
    """``evaluate.load(evaluate_module_path(name), **options)``: an ``evaluate.Metric``.

    ``options`` are the metric's own (those of ``get_metric(name, **options)``; checked
    here, so a typo is a SeqilError at load time) and ``evaluate.load``'s keywords
    (``cache_dir``, ``keep_in_memory``, ``experiment_id``, ``num_process``, ``process_id``
    …). ``compute(predictions=…, references=…)`` returns what ``get_metric(name).compute``
    returns; metric options given to ``compute`` apply to that call only.
    """
    path = evaluate_module_path(name)
    import evaluate

    return evaluate.load(path, **options)


__all__ = ["evaluate_module", "evaluate_module_path"]
