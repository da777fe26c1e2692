"""Expert oracles (docs/design.md §3): ``get_oracle(name, eos_id, **options)``, ``list_oracles()``,
``is_exact(name)``.

Every oracle works on lists / tensors of token ids and offers the per-example API
(``loss``, ``cost_to_go``, ``optimal_actions``, ``other_is_optimal``, ``state_costs``,
``label_python``) and the batched API (``label`` → :class:`OracleLabels`,
``optimal_actions_batch``, ``cost_to_go_batch``, ``state_costs_batch``).

=================  ======  ==============================================  ===============
name               exact   loss (1 − metric for metric-based oracles)      options
=================  ======  ==============================================  ===============
``hamming``        yes     position mismatches + length difference         –
``kendall_tau``    yes     discordant matched pairs + max(m,1)·unmatched   –
``edit_distance``  yes     Levenshtein distance (OCD)                      –
``rouge_l``        yes     1 − ROUGE-L F_β (LCS)                           ``beta=1.0``
``rouge_1``        yes     1 − ROUGE-1 F_β or recall (clipped unigrams)    ``variant="f"``,
                                                                           ``beta=1.0``
``bleu``           no      1 − smoothed sentence BLEU-4 (best suffix)      –
``gleu``           no      1 − sentence GLEU (best suffix)                 –
``rouge_2``        no      1 − ROUGE-2 F1 (best suffix)                    –
``span``           yes     FP + FN over exact IOB2 spans + length diff.    ``tags`` (id →
                                                                           tag name)
=================  ======  ==============================================  ===============
"""

from __future__ import annotations

import inspect
from typing import Any

from seqil.errors import SeqilError, UnknownNameError
from seqil.oracles.base import DEFAULT_ATOL, LabelBatch, Oracle, OracleLabels, StateCosts
from seqil.oracles.best_suffix import BestSuffixOracle, BleuOracle, GleuOracle, Rouge2Oracle
from seqil.oracles.edit_distance import EditDistanceOracle
from seqil.oracles.hamming import HammingOracle
from seqil.oracles.kendall_tau import KendallTauOracle
from seqil.oracles.rouge import Rouge1Oracle, RougeLOracle
from seqil.oracles.span import SpanOracle

_ORACLES: dict[str, type[Oracle]] = {
    cls.name: cls
    for cls in (
        HammingOracle,
        KendallTauOracle,
        EditDistanceOracle,
        RougeLOracle,
        Rouge1Oracle,
        BleuOracle,
        GleuOracle,
        Rouge2Oracle,
        SpanOracle,
    )
}


def list_oracles() -> list[str]:
    """Names accepted by :func:`get_oracle`, sorted."""
    return sorted(_ORACLES)


def is_exact(name: str) -> bool:
    """Whether the oracle called ``name`` is exact (without building it: some need options)."""
    try:
        return _ORACLES[name].exact
    except (KeyError, TypeError):
        raise UnknownNameError("oracle", str(name), _ORACLES) from None


def get_oracle(name: str, eos_id: int, **options: Any) -> Oracle:
    """Build the oracle called ``name``.

    Raises:
        UnknownNameError: ``name`` is not an oracle.
        SeqilError: an option the oracle does not take, or a bad option value / eos_id.
    """
    try:
        cls = _ORACLES[name]
    except (KeyError, TypeError):
        raise UnknownNameError("oracle", str(name), _ORACLES) from None
    accepted = [
        p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "eos_id")
    ]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise SeqilError(
            f"oracle {name!r} does not take option(s) {', '.join(unknown)}; "
            f"it takes: {', '.join(accepted) or 'none'}"
        )
    return cls(eos_id, **options)


__all__ = [
    "DEFAULT_ATOL",
    "BestSuffixOracle",
    "BleuOracle",
    "EditDistanceOracle",
    "GleuOracle",
    "HammingOracle",
    "KendallTauOracle",
    "LabelBatch",
    "Oracle",
    "OracleLabels",
    "Rouge1Oracle",
    "Rouge2Oracle",
    "RougeLOracle",
    "SpanOracle",
    "StateCosts",
    "get_oracle",
    "is_exact",
    "list_oracles",
]
