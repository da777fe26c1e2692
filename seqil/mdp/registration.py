"""Gymnasium registration of the seqil environments (cheap: imports gymnasium only)."""

from __future__ import annotations

ENVIRONMENTS: dict[str, str] = {
    "seqil/NER-v0": "ner",
    "seqil/Descramble-v0": "descramble",
    "seqil/Summarize-v0": "summarize",
}
"""Environment id -> task name."""


def register_environments() -> None:
    """Register every seqil environment with gymnasium (idempotent)."""
    import gymnasium

    for env_id, task in ENVIRONMENTS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(id=env_id, entry_point="seqil.mdp.env:SeqilEnv", kwargs={"task": task})
