"""The offline default policy: a tiny T5 built from a config (docs/design.md §2.5).

No download: the weights are freshly initialised, the vocabulary is the task tokenizer's.
With the defaults below a vocabulary of V words gives 64·V embedding parameters (shared by
the encoder, the decoder and the output layer: transformers 5 always ties T5's output layer
to its embeddings) plus about 164 k in the four transformer layers — about 0.5 M parameters
for 5 000 words, 1 M for 13 000.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import TYPE_CHECKING, Any

from seqil.errors import SeqilError

if TYPE_CHECKING:
    from transformers import T5ForConditionalGeneration

DEFAULT_T5_CONFIG: dict[str, Any] = {
    "d_model": 64,
    "d_ff": 128,
    "num_layers": 2,
    "num_decoder_layers": 2,
    "num_heads": 4,
    "d_kv": 16,
    "dropout_rate": 0.1,
    "feed_forward_proj": "relu",
    # True = the original T5 (v1.0) recipe: output layer tied to the embeddings, decoder
    # output scaled by d_model^-0.5. transformers 5 ties T5 whatever this says and reads
    # False only as "do not rescale" (T5 v1.1), which suits untied weights it no longer builds.
    "tie_word_embeddings": True,
}
"""The default tiny T5's fields (besides the vocabulary and the special token ids)."""

# Config attributes that T5Config accepts though they are not among its dataclass fields.
_EXTRA_CONFIG_KEYS = frozenset(
    {
        "decoder_start_token_id",
        "tie_word_embeddings",
        "bos_token_id",
        "output_attentions",
        "hidden_size",
        "num_attention_heads",
        "num_hidden_layers",
        "head_dim",
    }
)


def _known_config_keys() -> frozenset[str]:
    from transformers import T5Config

    return frozenset(f.name for f in dataclasses.fields(T5Config)) | _EXTRA_CONFIG_KEYS


def build_default_model(
    vocab_size: int, pad_id: int = 0, eos_id: int = 1, *, aligned: bool = False, **overrides: Any
) -> T5ForConditionalGeneration:
    """A freshly initialised tiny ``T5ForConditionalGeneration`` for ``vocab_size`` tokens.

    Args:
        vocab_size: the tokenizer's size (``len(tokenizer)``).
        pad_id / eos_id: the tokenizer's pad and EOS ids; pad is also the decoder start token,
            as in every T5.
        aligned: the aligned-input T5 (``seqil.models.aligned``): the decoder's input at
            step t also carries the encoder state of source token t — for tasks whose output
            aligns one-to-one with the source (a tag per word).
        overrides: any ``T5Config`` field (``d_model=128``, ``num_layers=4`` …); an unknown
            field raises SeqilError instead of being silently stored on the config. Setting
            ``num_layers`` alone sets ``num_decoder_layers`` to the same depth.

    Seed torch (``torch.manual_seed``) first for reproducible weights.
    """
    from transformers import T5Config, T5ForConditionalGeneration

    if isinstance(vocab_size, bool) or not isinstance(vocab_size, int) or vocab_size < 3:
        raise SeqilError(f"vocab_size must be an int >= 3, got {vocab_size!r}")
    for name, value in (("pad_id", pad_id), ("eos_id", eos_id)):
        if not 0 <= value < vocab_size:
            raise SeqilError(f"{name} must be in [0, {vocab_size}), got {value}")
    unknown = sorted(set(overrides) - _known_config_keys())
    if unknown:
        raise SeqilError(
            f"unknown T5Config field(s) {', '.join(map(repr, unknown))}; expected fields such "
            f"as {', '.join(sorted(DEFAULT_T5_CONFIG))}"
        )
    if "num_layers" in overrides and "num_decoder_layers" not in overrides:
        # T5's own rule: the decoder is as deep as the encoder unless told otherwise.
        overrides["num_decoder_layers"] = overrides["num_layers"]
    decoder_layers = overrides.get("num_decoder_layers", DEFAULT_T5_CONFIG["num_decoder_layers"])
    encoder_layers = overrides.get("num_layers", DEFAULT_T5_CONFIG["num_layers"])
    numeric = isinstance(decoder_layers, int) and isinstance(encoder_layers, int)
    if numeric and decoder_layers > encoder_layers:
        # Measured with transformers 5.27: generate() sizes its KV cache by num_layers, so a
        # deeper decoder fails with an IndexError unless use_cache=False.
        warnings.warn(
            f"num_decoder_layers={decoder_layers} > num_layers={encoder_layers}: transformers "
            "sizes the generation cache by num_layers, so generate() needs use_cache=False",
            stacklevel=2,
        )
    fields = {
        **DEFAULT_T5_CONFIG,
        "vocab_size": vocab_size,
        "pad_token_id": pad_id,
        "eos_token_id": eos_id,
        "decoder_start_token_id": pad_id,
        **overrides,
    }
    config_class, model_class = T5Config, T5ForConditionalGeneration
    if aligned:
        from seqil.models.aligned import AlignedT5Config, AlignedT5ForConditionalGeneration

        config_class, model_class = AlignedT5Config, AlignedT5ForConditionalGeneration
    try:
        config = config_class(**fields)
    except Exception as error:  # noqa: BLE001 — huggingface_hub's strict-dataclass errors
        # (StrictDataclassFieldValidationError) derive from Exception only.
        raise SeqilError(f"invalid T5 configuration: {error}") from error
    return model_class(config)


def count_parameters(model: Any) -> int:
    """The number of distinct parameters (tied weights counted once)."""
    return sum(p.numel() for p in model.parameters())
