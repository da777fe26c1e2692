"""Loading any Hugging Face seq2seq policy and its tokenizer, from the hub or a local folder."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from seqil.errors import SeqilError

if TYPE_CHECKING:
    from transformers import PreTrainedModel, PreTrainedTokenizerBase


def _check_local(name_or_path: str | os.PathLike) -> str:
    from seqil.paths import looks_like_path

    text = os.fspath(name_or_path)
    expanded = os.path.expanduser(text)
    if os.path.exists(expanded):
        return expanded
    if isinstance(name_or_path, os.PathLike) or looks_like_path(text):
        raise SeqilError(f"{expanded}: no such model directory")
    return text


def _hub_hint(target: str) -> str:
    """For a hub name that failed to load with the hub online: how to skip its retries."""
    offline = os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")
    if os.path.exists(target) or offline:
        return ""
    return (
        " (without a network, set HF_HUB_OFFLINE=1: the hub's retries then stop at once and "
        "only the local cache is read)"
    )


def load_model(name_or_path: str | os.PathLike, trust_remote_code: bool = False) -> PreTrainedModel:
    """``AutoModelForSeq2SeqLM.from_pretrained`` for a hub name or a ``save_pretrained`` folder.

    A folder saved by a lazy learner (``knn`` / ``lwl``: it holds ``lazy.json``) loads as its
    acting policy, a ``seqil.models.lazy.LazyPolicy`` over the frozen feature model, so
    ``seqil evaluate`` judges what the learner built.

    ``trust_remote_code`` stays off unless asked for: it runs Python code that comes with the
    model. Errors (a missing folder, an unreachable hub, a model that is not seq2seq) become
    SeqilError naming what was asked for.
    """
    from transformers import AutoModelForSeq2SeqLM

    from seqil.models.lazy import is_lazy_folder, load_lazy_policy

    target = _check_local(name_or_path)
    if os.path.isdir(target) and is_lazy_folder(target):
        return load_lazy_policy(target, trust_remote_code=trust_remote_code)
    try:
        return AutoModelForSeq2SeqLM.from_pretrained(target, trust_remote_code=trust_remote_code)
    except (OSError, ValueError, KeyError) as error:
        raise SeqilError(
            f"could not load a seq2seq model from {target!r}: {error}{_hub_hint(target)}"
        ) from error


def load_tokenizer(
    name_or_path: str | os.PathLike, trust_remote_code: bool = False
) -> PreTrainedTokenizerBase:
    """``AutoTokenizer.from_pretrained`` for a hub name or a ``save_pretrained`` folder."""
    from transformers import AutoTokenizer

    target = _check_local(name_or_path)
    try:
        return AutoTokenizer.from_pretrained(target, trust_remote_code=trust_remote_code)
    except (OSError, ValueError, KeyError) as error:
        raise SeqilError(
            f"could not load a tokenizer from {target!r}: {error}{_hub_hint(target)}"
        ) from error
