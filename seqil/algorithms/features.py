"""The one state(-action) representation of the reward-learning and lazy learners.

GAIL's and AIRL's discriminators, RED's random and predictor networks, DRIL's cost and the
lazy learners' nearest-neighbour store all see a state s_t = (x, ŷ_<t) the same way:

    φ(s_t)    = the last decoder hidden state of a FROZEN copy of a policy after the decoder
                input [start] + ŷ_<t (the source enters through its encoder),
    φ(s_t, a) = [φ(s_t); E_out[a]]  with E_out[a] that copy's output-embedding row of a.

φ(s_t) is ``seqil.models.features.decoder_states`` — the same numbers the lazy learners
(knn, lwl) store and query. The frozen copy is the run's starting policy — ``--model``
(e.g. a BC run folder, the talk's setting) or the freshly built tiny T5 — taken once,
before any update, and never trained. It carries no information about the example's
reference beyond what a pair itself shows: an expert pair is the reference prefix and its
next token, a policy pair the policy's own prefix and action, and φ reads nothing else
(docs/design.md §4.11). (The lazy learners freeze a BC-trained policy instead: their
features must already separate the expert's states.)
"""

from __future__ import annotations

import copy

import torch

from seqil.models.features import decoder_states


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
