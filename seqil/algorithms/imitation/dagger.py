"""DAgger: dataset aggregation (Ross, Gordon and Bagnell 2011; docs/design.md §4.4).

For round i = 0 … N−1:

1. roll in on the training inputs with π_i = β_i π* + (1 − β_i) π̂_i, mixing per state (each
   token is the expert's with probability β_i) or per roll (each sequence is);
2. label every visited state with the oracle's action: D_i = {(s, π*(s))} — one trajectory
   is one training example (decoder inputs = the roll-in, labels = the oracle's actions);
3. aggregate D ← D ∪ D_i and train π̂_{i+1} on D, warm-started from π̂_i.

With β_0 = 1 round 0 is the expert's own trajectories, i.e. behaviour cloning's data.
Training continues ONE optimizer and ONE learning-rate schedule over all rounds: AdamW's
moments carry over from round to round and the schedule (warm-up included) is laid over the
run's total steps, so the learning rate decays once instead of restarting at its peak each
round. Two step budgets (see ``DAggerConfig``): BC's, split equally over the rounds (the
default, so that learners compare at equal gradient steps), or ``round_epochs`` epochs on the
aggregate per round (the paper's "train on D"). Each round's data, model and optimizer state
are stored under ``rounds/`` (see ``rounds.py``); ``--resume`` continues a killed run from its
last completed round and reproduces the uninterrupted run bit for bit. Every per-round random
stream comes from ``round_seed(seed, round, purpose)``, so no two seeds share one.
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
from seqil.algorithms.rounds import RoundRecord, RoundStore, round_seed
from seqil.algorithms.schedules import SCHEDULES, schedule_value
from seqil.algorithms.setup import Prepared, prepare
from seqil.algorithms.trainer import finish_run, make_trainer
from seqil.errors import SeqilError
from seqil.mdp.rollin import MIXINGS
from seqil.runs import check_not_clobbering


@dataclass
class DAggerConfig(ImitationConfig):
    """DAgger's options (plus the shared ones).

    Step budget and what it buys. By default the N rounds share behaviour cloning's budget
    S = ⌈E·n/B⌉ gradient steps (E = ``num_train_epochs``, n training inputs, B the global
    batch; or ``max_steps``), S/N per round, so every learner is compared at equal steps. The
    aggregate of round i holds i + 1 equal-sized data sets of which one (round 0, β_0 = 1) is
    the reference states, so round i spends 1/(i + 1) of its steps on them: over the run
    (E/N)·H_N epochs of reference states (H_N = 1 + 1/2 + … + 1/N) against BC's E — for
    N = 4, 0.52·E, about half of BC's passes; the rest go to the learner's own states.
    ``round_epochs`` = k instead trains k epochs on the aggregate each round (the paper's
    form): round i takes k·⌈(i + 1)·n/B⌉ steps, k·N(N + 1)/2 epochs of n in all (e.g. 10·k
    for N = 4), k·N of them on reference states; the steps it took are reported per round
    in ``rounds/manifest.json`` and in ``metrics.json`` (``train_steps``,
    ``round_<i>_steps``). A comparison must say which budget each row used.
    """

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
    round_epochs: float | None = field(
        default=None,
        metadata={
            "help": "train each round this many epochs on the aggregate (the paper's form; "
            "unset: BC's step budget split over the rounds)"
        },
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
        if self.round_epochs is not None:
            if not self.round_epochs > 0:
                raise SeqilError(f"round_epochs must be > 0 when set, got {self.round_epochs}")
            if self.steps_per_round is not None or (self.max_steps and self.max_steps > 0):
                raise SeqilError(
                    "round_epochs sets each round's steps from its aggregate; give it or "
                    "steps_per_round / max_steps, not both"
                )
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


def updates_per_epoch(config: DAggerConfig, examples: int) -> int:
    """Optimizer updates in one pass over ``examples`` rows: ⌈⌈examples / global batch⌉ /
    gradient accumulation⌉, as the Trainer counts an epoch (at least 1)."""
    from seqil.algorithms.distributed import world

    # The global batch: under DDP each of the ranks draws per_device_train_batch_size rows.
    global_batch = config.per_device_train_batch_size * world()[1]
    batches = math.ceil(examples / global_batch)
    return max(1, math.ceil(batches / max(1, config.gradient_accumulation_steps)))


def steps_per_round(config: DAggerConfig, train_size: int) -> int:
    """BC's step budget (epochs × updates per epoch) divided equally over the rounds."""
    if config.steps_per_round is not None:
        return config.steps_per_round
    if config.max_steps and config.max_steps > 0:
        return max(1, math.ceil(config.max_steps / config.rounds))
    updates = updates_per_epoch(config, train_size)
    return max(1, math.ceil(config.num_train_epochs * updates / config.rounds))


def round_steps(config: DAggerConfig, prepared: Prepared) -> list[int]:
    """The gradient steps of every round, planned before the first one trains.

    The one LR schedule spans their sum, so it must be known up front. With
    ``round_epochs`` = k, round i takes k epochs of its aggregate, whose size is planned as
    one example per rolled-in input (what DAgger's and LOLS's collectors return; checked
    after each collection).
    """
    if config.round_epochs is None:
        return [steps_per_round(config, len(prepared.train))] * config.rounds
    out, aggregate = [], 0
    for i in range(config.rounds):
        aggregate += planned_examples(prepared, config, i)
        out.append(max(1, math.ceil(config.round_epochs * updates_per_epoch(config, aggregate))))
    return out


def announce_rounds(config: DAggerConfig, prepared: Prepared, plan: list[int]) -> None:
    """Say before the first round what the run will do: the roll-ins are not gradient
    steps, so ``--max-steps`` does not bound them (a round over every training input of a
    large corpus can take far longer than its steps)."""
    import sys

    if not is_main():
        return
    inputs = planned_examples(prepared, config, 0)
    print(
        f"{config.algo}: {config.rounds} rounds; each rolls in {inputs} of "
        f"{len(prepared.train)} training inputs (--rollin-examples) and labels every state "
        f"with the oracle, then trains {', '.join(map(str, plan))} steps (--max-steps / "
        "--steps-per-round bound the steps, not the roll-ins)",
        file=sys.stderr,
        flush=True,
    )


def planned_examples(prepared: Prepared, config: DAggerConfig, i: int) -> int:
    """Rows round ``i`` adds to the aggregate: one per input ``round_inputs`` rolls in."""
    if config.rollin_examples is None:
        return len(prepared.train)
    return min(config.rollin_examples, len(prepared.train))


Collector = Callable[..., Any]
"""(prepared, inputs, *, beta, seed, desc) -> a labelled round (a datasets.Dataset)."""


def round_inputs(train: Any, examples: int | None, seed: int, i: int) -> Any:
    """The training inputs rolled in during round ``i``: all of ``train``, or a subset of
    ``examples`` drawn with the round's own seed."""
    if examples is None or examples >= len(train):
        return train
    return train.shuffle(seed=round_seed(seed, i, "inputs")).select(range(examples))


def collect_round(
    prepared: Prepared,
    train: Any,
    i: int,
    *,
    beta: float,
    seed: int,
    collector: Collector,
    examples: int | None = None,
    desc: str | None = None,
) -> Any:
    """DAgger's round ``i`` (the one implementation, used by ``train_rounds`` and by
    ``seqil.callbacks.DAggerCallback``): roll in with π_i = β π* + (1 − β) π̂ on the round's
    inputs and label every visited state, each random stream from ``round_seed(seed, i, …)``.
    Returns the labelled trajectories, one example per input."""
    return collector(
        prepared,
        round_inputs(train, examples, seed, i),
        beta=beta,
        seed=round_seed(seed, i, "collect"),
        desc=desc or f"round {i} roll-in (beta={beta:.3g})",
    )


def rollin_collector(
    *, mixing: str = "state", sample: bool = False, temperature: float = 1.0,
    with_costs: bool = False,
) -> Collector:  # fmt: skip
    """Roll in with the mixture and label every state with the oracle (``collect``)."""

    def collector(prepared: Prepared, inputs: Any, *, beta: float, seed: int, desc: str):
        return collect(
            prepared,
            inputs,
            beta=beta,
            mixing=mixing,
            sample=sample,
            temperature=temperature,
            seed=seed,
            with_costs=with_costs,
            desc=desc,
        )

    return collector


def dagger_collector(config: DAggerConfig, with_costs: bool = False) -> Collector:
    """``rollin_collector`` with the config's roll-in options."""
    return rollin_collector(
        mixing=config.mixing, sample=config.rollin_sample,
        temperature=config.rollin_temperature, with_costs=with_costs,
    )  # fmt: skip


def train_rounds(
    config: DAggerConfig,
    collector: Collector | None = None,
    trainer_kwargs: dict[str, Any] | None = None,
) -> tuple[Prepared, int]:
    """The aggregation loop shared by DAgger and AggreVaTe; returns (prepared, steps).

    One optimizer and one LR scheduler, built once for the run's total steps, are handed
    to every round's Trainer (``optimizers=``); after each round their states are saved
    with the model, and a resumed run loads them back before it continues.
    """
    from datasets import concatenate_datasets

    from seqil.models import load_model

    collector = collector or dagger_collector(config)
    check_not_clobbering(config)
    # Under DDP rank 0 writes the rounds; the barriers keep the other ranks' reads after it.
    store = RoundStore(config.output_dir, writer=is_main())
    prepared = prepare(config)
    manifest = store.open(config.algo, config.seed, prepared.task.oracle_name, config.resume)
    barrier()
    plan = round_steps(config, prepared)
    check_resumable(manifest, plan, config)
    announce_rounds(config, prepared, plan)
    optimizers: tuple[Any, Any] | None = None  # (optimizer, scheduler) of prepared.model
    in_memory = -1  # the round whose policy prepared.model holds (-1: the initial one)
    for i in range(config.rounds):
        record = manifest.rounds[i] if i < len(manifest.rounds) else None
        if record is not None and record.trained:
            continue
        if in_memory != i - 1:  # resumed: continue from the policy round i-1 trained
            prepared.model = load_model(str(store.model_dir(i - 1)))
            in_memory = i - 1
            optimizers = None  # the optimizer of the new model is rebuilt and reloaded below
        beta = config.beta(i)
        if record is None or not record.collected:
            data = collect_round(
                prepared, prepared.train, i, beta=beta, seed=config.seed,
                collector=collector, examples=config.rollin_examples,
            )  # fmt: skip
            if config.round_epochs is not None and len(data) != planned_examples(
                prepared, config, i
            ):
                raise SeqilError(
                    f"round {i}: the collector returned {len(data)} examples where "
                    f"round_epochs planned {planned_examples(prepared, config, i)} (one per "
                    "input); its LR schedule cannot be laid out in advance"
                )
            store.save_data(i, data)
            record = RoundRecord(index=i, beta=beta, examples=len(data), collected=True)
            manifest = store.update(manifest, record)
            barrier()
        aggregate = concatenate_datasets([store.load_data(j) for j in range(i + 1)])
        check_same_aggregate(aggregate, i)
        args = copy.copy(config)
        args.seed = round_seed(config.seed, i, "train")
        if config.data_seed is not None:
            args.data_seed = round_seed(config.data_seed, i, "data")
        args.max_steps = plan[i]
        kwargs = dict(trainer_kwargs or {})
        if optimizers is not None:
            kwargs["optimizers"] = optimizers
        trainer = make_trainer(prepared, aggregate, args=args, **kwargs)
        if optimizers is None:
            optimizers = run_optimizers(trainer, config, sum(plan))
            if i > 0:  # resumed after round i-1: its optimizer and schedule continue here
                load_optimizers(optimizers, *store.load_optimizer(i - 1))
            trainer.optimizer, trainer.lr_scheduler = optimizers
        trainer.train()
        store.save_model(i, prepared.model)
        store.save_optimizer(i, *optimizers)
        manifest = store.update(manifest, replace(record, trained=True, steps=plan[i]))
        barrier()
        in_memory = i
    if in_memory != config.rounds - 1:
        prepared.model = load_model(str(store.model_dir(config.rounds - 1)))
    return prepared, sum(plan)


def run_optimizers(trainer: Any, config: DAggerConfig, total_steps: int) -> tuple[Any, Any]:
    """(optimizer, LR scheduler) for the whole run, built as the Trainer builds its own.

    The optimizer is the Trainer's (``optim``, weight-decay groups); the scheduler is
    ``lr_scheduler_type`` with its warm-up (``warmup_steps``, or a ratio of the total) over
    ``total_steps`` — all rounds — instead of one round's steps.
    """
    from transformers import get_scheduler

    optimizer = trainer.create_optimizer()
    scheduler = get_scheduler(
        config.lr_scheduler_type,
        optimizer=optimizer,
        num_warmup_steps=config.get_warmup_steps(total_steps),
        num_training_steps=total_steps,
        scheduler_specific_kwargs=config.lr_scheduler_kwargs,
    )
    return optimizer, scheduler


def load_optimizers(
    optimizers: tuple[Any, Any], optimizer_state: dict[str, Any], scheduler_state: dict[str, Any]
) -> None:
    """Restore a saved (optimizer, scheduler) pair into a freshly built one.

    Both must be built before loading: building the scheduler sets every group's learning
    rate to the schedule's step-0 value, and the scheduler's own ``load_state_dict`` (its
    step counter) leaves the groups alone; the optimizer's restores AdamW's moments and each
    group's learning rate to the one the next step must use (tested: without it the first
    resumed step runs at the step-0 rate).
    """
    optimizer, scheduler = optimizers
    scheduler.load_state_dict(scheduler_state)
    optimizer.load_state_dict(optimizer_state)


def check_resumable(manifest: Any, plan: list[int], config: DAggerConfig) -> None:
    """A resumed run must plan the same steps for the rounds it already trained (else its
    saved optimizer and schedule belong to another run)."""
    if len(plan) < len(manifest.rounds):
        raise SeqilError(
            f"the saved run has {len(manifest.rounds)} rounds; cannot resume it with "
            f"rounds={config.rounds}"
        )
    for record in manifest.rounds:
        if record.trained and record.steps != plan[record.index]:
            raise SeqilError(
                f"round {record.index} of the saved run trained {record.steps} steps; this "
                f"config plans {plan[record.index]}: resume with the run's own settings"
            )


def rounds_metrics(config: DAggerConfig) -> dict[str, float]:
    """``round_<i>_steps``: the gradient steps each round took (from the manifest), for
    ``finish_run``'s extra metrics."""
    manifest = RoundStore(config.output_dir, writer=False).read()
    return {f"round_{r.index}_steps": float(r.steps) for r in manifest.rounds}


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
    return finish_run(prepared, total_steps, rounds_metrics(config))
