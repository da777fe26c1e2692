"""The learners, one module each, on shared machinery: ``setup`` (config → task, model,
data), ``trainer`` (the Trainer and how a run ends), ``losses``, ``data``, ``hooks``,
``collect`` and ``rounds``; the roll-ins and masks they use live in ``seqil.mdp``.

``get_algorithm(name)`` returns ``(config class, train function)``; modules are imported on
demand because they pull in torch and transformers.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from seqil.errors import UnknownNameError

ALGORITHMS: dict[str, tuple[str, str]] = {
    "bc": ("seqil.algorithms.bc", "BCConfig"),
    "dagger": ("seqil.algorithms.dagger", "DAggerConfig"),
    "scheduled_sampling": ("seqil.algorithms.scheduled_sampling", "ScheduledSamplingConfig"),
    "aggrevate": ("seqil.algorithms.aggrevate", "AggreVaTeConfig"),
    "reinforce": ("seqil.algorithms.reinforce", "ReinforceConfig"),
    "scst": ("seqil.algorithms.scst", "SCSTConfig"),
    "mixed": ("seqil.algorithms.mixed", "MixedConfig"),
    "gnmt_mixed": ("seqil.algorithms.gnmt_mixed", "GNMTMixedConfig"),
    "mixer": ("seqil.algorithms.mixer", "MixerConfig"),
    "bc_rl": ("seqil.algorithms.bc_rl", "BCRLConfig"),
    "knn": ("seqil.algorithms.knn", "KNNConfig"),
    "lwl": ("seqil.algorithms.lwl", "LWLConfig"),
    "cr": ("seqil.algorithms.cr", "CRConfig"),
    "bc_cr": ("seqil.algorithms.cr", "BCCRConfig"),
    "red": ("seqil.algorithms.red", "REDConfig"),
    "bc_red": ("seqil.algorithms.red", "BCREDConfig"),
    "dril": ("seqil.algorithms.dril", "DRILConfig"),
    "gail": ("seqil.algorithms.gail", "GAILConfig"),
    "bc_gail": ("seqil.algorithms.gail", "BCGAILConfig"),
    "airl": ("seqil.algorithms.airl", "AIRLConfig"),
    "bc_airl": ("seqil.algorithms.airl", "BCAIRLConfig"),
    "maxent_irl": ("seqil.algorithms.maxent_irl", "MaxEntIRLConfig"),
    "bc_maxent_irl": ("seqil.algorithms.maxent_irl", "BCMaxEntIRLConfig"),
    "iqlearn": ("seqil.algorithms.iqlearn", "IQLearnConfig"),
}


def list_algorithms() -> list[str]:
    return sorted(ALGORITHMS)


def canonical_name(name: str) -> str:
    """The registry's spelling of a learner name: underscores, as in ``bc_rl`` and the
    recipe files (``bc_gail.yaml``); the talk's ``bc-gail`` is accepted as an alias
    everywhere a name is read (``--algo``, YAML, study files). Unknown names pass through."""
    spelled = name.replace("-", "_")
    return spelled if spelled in ALGORITHMS else name


def get_algorithm(name: str) -> tuple[type, Callable[[Any], dict[str, float]]]:
    """``(config_class, train)`` of the learner ``name`` (``bc-gail`` is ``bc_gail``)."""
    name = canonical_name(name)
    if name not in ALGORITHMS:
        raise UnknownNameError("algorithm", name, ALGORITHMS)
    module_name, config_name = ALGORITHMS[name]
    module = importlib.import_module(module_name)
    return getattr(module, config_name), module.train
