"""The candidate form of every task's action mask equals the full [B, V] mask."""

from __future__ import annotations

import pytest
import torch

from seqil.mdp.batching import pad_batch
from seqil.tasks import get_task

CASES = {
    "ner": dict(max_source_length=8, max_target_length=8),
    "ner-iob2": dict(max_source_length=8, max_target_length=8, iob2_constraints=True),
    "descramble": dict(max_source_length=8, max_target_length=10),
    "descramble-open": dict(max_source_length=8, max_target_length=10, bag_constrained=False),
    "summarize": dict(max_source_length=24, max_target_length=8),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def setting(request):
    name = request.param
    task = get_task(name.split("-")[0], **CASES[name])
    train = task.load(split="train").select(range(40))
    tok = task.build_tokenizer(train)
    return name, task, tok, task.encode(train, tok)


def random_prefixes(sources, labels, tok, width, generator):
    """Prefixes mixing reference tokens, source tokens, random ids, pads and EOS."""
    batch = sources.shape[0]
    pool = torch.cat(
        [sources, labels, torch.randint(0, len(tok), (batch, 8), generator=generator)], 1
    )
    pick = torch.randint(0, pool.shape[1], (batch, width), generator=generator)
    prefix = pool.gather(1, pick)
    # Ends some rows early with padding (a finished row in a padded batch).
    cut = torch.randint(0, width + 1, (batch, 1), generator=generator)
    return prefix.masked_fill(torch.arange(width)[None, :] >= cut, tok.pad_token_id)


def test_candidate_mask_equals_the_full_mask(setting) -> None:
    name, task, tok, encoded = setting
    pad = tok.pad_token_id
    sources = pad_batch(encoded["input_ids"], pad)
    labels = pad_batch(encoded["labels"], pad)
    candidates = task.action_candidates(sources, tok)
    if name in ("summarize", "descramble-open"):
        assert candidates is None  # open vocabularies: no small fixed set
        # The generic path still works given any candidate ids.
        candidates = torch.randint(0, len(tok), (sources.shape[0], 12))
    else:
        assert candidates.shape[0] == sources.shape[0]
        for row in candidates.tolist():  # each id at most once per row (pad aside)
            ids = [i for i in row if i != pad]
            assert len(ids) == len(set(ids))
    generator = torch.Generator().manual_seed(0)
    for width in range(0, task.max_target_length + 2):
        prefix = random_prefixes(sources, labels, tok, width, generator)
        full = task.action_mask(sources, prefix, tok)
        fast = task.candidate_mask(sources, prefix, candidates, tok)
        assert torch.equal(fast, full.gather(1, candidates)), (name, width)
        if name in ("ner", "ner-iob2", "descramble"):
            # Every allowed action is a candidate: the candidate head loses nothing.
            assert torch.equal(fast.sum(1), full.sum(1)), (name, width)
