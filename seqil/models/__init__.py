"""Policies and tokenizers: the offline default tiny T5, loading any seq2seq model, and
tokenizer training.

- ``build_default_model(vocab_size, pad_id=0, eos_id=1, **overrides)`` — a tiny T5 from a config;
- ``load_model(name_or_path, trust_remote_code=False)`` / ``load_tokenizer(name_or_path)``;
- ``train_tokenizer(texts, kind, vocab_size, min_frequency, extra_tokens=())``.

The names are imported lazily: ``import seqil.models`` does not import torch / transformers.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "DEFAULT_T5_CONFIG",
    "EOS_TOKEN",
    "PAD_TOKEN",
    "SPECIAL_TOKENS",
    "TOKENIZER_KINDS",
    "UNK_TOKEN",
    "build_default_model",
    "count_parameters",
    "load_model",
    "load_tokenizer",
    "train_tokenizer",
]

_WHERE = {
    "DEFAULT_T5_CONFIG": "seqil.models.t5",
    "build_default_model": "seqil.models.t5",
    "count_parameters": "seqil.models.t5",
    "load_model": "seqil.models.hub",
    "load_tokenizer": "seqil.models.hub",
    "train_tokenizer": "seqil.models.tokenizer",
    "SPECIAL_TOKENS": "seqil.models.tokenizer",
    "TOKENIZER_KINDS": "seqil.models.tokenizer",
    "PAD_TOKEN": "seqil.models.tokenizer",
    "EOS_TOKEN": "seqil.models.tokenizer",
    "UNK_TOKEN": "seqil.models.tokenizer",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'seqil.models' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
