"""Shared fixtures.

The real data sets live outside the repository (``../shared/data`` or ``$SEQIL_DATA_DIR``);
tests that need them skip with a message where the folder is absent.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    env = os.environ.get("SEQIL_DATA_DIR")
    candidates = [Path(env)] if env else []
    candidates.append(REPO_ROOT.parent / "shared" / "data")
    for path in candidates:
        if path.is_dir():
            return path
    return None


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The folder of real data sets; skips the test where it is absent."""
    path = shared_data_dir()
    if path is None:
        pytest.skip("real data not found: set SEQIL_DATA_DIR or place it at ../shared/data")
    return path


def load_script(relative: str) -> ModuleType:
    """A repository script (``benchmarks/…``, ``tasks/…``) imported as a module, for tests
    of its functions; registered in ``sys.modules`` so its dataclasses resolve."""
    path = REPO_ROOT / relative
    name = "script_" + path.stem
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def tiny_descramble(rows: int, length: int = 8):
    """(task, tokenizer, encoded first ``rows`` training rows, a tiny T5 in eval mode, its
    TaskActions) on the embedded descrambling sentences: the shared setup of the tests that
    run a policy through the bag mask."""
    import torch

    from seqil.mdp.actions import TaskActions
    from seqil.models import build_default_model
    from seqil.tasks import get_task

    task = get_task("descramble", max_source_length=length, max_target_length=length)
    train = task.load(split="train").select(range(rows))
    tok = task.build_tokenizer(train)
    encoded = task.encode(train, tok)
    torch.manual_seed(0)
    net = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id).eval()
    return task, tok, encoded, net, TaskActions(task, tok, net.config.vocab_size)
