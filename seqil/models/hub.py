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


def _offline_env() -> bool:
    """Whether HF_HUB_OFFLINE asks for the local cache only."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def _hub_reachable(timeout: float = 3.0) -> bool:
    """Whether the hub's host (``HF_ENDPOINT``, default huggingface.co) answers a TCP
    connection within ``timeout`` seconds: without one, huggingface_hub retries each file
    for 25–50 s before it fails."""
    import socket
    from urllib.parse import urlparse

    endpoint = urlparse(os.environ.get("HF_ENDPOINT") or "https://huggingface.co")
    port = endpoint.port or (80 if endpoint.scheme == "http" else 443)
    try:
        socket.create_connection((endpoint.hostname or "huggingface.co", port), timeout).close()
    except OSError:
        return False
    return True


def _offline_kwargs(target: str) -> dict[str, bool]:
    """``{"local_files_only": True}`` for a hub name when the hub is unreachable (the local
    cache may still hold it); {} for a folder, with the hub online, or with HF_HUB_OFFLINE."""
    if os.path.exists(target) or _offline_env() or _hub_reachable():
        return {}
    return {"local_files_only": True}


def _unreachable(target: str, what: str, error: Exception) -> SeqilError:
    return SeqilError(
        f"could not load {what} {target!r}: the hub is unreachable from here and the local "
        f"cache does not hold it ({type(error).__name__}); give a local folder, or run where "
        "the hub is reachable"
    )


def _hub_hint(target: str) -> str:
    """For a hub name that failed to load with the hub online: how to skip its retries."""
    if os.path.exists(target) or _offline_env():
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

    import seqil.models.aligned  # noqa: F401  (registers the aligned T5 with the Auto classes)
    from seqil.models.lazy import is_lazy_folder, load_lazy_policy

    target = _check_local(name_or_path)
    if os.path.isdir(target) and is_lazy_folder(target):
        return load_lazy_policy(target, trust_remote_code=trust_remote_code)
    _check_weights(target)
    offline = _offline_kwargs(target)
    try:
        return AutoModelForSeq2SeqLM.from_pretrained(
            target, trust_remote_code=trust_remote_code, **offline
        )
    except (OSError, ValueError, KeyError) as error:
        if offline:
            raise _unreachable(target, "the model", error) from error
        raise SeqilError(
            f"could not load a seq2seq model from {target!r}: {error}{_hub_hint(target)}"
        ) from error


def load_tokenizer(
    name_or_path: str | os.PathLike, trust_remote_code: bool = False
) -> PreTrainedTokenizerBase:
    """``AutoTokenizer.from_pretrained`` for a hub name or a ``save_pretrained`` folder."""
    from transformers import AutoTokenizer

    target = _check_local(name_or_path)
    offline = _offline_kwargs(target)
    try:
        return AutoTokenizer.from_pretrained(target, trust_remote_code=trust_remote_code, **offline)
    except (OSError, ValueError, KeyError) as error:
        if offline:
            raise _unreachable(target, "the tokenizer", error) from error
        raise SeqilError(
            f"could not load a tokenizer from {target!r}: {error}{_hub_hint(target)}"
        ) from error


def _check_weights(target: str) -> None:
    """A folder's ``*.safetensors`` files must open: a truncated or corrupt one would
    otherwise surface as a ``SafetensorError`` traceback from deep inside transformers."""
    if not os.path.isdir(target):
        return
    from safetensors import safe_open

    for name in sorted(os.listdir(target)):
        if not name.endswith(".safetensors"):
            continue
        path = os.path.join(target, name)
        try:
            with safe_open(path, framework="pt") as handle:
                handle.keys()
        except Exception as error:  # noqa: BLE001 — safetensors' errors are not one class
            raise SeqilError(
                f"{path}: not a valid safetensors weights file ({error}); the run may have "
                "been cut off while saving: train it again"
            ) from None
