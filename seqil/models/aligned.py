"""The aligned-input tiny T5: the decoder's input at step t is the previous action's
embedding plus the encoder state of source token t.

For a task whose output aligns one-to-one with its source (a tag per word: NER), a plain
encoder-decoder must learn the monotone alignment through cross-attention from nothing;
given it in the input, the tagger learns the task (issue 32 §2: WikiANN dev span F1 0.205
plain against 0.460 aligned at the same size and steps, measured outside the project). The
alignment lives in ``forward``, so every caller — the Trainer's teacher-forced pass, every
roll-in with its KV cache, ``generate`` and beam search, the evaluation — gets it, and a
saved run reloads as this class (``seqil.models.hub.load_model`` registers it).

Positions: decoder position p (its input is the action before it, the start token at 0)
adds the encoder's last hidden state at source position p, or zeros past the source's end
(its attention mask). With a cache, p counts from the cache's length.
"""

from __future__ import annotations

from typing import Any

import torch
from transformers import AutoConfig, AutoModelForSeq2SeqLM, T5Config, T5ForConditionalGeneration
from transformers.modeling_outputs import BaseModelOutput

MODEL_TYPE = "seqil_aligned_t5"


class AlignedT5Config(T5Config):
    """``T5Config`` of :class:`AlignedT5ForConditionalGeneration` (its own model type, so
    ``AutoModelForSeq2SeqLM`` reloads a saved run as the aligned model)."""

    model_type = MODEL_TYPE


class AlignedT5ForConditionalGeneration(T5ForConditionalGeneration):
    """``T5ForConditionalGeneration`` whose decoder inputs carry the aligned encoder state."""

    config_class = AlignedT5Config

    def forward(  # type: ignore[override]
        self,
        input_ids: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        decoder_input_ids: torch.Tensor | None = None,
        encoder_outputs: Any = None,
        labels: torch.Tensor | None = None,
        decoder_inputs_embeds: torch.Tensor | None = None,
        cache: Any = None,
        **kwargs: Any,
    ) -> Any:
        if cache is not None:  # transformers 5's name for the KV cache
            kwargs["cache"] = cache
        if encoder_outputs is None:
            encoder_outputs = self.get_encoder()(
                input_ids=input_ids, attention_mask=attention_mask, return_dict=True
            )
        elif isinstance(encoder_outputs, (tuple, list)):
            encoder_outputs = BaseModelOutput(last_hidden_state=encoder_outputs[0])
        if decoder_inputs_embeds is None:
            if decoder_input_ids is None and labels is not None:
                decoder_input_ids = self._shift_right(labels)
            if decoder_input_ids is not None:
                decoder_inputs_embeds = self.aligned_decoder_embeds(
                    encoder_outputs.last_hidden_state, attention_mask, decoder_input_ids,
                    offset=_cache_offset(kwargs),
                )  # fmt: skip
                decoder_input_ids = None
        return super().forward(
            input_ids=None,
            attention_mask=attention_mask,
            decoder_input_ids=decoder_input_ids,
            encoder_outputs=encoder_outputs,
            labels=labels,
            decoder_inputs_embeds=decoder_inputs_embeds,
            **kwargs,
        )

    def aligned_decoder_embeds(
        self,
        encoder_hidden: torch.Tensor,
        attention_mask: torch.Tensor | None,
        decoder_input_ids: torch.Tensor,
        offset: int = 0,
    ) -> torch.Tensor:
        """[B, T, d] the decoder's input embeddings: each action's embedding plus the aligned
        encoder state (for callers that run the decoder stack alone: state features)."""
        return self.shared(decoder_input_ids) + aligned_states(
            encoder_hidden, attention_mask, offset, decoder_input_ids.shape[1]
        )


def aligned_states(
    hidden: torch.Tensor, attention_mask: torch.Tensor | None, offset: int, length: int
) -> torch.Tensor:
    """[B, length, d]: the encoder state ``hidden`` [B, S, d] at source positions
    ``offset … offset + length − 1``; zeros past each source's end (``attention_mask``
    [B, S], None: every position real)."""
    batch, source, width = hidden.shape
    positions = torch.arange(offset, offset + length, device=hidden.device)
    index = positions.clamp(max=source - 1)
    picked = hidden[:, index, :]
    ends = (
        attention_mask.sum(dim=1)
        if attention_mask is not None
        else torch.full((batch,), source, device=hidden.device)
    )
    valid = positions[None, :] < ends[:, None]
    return picked * valid[..., None].to(picked.dtype)


def _cache_offset(kwargs: dict[str, Any]) -> int:
    """Decoder positions already in the cache (0 without one): a cached step's input is
    its last action only."""
    position = kwargs.get("cache_position")
    if position is not None and position.numel():
        return int(position.reshape(-1)[0])
    cache = kwargs.get("past_key_values", kwargs.get("cache"))
    if cache is None:
        return 0
    return int(cache.get_seq_length())


def register() -> None:
    """Teach the Auto classes the aligned model type (idempotent; no remote code)."""
    try:
        AutoConfig.register(MODEL_TYPE, AlignedT5Config)
    except ValueError:
        pass  # already registered
    try:
        AutoModelForSeq2SeqLM.register(AlignedT5Config, AlignedT5ForConditionalGeneration)
    except ValueError:
        pass


register()
