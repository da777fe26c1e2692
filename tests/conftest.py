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
