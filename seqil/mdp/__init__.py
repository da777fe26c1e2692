"""The token-level MDP (batched, on torch tensors) and its gymnasium environments.

``TokenMDP`` (``batched.py``) is the one implementation of the dynamics: the roll-ins
(``rollin.py``) step it without rewards, the environments (``env.py``) with them.
"""

from __future__ import annotations

from seqil.mdp.registration import ENVIRONMENTS, register_environments

__all__ = [
    "ENVIRONMENTS",
    "MDPState",
    "SeqilEnv",
    "StepResult",
    "TokenMDP",
    "register_environments",
]


def __getattr__(name: str):  # lazy: torch is imported only when the MDP itself is used
    if name in {"MDPState", "StepResult", "TokenMDP"}:
        from seqil.mdp import batched

        return getattr(batched, name)
    if name == "SeqilEnv":
        from seqil.mdp.env import SeqilEnv

        return SeqilEnv
    raise AttributeError(name)
