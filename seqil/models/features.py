"""The state representation φ(s_t) read off a frozen seq2seq policy: its decoder states.

φ(s_t), for the state s_t = (x, ŷ_<t) of docs/design.md §2.1, is the last decoder hidden
state at position t of the policy run on decoder inputs [start] + ŷ_<t — the vector its
output layer turns into the scores of a_t (for T5 the final layer norm's output; the last
entry of ``decoder_hidden_states``). One pass over decoder inputs [start] + y gives φ of
every state t = 0 … |y| at once (teacher forcing), and the same numbers come out one state at
a time from a KV-cached decode (tested), so features built from the demonstrations and
features of the states a decoder visits are comparable.

This is the one definition: the lazy learners (``seqil/models/lazy.py``) store and query it,
and the reward-learning learners' ``StateFeatures`` call :func:`decoder_states`. It lives in
the models layer because the acting lazy policy, which ``seqil evaluate`` loads, needs it.
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from seqil.errors import SeqilError


def decoder_pass(model: torch.nn.Module, **inputs: Any) -> tuple[torch.Tensor, Any]:
    """(φ [B, T, d] float32, the model's outputs) of one forward pass of ``model`` on
    ``inputs`` (``input_ids`` / ``encoder_outputs``, ``attention_mask``,
    ``decoder_input_ids``, and optionally a KV cache with ``use_cache=True``).

    The model must be in eval mode: features come from a frozen policy, and dropout would
    make the same state map to a different vector at every call.
    """
    if model.training:
        raise SeqilError(
            "state features come from a frozen policy: put the model in eval mode first"
        )
    outputs = model(**inputs, output_hidden_states=True)
    hidden = getattr(outputs, "decoder_hidden_states", None)
    if not hidden:
        raise SeqilError(
            f"{type(model).__name__} returns no decoder hidden states: state features need "
            "an encoder-decoder model (T5, BART, …)"
        )
    return hidden[-1].float(), outputs


@torch.no_grad()
def decoder_states(
    model: torch.nn.Module,
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    decoder_input_ids: torch.Tensor,
) -> torch.Tensor:
    """[B, T, d] float32 φ(s_t) for t = 0 … T − 1: column t is the state whose prefix is
    ``decoder_input_ids[:, 1 : t + 1]`` (the first column is the decoder start token).

    Args:
        model: an encoder-decoder ``PreTrainedModel`` in eval mode (a frozen copy).
        input_ids, attention_mask: [B, S] the sources.
        decoder_input_ids: [B, T] [start] + prefix; columns past a row's prefix may hold
            padding (their features are computed and meaningless: the caller drops them).
    """
    if model.training:
        raise SeqilError(
            "state features come from a frozen policy: put the model in eval mode first"
        )
    get_encoder = getattr(model, "get_encoder", None)
    get_decoder = getattr(model, "get_decoder", None)
    if callable(get_encoder) and callable(get_decoder):
        # The encoder and decoder stacks alone: the output layer's scores over the whole
        # vocabulary are not needed (py-spy: most of RED's pre-fit was that head). The
        # decoder stack's last hidden state is the model's last decoder hidden state.
        encoded = get_encoder()(input_ids=input_ids, attention_mask=attention_mask)
        # An aligned-input model (seqil.models.aligned) adds the aligned encoder state to
        # its decoder inputs in forward; the decoder stack alone needs them given.
        aligned = getattr(model, "aligned_decoder_embeds", None)
        inputs = (
            {"inputs_embeds": aligned(encoded.last_hidden_state, attention_mask, decoder_input_ids)}
            if callable(aligned)
            else {"input_ids": decoder_input_ids}
        )
        decoded = get_decoder()(
            **inputs,
            encoder_hidden_states=encoded.last_hidden_state,
            encoder_attention_mask=attention_mask,
        )
        return decoded.last_hidden_state.float()
    hidden, _ = decoder_pass(
        model,
        input_ids=input_ids,
        attention_mask=attention_mask,
        decoder_input_ids=decoder_input_ids,
    )
    return hidden


class StateFeatures:
    """φ(s) and φ(s, a) from a frozen copy of ``model`` (copied here, eval mode, no grad).

    Args:
        model: the encoder-decoder policy whose copy defines the features.
        pad_id: the decoder start when the model's config names none.
    """

    def __init__(self, model: torch.nn.Module, pad_id: int) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        start = self.model.config.decoder_start_token_id
        self.start_id = int(pad_id if start is None else start)
        self.state_dim = int(self.model.config.d_model)
        self.pair_dim = 2 * self.state_dim

    def to(self, device: torch.device | str) -> StateFeatures:
        self.model.to(device)
        return self

    def states(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        """[B, T + 1, d]: φ(s_0) … φ(s_T) along the action sequences ``actions`` [B, T]
        (s_t is the prefix actions[:, :t]; s_T follows the last action)."""
        self.model.to(input_ids.device)
        start = torch.full_like(actions[:, :1], self.start_id)
        decoder = torch.cat([start, actions.clamp(min=0)], dim=1)
        return decoder_states(self.model, input_ids, attention_mask, decoder)

    def pairs(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[B, T, 2d]: φ(s_t, a_t) = [φ(s_t); E_out[a_t]] for ``states`` [B, ≥T, d]."""
        embedding = self.model.get_output_embeddings().weight
        steps = actions.shape[1]
        rows = embedding[actions.clamp(min=0, max=embedding.shape[0] - 1)].float()
        return torch.cat([states[:, :steps], rows.to(states.device)], dim=-1)
