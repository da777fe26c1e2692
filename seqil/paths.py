"""Path conventions shared by the tasks (data files) and the models (model folders).

A string names a local path when it exists, or when it looks like one (see
:func:`looks_like_path`) — then a typo gives "no such file" instead of a confusing hub error;
anything else is a Hugging Face hub name.

See docs/design.md §6.2.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from seqil.errors import SeqilError

PathLike = str | os.PathLike
Source = PathLike | Sequence[PathLike]

# Extensions of data files: a name ending in one is a local path, never a hub name.
DATA_SUFFIXES = (
    ".txt", ".conll", ".conllu", ".iob", ".iob2", ".bio", ".bioes", ".tsv", ".csv", ".json",
    ".jsonl", ".pos", ".neg", ".text", ".tok",
)  # fmt: skip


def looks_like_path(source: str) -> bool:
    """Whether a string that does not exist locally was still meant as a local path.

    Hub names are ``name`` or ``owner/name``; anything absolute, starting with ``.`` or ``~``,
    with a backslash, with more than one ``/`` or with a data-file extension is a path, so a
    typo in a path gives "no such file" instead of a confusing hub error.
    """
    text = str(source)
    return (
        os.path.isabs(text)
        or text.startswith((".", "~"))
        or "\\" in text
        or text.count("/") > 1
        or text.lower().endswith(DATA_SUFFIXES)
    )


def as_local_paths(source: Source) -> list[Path] | None:
    """The local paths ``source`` names, or None when it is a hub name.

    Raises SeqilError for a path-like string (or any element of a list) that does not exist.
    """
    if isinstance(source, (list, tuple)):
        if not source:
            raise SeqilError("an empty list of data files was given")
        paths = [Path(os.path.expanduser(os.fspath(p))) for p in source]
        for path in paths:
            if not path.exists():
                raise SeqilError(f"{path}: no such file or directory")
        return paths
    text = os.fspath(source)
    path = Path(os.path.expanduser(text))
    if path.exists():
        return [path]
    if isinstance(source, os.PathLike) or looks_like_path(text):
        raise SeqilError(f"{path}: no such file or directory")
    return None
