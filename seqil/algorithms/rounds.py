"""On-disk storage of aggregation rounds, with a versioned manifest.

Layout under a run folder::

    rounds/manifest.json          format version, algorithm, seed, oracle, one record a round
    rounds/round-000/data/        the round's labelled trajectories (a Hugging Face dataset)
    rounds/round-000/model/       the policy trained on the aggregate after this round

Every write goes to a temporary name first and is renamed into place, and the manifest is
rewritten atomically after each step, so a run killed at any moment resumes from the last
completed step with no round lost or duplicated.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from seqil.errors import SeqilError

FORMAT_VERSION = 1


@dataclass(frozen=True)
class RoundRecord:
    """One aggregation round: what was collected and whether the policy was trained on it."""

    index: int
    beta: float
    examples: int
    collected: bool = False
    trained: bool = False

    def __post_init__(self) -> None:
        if self.index < 0:
            raise SeqilError(f"round index must be >= 0, got {self.index}")
        if not 0.0 <= self.beta <= 1.0:
            raise SeqilError(f"round {self.index}: beta must be in [0, 1], got {self.beta}")
        if self.examples < 0:
            raise SeqilError(f"round {self.index}: examples must be >= 0")
        if self.trained and not self.collected:
            raise SeqilError(f"round {self.index}: trained before it was collected")


@dataclass(frozen=True)
class Manifest:
    """The run's identity and its rounds; a resumed run must match the identity."""

    algo: str
    seed: int
    oracle: str
    rounds: tuple[RoundRecord, ...] = ()
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if self.format_version != FORMAT_VERSION:
            raise SeqilError(
                f"rounds manifest has format version {self.format_version}; this seqil reads "
                f"version {FORMAT_VERSION}"
            )
        for position, record in enumerate(self.rounds):
            if record.index != position:
                raise SeqilError(f"rounds manifest: round {position} is numbered {record.index}")

    def to_json(self) -> dict[str, Any]:
        payload = asdict(self)
        payload["rounds"] = [asdict(r) for r in self.rounds]
        return payload

    @classmethod
    def from_json(cls, payload: dict[str, Any], path: str) -> Manifest:
        try:
            rounds = tuple(RoundRecord(**r) for r in payload.get("rounds", []))
            fields = {k: payload[k] for k in ("algo", "seed", "oracle", "format_version")}
        except (KeyError, TypeError) as error:
            raise SeqilError(f"{path}: not a seqil rounds manifest ({error})") from None
        return cls(rounds=rounds, **fields)


class RoundStore:
    """Reads and writes the rounds of one run folder.

    ``writer=False`` (the non-zero ranks of a multi-process run) reads but never writes:
    rank 0 writes, and the learner puts a barrier between its writes and the others' reads.
    """

    def __init__(self, run_dir: str | os.PathLike[str], writer: bool = True) -> None:
        self.root = Path(run_dir) / "rounds"
        self.manifest_path = self.root / "manifest.json"
        self.writer = writer

    # ------------------------------------------------------------------ manifest
    def open(self, algo: str, seed: int, oracle: str, resume: bool) -> Manifest:
        """The manifest to continue (``resume``) or a fresh one (clearing old rounds)."""
        if resume and self.manifest_path.exists():
            manifest = self.read()
            if (manifest.algo, manifest.seed, manifest.oracle) != (algo, seed, oracle):
                raise SeqilError(
                    f"{self.manifest_path}: the saved run is algo={manifest.algo} "
                    f"seed={manifest.seed} oracle={manifest.oracle}; cannot resume it as "
                    f"algo={algo} seed={seed} oracle={oracle}"
                )
            return manifest
        if self.root.exists() and self.writer:
            shutil.rmtree(self.root)
        manifest = Manifest(algo=algo, seed=seed, oracle=oracle)
        self.write(manifest)
        return manifest

    def read(self) -> Manifest:
        try:
            payload = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as error:
            raise SeqilError(f"{self.manifest_path}: not valid JSON ({error})") from None
        return Manifest.from_json(payload, str(self.manifest_path))

    def write(self, manifest: Manifest) -> None:
        if not self.writer:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.manifest_path.with_name("manifest.json.tmp")
        tmp.write_text(json.dumps(manifest.to_json(), indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.manifest_path)

    def update(self, manifest: Manifest, record: RoundRecord) -> Manifest:
        """Replace (or append) ``record`` and persist the manifest."""
        rounds = list(manifest.rounds)
        if record.index < len(rounds):
            rounds[record.index] = record
        elif record.index == len(rounds):
            rounds.append(record)
        else:
            raise SeqilError(f"round {record.index} written before round {len(rounds)}")
        manifest = replace(manifest, rounds=tuple(rounds))
        self.write(manifest)
        return manifest

    # ------------------------------------------------------------------ round contents
    def round_dir(self, index: int) -> Path:
        return self.root / f"round-{index:03d}"

    def save_data(self, index: int, dataset: Any) -> None:
        if not self.writer:
            return
        self._atomic_dir(self.round_dir(index) / "data", dataset.save_to_disk)

    def load_data(self, index: int) -> Any:
        from datasets import load_from_disk

        path = self.round_dir(index) / "data"
        if not path.is_dir():
            raise SeqilError(f"{path}: round {index} is marked collected but its data is missing")
        return load_from_disk(str(path))

    def save_model(self, index: int, model: Any) -> None:
        if not self.writer:
            return
        self._atomic_dir(self.round_dir(index) / "model", model.save_pretrained)

    def model_dir(self, index: int) -> Path:
        return self.round_dir(index) / "model"

    @staticmethod
    def _atomic_dir(target: Path, writer: Any) -> None:
        tmp = target.with_name(target.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        target.parent.mkdir(parents=True, exist_ok=True)
        writer(str(tmp))
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
