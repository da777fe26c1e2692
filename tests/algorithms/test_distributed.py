"""DAgger under `accelerate launch` with 2 CPU processes (gloo): each rank rolls in on its
shard, both hold the same aggregate, and the run equals one process on the same global
batch with the same seed."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

COMMON = [
    "train", "--algo", "dagger", "--task", "ner", "--max-train-examples", "64",
    "--max-eval-examples", "16", "--rounds", "2", "--beta-schedule", "linear",
    "--beta-start", "1", "--beta-end", "0", "--dropout-rate", "0", "--num-train-epochs", "2",
    "--learning-rate", "0.003", "--disable-tqdm", "true", "--use-cpu", "true", "--seed", "0",
]  # fmt: skip


def _accelerate() -> str:
    found = shutil.which("accelerate", path=str(Path(sys.executable).parent))
    if found is None:
        pytest.skip("the accelerate launcher is not installed next to this Python")
    return found


def test_two_processes_equal_one(tmp_path: Path) -> None:
    from datasets import load_from_disk
    from safetensors.torch import load_file

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launch = [
        _accelerate(), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "seqil.cli.main",
    ]  # fmt: skip
    per_rank = ["--per-device-train-batch-size", "8", "--output-dir", str(tmp_path / "two")]
    two = subprocess.run(
        [*launch, *COMMON, *per_rank],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert two.returncode == 0, two.stderr[-3000:]
    one = subprocess.run(
        [sys.executable, "-m", "seqil.cli.main", *COMMON, "--per-device-train-batch-size", "16",
         "--output-dir", str(tmp_path / "one")],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert one.returncode == 0, one.stderr[-3000:]

    # Both ranks report the same aggregate in every round (the digest is fixed-width: the
    # two ranks' stderr lines can interleave without a newline between them).
    digests = re.findall(
        r"round (\d+): rank (\d+) aggregate of (\d+) rows, digest ([0-9a-f]{16})", two.stderr
    )
    by_round: dict[str, set[str]] = {}
    for round_index, _, _, digest in digests:
        by_round.setdefault(round_index, set()).add(digest)
    assert sorted(by_round) == ["0", "1"] and {len(v) for v in by_round.values()} == {1}
    assert {rank for _, rank, _, _ in digests} == {"0", "1"}
    # The gathered rounds equal the single process's, row for row.
    for i in (0, 1):
        a = load_from_disk(str(tmp_path / "one" / "rounds" / f"round-00{i}" / "data"))
        b = load_from_disk(str(tmp_path / "two" / "rounds" / f"round-00{i}" / "data"))
        assert a["decoder_input_ids"] == b["decoder_input_ids"] and a["labels"] == b["labels"]
    # Same final weights (up to the order of floating-point sums) and metrics.
    wa = load_file(str(tmp_path / "one" / "model.safetensors"))
    wb = load_file(str(tmp_path / "two" / "model.safetensors"))
    assert max(float((wa[k] - wb[k]).abs().max()) for k in wa) < 1e-3
    ma = json.loads((tmp_path / "one" / "metrics.json").read_text())
    mb = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert ma["train_steps"] == mb["train_steps"]
    for key in ("token_accuracy", "oracle_loss"):
        assert mb[key] == pytest.approx(ma[key], abs=1e-6)


def test_an_undistributed_multi_process_launch_is_refused(tmp_path: Path) -> None:
    """The README's `accelerate launch --multi_gpu` on a CPU without `--use-cpu true`: the
    Trainer finds no GPU for DDP and used to train two unsynchronised copies (weights 0.024
    apart from one process) into one folder, with only a transformers warning."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launch = [
        _accelerate(), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "seqil.cli.main",
        "train", "--algo", "bc", "--max-steps", "1", "--output-dir", str(tmp_path / "run"),
    ]  # fmt: skip
    result = subprocess.run(launch, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode != 0
    assert "seqil: error: launched as 2 processes" in result.stderr
    assert "--use-cpu true" in result.stderr
    assert "seqil/algorithms" not in result.stderr  # a one-line error, not our traceback
    assert not (tmp_path / "run" / "metrics.json").exists()
