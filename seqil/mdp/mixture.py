"""A mixture of K policies run through the MDP: each demonstration's likelihood under each
policy, and the test-time routing of an input to one policy (docs/design.md §4.16).

The likelihood is the teacher-forced Π_t π_j(a_t | s_t) over the full softmax — what
behaviour cloning maximises, so the EM learner's E- and M-steps optimise one objective,
and the routing rule scores outputs by that same number.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from seqil.errors import SeqilError


def sequence_log_likelihoods(
    model: torch.nn.Module, batches: Sequence[dict[str, torch.Tensor]]
) -> torch.Tensor:
    """[n] Σ_t log π(a_t | s_t) of each row of ``batches`` (``input_ids``,
    ``attention_mask``, ``labels`` with −100 after the end), in their order; eval mode, no
    gradient."""
    was_training = model.training
    model.eval()
    out = []
    device = next(model.parameters()).device
    with torch.no_grad():
        for batch in batches:
            labels = batch["labels"].to(device)
            logits = model(
                input_ids=batch["input_ids"].to(device),
                attention_mask=batch["attention_mask"].to(device),
                decoder_input_ids=model.prepare_decoder_input_ids_from_labels(
                    labels=labels.clamp(min=0)
                ),
            ).logits.float()
            log_probs = torch.log_softmax(logits, dim=-1)
            picked = log_probs.gather(-1, labels.clamp(min=0).unsqueeze(-1)).squeeze(-1)
            out.append(torch.where(labels >= 0, picked, torch.zeros_like(picked)).sum(1).cpu())
    model.train(was_training)
    return torch.cat(out) if out else torch.zeros(0)


def output_batch(
    input_ids: Sequence[Sequence[int]], outputs: Sequence[Sequence[int]], eos_id: int, pad_id: int
) -> dict[str, torch.Tensor]:
    """The teacher-forced batch of decoded ``outputs`` (EOS appended, as a reference's
    labels end) for the sources ``input_ids``."""
    from seqil.mdp.batching import pad_batch

    if len(input_ids) != len(outputs):
        raise SeqilError(f"{len(input_ids)} sources but {len(outputs)} outputs")
    source = pad_batch(list(input_ids), pad_id)
    labels = pad_batch([[*o, eos_id] for o in outputs], -100)
    return {"input_ids": source, "attention_mask": (source != pad_id).long(), "labels": labels}


def route_by_confidence(
    models: Sequence[torch.nn.Module],
    actions: Any,
    dataset: Any,
    *,
    max_length: int,
    eos_id: int,
    pad_id: int,
    batch_size: int,
    progress: bool = False,
) -> tuple[list[int], list[list[int]], torch.Tensor]:
    """Route every row of an encoded split to the policy whose own greedy output it finds
    most likely: route_i = argmax_j log π_j(ŷ_ij | x_i), ŷ_ij policy j's masked greedy output.

    Returns:
        the routes [n], the routed outputs (policy route_i's ŷ, EOS stripped) and the
        scores [n, K].
    """
    from seqil.mdp.batching import length_batches, restore_order
    from seqil.mdp.rollin import decode_dataset

    if not models:
        raise SeqilError("a mixture needs at least one policy")
    decoded, scores = [], []
    batches = length_batches(dataset, batch_size)
    for j, model in enumerate(models):
        outputs = decode_dataset(
            model, actions, dataset, max_length=max_length, eos_id=eos_id, pad_id=pad_id,
            batch_size=batch_size, desc=f"decoding (cluster {j})", progress=progress,
        )  # fmt: skip
        pieces = [
            output_batch(dataset[index]["input_ids"], [outputs[i] for i in index], eos_id, pad_id)
            for index in batches
        ]
        values = sequence_log_likelihoods(model, pieces)
        scores.append(restore_order(batches, [float(v) for v in values]))
        decoded.append(outputs)
    table = torch.tensor(scores, dtype=torch.float64).T  # [n, K]
    routes = table.argmax(dim=1).tolist() if len(table) else []
    routed = [decoded[r][i] for i, r in enumerate(routes)]
    return routes, routed, table
