"""On-disk storage of aggregation rounds, with a versioned manifest.

Layout under a run folder::

    rounds/manifest.json          format version, algorithm, seed, oracle, one record a round
    rounds/round-000/data/        the round's labelled trajectories (a Hugging Face dataset)
    rounds/round-000/model/       the policy trained on the aggregate after this round
    rounds/round-000/optimizer/   the optimizer and LR-scheduler state at the end of that
                                  training (``optimizer.pt``, ``scheduler.pt``: tensors and
                                  plain values only, read back with ``weights_only=True``)

Every write goes to a temporary name first and is renamed into place, and the manifest is
rewritten atomically after each step, so a run killed at any moment resumes from the last
completed step with no round lost or duplicated. A round's ``trained`` flag is written only
after its model and optimizer state are both in place.

``round_seed`` derives every per-round random stream (the Trainer's data order and dropout,
the roll-in's sampling, the choice of roll-in inputs) from (run seed, round, purpose).

See docs/design.md §4.4.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from seqil.errors import SeqilError

# 2: records carry the round's gradient steps; rounds save their optimizer / scheduler state.
FORMAT_VERSION = 2

SEED_PURPOSES = ("train", "collect", "inputs", "data")
"""What a round seed is for: the Trainer's ``seed`` (dropout, data order), the roll-in's
generator, the shuffle choosing ``rollin_examples`` inputs, the Trainer's ``data_seed``."""


def round_seed(seed: int, round_index: int, purpose: str) -> int:
    """A 31-bit seed for stream ``purpose`` of round ``round_index`` of the run seeded ``seed``.

    Hashed by NumPy's ``SeedSequence([seed, round, purpose])`` rather than ``seed + round``:
    with the sum, round 1 of seed 0 and round 0 of seed 1 drew the same stream, so runs meant
    to be independent repeats shared their data order and dropout. Distinct triples give
    distinct, uncorrelated streams (tested over seeds 0-9, rounds 0-9 and every purpose).
    """
    import numpy as np

    if purpose not in SEED_PURPOSES:
        raise SeqilError(f"unknown seed purpose {purpose!r}; expected one of {SEED_PURPOSES}")
    if round_index < 0:
        raise SeqilError(f"round index must be >= 0, got {round_index}")
    # SeedSequence takes non-negative entropy: a negative seed maps to its 64-bit two's
    # complement, which is injective over int64.
    entropy = [int(seed) % 2**64, int(round_index), SEED_PURPOSES.index(purpose)]
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint32)[0] >> 1)


@dataclass(frozen=True)
class RoundRecord:
    """One aggregation round: what was collected, whether the policy was trained on it and
    with how many gradient steps (``steps``, 0 until trained)."""

    index: int
    beta: float
    examples: int
    collected: bool = False
    trained: bool = False
    steps: int = 0

    def __post_init__(self) -> None:
        if self.index < 0:
            raise SeqilError(f"round index must be >= 0, got {self.index}")
        if not 0.0 <= self.beta <= 1.0:
            raise SeqilError(f"round {self.index}: beta must be in [0, 1], got {self.beta}")
        if self.examples < 0:
            raise SeqilError(f"round {self.index}: examples must be >= 0")
        if self.steps < 0:
            raise SeqilError(f"round {self.index}: steps must be >= 0")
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

    def save_optimizer(self, index: int, optimizer: Any, scheduler: Any) -> None:
        """The optimizer's and LR scheduler's ``state_dict`` after round ``index``'s training."""
        if not self.writer:
            return
        import torch

        def write(folder: str) -> None:
            Path(folder).mkdir(parents=True)
            torch.save(optimizer.state_dict(), Path(folder) / "optimizer.pt")
            torch.save(scheduler.state_dict(), Path(folder) / "scheduler.pt")

        self._atomic_dir(self.round_dir(index) / "optimizer", write)

    def load_optimizer(self, index: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """(optimizer state, scheduler state) saved after round ``index``.

        Read with ``weights_only=True``: tensors and plain containers only, never arbitrary
        pickled objects (a run folder may come from elsewhere).
        """
        import torch

        folder = self.round_dir(index) / "optimizer"
        states = []
        for name in ("optimizer.pt", "scheduler.pt"):
            path = folder / name
            if not path.is_file():
                raise SeqilError(
                    f"{path}: round {index} is marked trained but its optimizer state is missing"
                )
            try:
                states.append(torch.load(path, map_location="cpu", weights_only=True))
            except Exception as error:  # noqa: BLE001 — unreadable or unsafe: one clear line
                raise SeqilError(f"{path}: not a readable optimizer state ({error})") from None
        return states[0], states[1]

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
