"""A small joint run on the embedded smoke family, shared by the multitask tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from seqil.cli.main import main

REPO = Path(__file__).resolve().parents[3]
SMOKE = str(REPO / "tasks" / "multitask" / "families" / "smoke.yaml")
NAMES = ["ner_person", "ner_location", "descramble_pydoc"]
COMMON = ["--family", SMOKE, "--max-eval-examples", "12", "--d-model", "32",
          "--per-device-train-batch-size", "8", "--report-to", "none"]  # fmt: skip


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 steps of joint BC with mixed batches, seed 0."""
    out = tmp_path_factory.mktemp("joint") / "bc"
    code = main(["train", "--algo", "joint", *COMMON, "--max-steps", "12",
                 "--task-batching", "mixed", "--seed", "0", "--output-dir", str(out)])  # fmt: skip
    assert code == 0
    return out
