"""Roll in on training inputs and label every visited state with the oracle.

Shared by DAgger (hard labels) and AggreVaTe (hard labels plus the cost table behind the
soft targets). Per batch: one KV-cached roll-in, one batched ``oracle.label`` over all its
positions; the result is one training example per trajectory with decoder inputs = the
roll-in shifted right and labels = the oracle's action at each state.

See docs/design.md §4.1.
"""

from __future__ import annotations

from typing import Any

import torch

from seqil.algorithms.setup import Prepared
from seqil.mdp.batching import (
    IGNORE_INDEX,
    length_batches,
    pad_batch,
    references_tensor,
    restore_order,
)
from seqil.mdp.rollin import OracleExpert, roll_in


def collect(
    prepared: Prepared,
    dataset: Any,
    *,
    beta: float,
    mixing: str = "state",
    sample: bool = False,
    temperature: float = 1.0,
    seed: int = 0,
    with_costs: bool = False,
    desc: str = "roll-in",
) -> Any:
    """Label roll-ins of π = β π* + (1 − β) π̂ on ``dataset`` (an encoded split).

    Returns a ``datasets.Dataset`` with ``input_ids``, ``decoder_input_ids``, ``labels``
    (the oracle's deterministic optimal action per state; IGNORE_INDEX where it names none)
    and, with ``with_costs``, the compact Q* table ``cost_ref_tokens`` / ``cost_ref`` /
    ``cost_other`` / ``cost_eos`` of every state.
    """
    from datasets import Dataset
    from tqdm.auto import tqdm

    from seqil.algorithms.distributed import gather_rows, shard, world

    # Under DDP each rank labels its own contiguous shard; the shards are gathered below.
    rank, _ = world()
    dataset = shard(dataset)
    model = prepared.model
    device = next(model.parameters()).device
    # Each rank's stream is hashed from (seed, rank): seed + c·rank could meet another
    # round's derived seed.
    rank_seed = seed if rank == 0 else _rank_seed(seed, rank)
    generator = torch.Generator(device=device).manual_seed(rank_seed)
    batch_size = prepared.config.per_device_eval_batch_size
    start_id = model.config.decoder_start_token_id
    start_id = prepared.pad_id if start_id is None else int(start_id)
    mask = prepared.action_mask()
    columns: dict[str, list[Any]] = {"input_ids": [], "decoder_input_ids": [], "labels": []}
    if with_costs:
        columns.update(cost_ref_tokens=[], cost_ref=[], cost_other=[], cost_eos=[])
    batches = length_batches(dataset, batch_size)
    for index in tqdm(batches, desc=desc, leave=False):
        rows = dataset[index]
        input_ids = pad_batch(rows["input_ids"], prepared.pad_id)
        references, ref_lengths = references_tensor(
            rows["labels"], prepared.eos_id, prepared.pad_id
        )
        # The expert's cursor lives where the roll-in runs; the host copies label below.
        expert = OracleExpert(
            prepared.oracle,
            references.to(device),
            ref_lengths.to(device),
            prepared.eos_id,
            sources=input_ids.to(device),
        )
        rollin = roll_in(
            model,
            input_ids.to(device),
            (input_ids != prepared.pad_id).long().to(device),
            max_length=prepared.task.max_target_length,
            eos_id=prepared.eos_id,
            pad_id=prepared.pad_id,
            action_mask=mask,
            expert=expert,
            beta=beta,
            mixing=mixing,
            sample=sample,
            temperature=temperature,
            generator=generator,
        )
        tokens = rollin.tokens.cpu()
        lengths = rollin.lengths.cpu()
        content = lengths - rollin.finished.cpu().long()
        labels = prepared.oracle.label(tokens, content, references, ref_lengths, sources=input_ids)
        targets = labels.targets(ignore_index=IGNORE_INDEX)
        # State t is the prefix tokens[:t]; the decoder sees it as [start] + tokens[:t].
        decoder_inputs = torch.cat(
            [torch.full((tokens.shape[0], 1), start_id, dtype=torch.long), tokens[:, :-1]], dim=1
        )
        for i in range(tokens.shape[0]):
            n = int(lengths[i])
            columns["input_ids"].append(rows["input_ids"][i])
            columns["decoder_input_ids"].append(decoder_inputs[i, :n].tolist())
            columns["labels"].append(targets[i, :n].tolist())
            if with_costs:
                # The oracle's cost tokens: the reference's for most, every tag for span.
                listed = labels.ref_tokens[i] >= 0
                columns["cost_ref_tokens"].append(labels.ref_tokens[i, listed].tolist())
                costs = labels.ref_costs[i, :n][:, listed]
                columns["cost_ref"].append(costs.reshape(-1).tolist())
                columns["cost_other"].append(labels.other_cost[i, :n].tolist())
                columns["cost_eos"].append(labels.eos_cost[i, :n].tolist())
    # Back to dataset order, so a round's rows line up with its inputs.
    ordered = {k: restore_order(batches, v) for k, v in columns.items()}
    return Dataset.from_dict(gather_rows(ordered))


def _rank_seed(seed: int, rank: int) -> int:
    """A 31-bit seed for rank ``rank`` > 0 of a roll-in seeded ``seed`` (rank 0 keeps
    ``seed``, so one process draws exactly what it always drew)."""
    import numpy as np

    entropy = [int(seed) % 2**64, int(rank)]
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint32)[0] >> 1)
