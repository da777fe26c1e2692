"""Errors raised for bad input.

Every error a user can cause by what they pass in (a file, a name, a field) is a
``SeqilError``: the CLI prints its message and exits non-zero without a traceback, so the
message itself must name the file / line / field and say what was expected.
"""

from __future__ import annotations

from collections.abc import Iterable


class SeqilError(ValueError):
    """Bad input from the user: a file, a row, a name or an option."""


class DataFormatError(SeqilError):
    """A data file (or one row / line of it) is not in the expected format."""

    def __init__(self, path: str, where: str | None, problem: str) -> None:
        location = f"{path}, {where}" if where else str(path)
        super().__init__(f"{location}: {problem}")
        self.path = str(path)
        self.where = where
        self.problem = problem


class UnknownNameError(SeqilError, KeyError):
    """A registry lookup (task, oracle, metric, environment …) for a name that does not exist."""

    def __init__(self, kind: str, name: str, known: Iterable[str]) -> None:
        known = sorted(known)
        super().__init__(f"unknown {kind} {name!r}; expected one of: {', '.join(known)}")
        self.kind = kind
        self.name = name
        self.known = known

    def __str__(self) -> str:  # KeyError would otherwise repr() the message
        return self.args[0]
