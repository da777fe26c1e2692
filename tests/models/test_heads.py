"""The candidate-only output layer equals the full projection's candidate columns."""

from __future__ import annotations

import torch

from seqil.models import build_default_model
from seqil.models.heads import CandidateHead, candidate_head, supports_candidate_head


def test_candidate_head_equals_the_gathered_full_logits_and_trains_the_tied_weights() -> None:
    torch.manual_seed(0)
    model = build_default_model(40, d_model=16, num_layers=1, num_decoder_layers=1).eval()
    source = torch.randint(3, 40, (2, 5))
    decoder = torch.randint(3, 40, (2, 4))
    candidates = torch.tensor([[1, 7, 9], [1, 30, 2]])
    full = model(input_ids=source, decoder_input_ids=decoder).logits
    head = model.lm_head
    with candidate_head(model, candidates):
        assert isinstance(model.lm_head, CandidateHead)
        part = model(input_ids=source, decoder_input_ids=decoder).logits
    assert model.lm_head is head  # restored
    assert part.shape == (2, 4, 3)
    torch.testing.assert_close(part, full.gather(2, candidates[:, None, :].expand(-1, 4, -1)))
    part.sum().backward()
    grad = head.weight.grad
    assert grad is not None
    # Only the candidates' output rows get a gradient through the head (rows used as
    # decoder or encoder inputs get one through the embedding; pick one used by neither).
    unused = sorted(set(range(40)) - set(source.flatten().tolist()) - set(
        decoder.flatten().tolist()) - set(candidates.flatten().tolist()))  # fmt: skip
    assert torch.count_nonzero(grad[unused]) == 0
    assert torch.count_nonzero(grad[7]) > 0


def test_a_head_followed_by_a_bias_cannot_be_swapped() -> None:
    model = build_default_model(20, d_model=8, num_layers=1, num_decoder_layers=1)
    assert supports_candidate_head(model)
    model.register_buffer("final_logits_bias", torch.zeros(1, 20))  # as BART has
    assert not supports_candidate_head(model)
