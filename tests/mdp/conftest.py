"""Shared fixtures of the MDP-layer tests: a toy tiny T5 and a random batch for roll-ins."""

from __future__ import annotations

import pytest
import torch

from seqil.models import build_default_model

#: The toy vocabulary of ``model`` / ``batch`` (test_rollin.py and test_device.py use it).
TOY_PAD, TOY_EOS, TOY_V = 0, 1, 24


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_default_model(TOY_V, pad_id=TOY_PAD, eos_id=TOY_EOS).eval()


@pytest.fixture(scope="module")
def batch():
    """(source [6, 7], attention mask, references [6, 5], reference lengths [6])."""
    g = torch.Generator().manual_seed(1)
    source = torch.randint(3, TOY_V, (6, 7), generator=g)
    references = torch.randint(3, TOY_V, (6, 5), generator=g)
    return source, torch.ones_like(source), references, torch.tensor([5, 4, 3, 5, 2, 1])
