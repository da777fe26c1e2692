"""DAgger: dataset aggregation (Ross, Gordon and Bagnell 2011; DESIGN.md §3).

For round i = 0 … N−1:

1. roll in on the training inputs with π_i = β_i π* + (1 − β_i) π̂_i, mixing per state (each
   token is the expert's with probability β_i) or per roll (each sequence is);
2. label every visited state with the oracle's action: D_i = {(s, π*(s))} — one trajectory
   is one training example (decoder inputs = the roll-in, labels = the oracle's actions);
3. aggregate D ← D ∪ D_i and train π̂_{i+1} on D, warm-started from π̂_i.

With β_0 = 1 round 0 is the expert's own trajectories, i.e. behaviour cloning's data. The
gradient-step budget is the one behaviour cloning would spend (``num_train_epochs`` over the
training set), split equally over the rounds, so that learners compare at equal steps.
Each round's data and model are stored under ``rounds/`` (see ``rounds.py``); ``--resume``
continues a killed run from its last completed step and reproduces the uninterrupted run.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from seqil.algorithms.collect import collect
from seqil.algorithms.config import ImitationConfig
from seqil.algorithms.distributed import barrier, is_main
from seqil.algorithms.engine import (
    Prepared,
    check_not_clobbering,
    finish_run,
    make_trainer,
    prepare,
)
from seqil.algorithms.rollin import MIXINGS
from seqil.algorithms.rounds import RoundRecord, RoundStore
from seqil.algorithms.schedules import SCHEDULES, schedule_value
from seqil.errors import SeqilError


@dataclass
class DAggerConfig(ImitationConfig):
    """DAgger's options (plus the shared ones)."""

    algo: str = field(default="dagger", metadata={"help": "the learner"})
    rounds: int = field(default=4, metadata={"help": "aggregation rounds N"})
    beta_schedule: str = field(
        default="exponential",
        metadata={"help": f"expert share β_i over rounds: {', '.join(SCHEDULES)}"},
    )
    beta_start: float = field(default=1.0, metadata={"help": "β_0"})
    beta_end: float = field(default=0.0, metadata={"help": "final β of the linear schedule"})
    beta_p: float = field(default=0.5, metadata={"help": "exponential schedule: β_i = p^i"})
    beta_k: float = field(default=1.0, metadata={"help": "inverse sigmoid: k / (k + e^(i/k))"})
    mixing: str = field(
        default="state", metadata={"help": "mix expert and learner per 'state' or per 'roll'"}
    )
    rollin_sample: bool = field(
        default=False, metadata={"help": "sample the learner's roll-in actions (else greedy)"}
    )
    rollin_temperature: float = field(
        default=1.0, metadata={"help": "softmax temperature of sampled roll-ins"}
    )
    rollin_examples: int | None = field(
        default=None, metadata={"help": "training inputs rolled in per round (unset: all)"}
    )
    steps_per_round: int | None = field(
        default=None,
        metadata={"help": "gradient steps per round (unset: BC's budget split over rounds)"},
    )

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise SeqilError(f"rounds must be >= 1, got {self.rounds}")
        if self.beta_schedule not in SCHEDULES:
            raise SeqilError(f"beta_schedule must be one of {', '.join(SCHEDULES)}")
        if self.mixing not in MIXINGS:
            raise SeqilError(f"mixing must be one of {', '.join(MIXINGS)}")
        for name in ("beta_start", "beta_end", "beta_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SeqilError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.rollin_temperature <= 0:
            raise SeqilError("rollin_temperature must be > 0")
        for name in ("rollin_examples", "steps_per_round"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise SeqilError(f"{name} must be >= 1 when set, got {value}")
        super().__post_init__()

    def beta(self, i: int) -> float:
        return schedule_value(
            self.beta_schedule,
            i,
            start=self.beta_start,
            end=self.beta_end,
            horizon=max(self.rounds - 1, 1),
            p=self.beta_p,
            k=self.beta_k,
        )


def steps_per_round(config: DAggerConfig, train_size: int) -> int:
    """BC's step budget (epochs × batches per epoch) divided equally over the rounds."""
    if config.steps_per_round is not None:
        return config.steps_per_round
    if config.max_steps and config.max_steps > 0:
        return max(1, math.ceil(config.max_steps / config.rounds))
    from seqil.algorithms.distributed import world

    # The global batch: under DDP each of the ranks draws per_device_train_batch_size rows.
    global_batch = config.per_device_train_batch_size * world()[1]
    batches = math.ceil(train_size / global_batch)
    return max(1, math.ceil(config.num_train_epochs * batches / config.rounds))


def round_inputs(prepared: Prepared, config: DAggerConfig, i: int) -> Any:
    """The training inputs rolled in during round ``i`` (a seeded subset when asked)."""
    train = prepared.train
    if config.rollin_examples is None or config.rollin_examples >= len(train):
        return train
    return train.shuffle(seed=config.seed * 1000 + i).select(range(config.rollin_examples))


Collector = Callable[..., Any]
"""(prepared, inputs, *, beta, seed, desc) -> a labelled round (a datasets.Dataset)."""


def dagger_collector(config: DAggerConfig, with_costs: bool = False) -> Collector:
    """Roll in with the mixture and label every state with the oracle (``collect``)."""

    def collector(prepared: Prepared, inputs: Any, *, beta: float, seed: int, desc: str):
        return collect(
            prepared,
            inputs,
            beta=beta,
            mixing=config.mixing,
            sample=config.rollin_sample,
            temperature=config.rollin_temperature,
            seed=seed,
            with_costs=with_costs,
            desc=desc,
        )

    return collector


def train_rounds(
    config: DAggerConfig,
    collector: Collector | None = None,
    trainer_kwargs: dict[str, Any] | None = None,
) -> tuple[Prepared, int]:
    """The aggregation loop shared by DAgger and AggreVaTe; returns (prepared, steps)."""
    from datasets import concatenate_datasets

    from seqil.models import load_model

    collector = collector or dagger_collector(config)
    check_not_clobbering(config)
    # Under DDP rank 0 writes the rounds; the barriers keep the other ranks' reads after it.
    store = RoundStore(config.output_dir, writer=is_main())
    prepared = prepare(config)
    manifest = store.open(config.algo, config.seed, prepared.task.oracle_name, config.resume)
    barrier()
    budget = steps_per_round(config, len(prepared.train))
    in_memory = -1  # the round whose policy prepared.model holds (-1: the initial one)
    for i in range(config.rounds):
        record = manifest.rounds[i] if i < len(manifest.rounds) else None
        if record is not None and record.trained:
            continue
        if in_memory != i - 1:  # resumed: continue from the policy round i-1 trained
            prepared.model = load_model(str(store.model_dir(i - 1)))
            in_memory = i - 1
        beta = config.beta(i)
        if record is None or not record.collected:
            data = collector(
                prepared,
                round_inputs(prepared, config, i),
                beta=beta,
                seed=config.seed * 1000 + i,
                desc=f"round {i} roll-in (beta={beta:.3g})",
            )
            store.save_data(i, data)
            record = RoundRecord(index=i, beta=beta, examples=len(data), collected=True)
            manifest = store.update(manifest, record)
            barrier()
        aggregate = concatenate_datasets([store.load_data(j) for j in range(i + 1)])
        check_same_aggregate(aggregate, i)
        args = copy.copy(config)
        args.seed = config.seed + i
        args.max_steps = budget
        trainer = make_trainer(prepared, aggregate, args=args, **(trainer_kwargs or {}))
        trainer.train()
        store.save_model(i, prepared.model)
        manifest = store.update(manifest, replace(record, trained=True))
        barrier()
        in_memory = i
    if in_memory != config.rounds - 1:
        prepared.model = load_model(str(store.model_dir(config.rounds - 1)))
    return prepared, budget * config.rounds


def check_same_aggregate(aggregate: Any, round_index: int) -> str:
    """Under DDP: a digest of the aggregate, checked equal on every rank (and logged)."""
    import hashlib
    import sys

    from seqil.algorithms.distributed import gather_rows, world

    rank, size = world()
    if size == 1:
        return ""  # one process: nothing to compare, no pass over the aggregate
    digest = hashlib.blake2b(digest_size=8)
    for row in aggregate.select_columns(["input_ids", "labels"]):
        digest.update(repr((row["input_ids"], row["labels"])).encode())
    value = digest.hexdigest()
    if size > 1:
        seen = gather_rows({"digest": [value]})["digest"]
        print(
            f"round {round_index}: rank {rank} aggregate of {len(aggregate)} rows, digest {value}",
            file=sys.stderr,
            flush=True,
        )
        if len(set(seen)) != 1:
            raise SeqilError(f"round {round_index}: the ranks hold different aggregates {seen}")
    return value


def train(config: DAggerConfig) -> dict[str, Any]:
    """Run DAgger; return the dev metrics of the final policy."""
    prepared, total_steps = train_rounds(config)
    return finish_run(prepared, total_steps)
