"""The learners, one module each in a folder per family — ``imitation`` (bc, dagger,
scheduled sampling, AggreVaTe), ``rl`` (sequence-level RL), ``reward_learning`` (the talk's
learnt-reward learners), ``irl`` (MaxEnt IRL, inverse soft-Q), ``lazy`` (knn, lwl),
``multitask`` (joint, maml, fomaml, reptile, em_mixture, elirl) — on shared machinery kept
apart here:
``setup`` (config → task, model, data), ``trainer`` (the Trainer and how a run ends),
``losses``, ``data``, ``hooks``, ``collect``, ``rounds`` and ``features``; the roll-ins and
masks they use live in ``seqil.mdp``.

``get_algorithm(name)`` returns ``(config class, train function)``; modules are imported on
demand because they pull in torch and transformers.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from seqil.errors import UnknownNameError

ALGORITHMS: dict[str, tuple[str, str]] = {
    "bc": ("seqil.algorithms.imitation.bc", "BCConfig"),
    "dagger": ("seqil.algorithms.imitation.dagger", "DAggerConfig"),
    "scheduled_sampling": (
        "seqil.algorithms.imitation.scheduled_sampling",
        "ScheduledSamplingConfig",
    ),
    "aggrevate": ("seqil.algorithms.imitation.aggrevate", "AggreVaTeConfig"),
    "reinforce": ("seqil.algorithms.rl.reinforce", "ReinforceConfig"),
    "scst": ("seqil.algorithms.rl.scst", "SCSTConfig"),
    "mixed": ("seqil.algorithms.rl.mixed", "MixedConfig"),
    "gnmt_mixed": ("seqil.algorithms.rl.gnmt_mixed", "GNMTMixedConfig"),
    "mixer": ("seqil.algorithms.rl.mixer", "MixerConfig"),
    "bc_rl": ("seqil.algorithms.rl.bc_rl", "BCRLConfig"),
    "knn": ("seqil.algorithms.lazy.knn", "KNNConfig"),
    "lwl": ("seqil.algorithms.lazy.lwl", "LWLConfig"),
    "cr": ("seqil.algorithms.reward_learning.cr", "CRConfig"),
    "bc_cr": ("seqil.algorithms.reward_learning.cr", "BCCRConfig"),
    "red": ("seqil.algorithms.reward_learning.red", "REDConfig"),
    "bc_red": ("seqil.algorithms.reward_learning.red", "BCREDConfig"),
    "dril": ("seqil.algorithms.reward_learning.dril", "DRILConfig"),
    "gail": ("seqil.algorithms.reward_learning.gail", "GAILConfig"),
    "bc_gail": ("seqil.algorithms.reward_learning.gail", "BCGAILConfig"),
    "airl": ("seqil.algorithms.reward_learning.airl", "AIRLConfig"),
    "bc_airl": ("seqil.algorithms.reward_learning.airl", "BCAIRLConfig"),
    "maxent_irl": ("seqil.algorithms.irl.maxent_irl", "MaxEntIRLConfig"),
    "bc_maxent_irl": ("seqil.algorithms.irl.maxent_irl", "BCMaxEntIRLConfig"),
    "iqlearn": ("seqil.algorithms.irl.iqlearn", "IQLearnConfig"),
    "joint": ("seqil.algorithms.multitask.joint", "JointConfig"),
    "maml": ("seqil.algorithms.multitask.maml", "MAMLConfig"),
    "fomaml": ("seqil.algorithms.multitask.fomaml", "FOMAMLConfig"),
    "reptile": ("seqil.algorithms.multitask.reptile", "ReptileConfig"),
    "em_mixture": ("seqil.algorithms.multitask.em_mixture", "EMMixtureConfig"),
    "elirl": ("seqil.algorithms.multitask.elirl", "ELIRLConfig"),
}

#: The learners that train one policy over a task family (``seqil.tasks.family``): their
#: recipes live in ``tasks/multitask/configs``, not in each task's folder.
FAMILY_ALGORITHMS = frozenset({"joint", "maml", "fomaml", "reptile", "em_mixture", "elirl"})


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
    if name not in _GUARDED:  # one wrapper per learner: get_algorithm(x) is get_algorithm(x)
        _GUARDED[name] = _leave_finished_runs(module.train)
    return getattr(module, config_name), _GUARDED[name]


_GUARDED: dict[str, Callable[[Any], Any]] = {}


def _leave_finished_runs(train: Callable[[Any], dict[str, float]]) -> Callable[[Any], Any]:
    """``train``, except that ``--resume`` on a finished run returns its saved metrics and
    rewrites nothing (``seqil.runs.check_not_clobbering``, which every learner calls first,
    raises ``RunFinished`` there; a changed option is refused before that)."""
    import functools

    @functools.wraps(train)
    def run(config: Any) -> dict[str, float]:
        from seqil.runs import RunFinished

        try:
            return train(config)
        except RunFinished as finished:
            print(f"seqil: {finished}", flush=True)
            return finished.metrics

    return run
