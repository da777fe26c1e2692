"""Batched, KV-cached roll-ins: π_i = β π* + (1 − β) π̂.

One encoder pass, then one cached decoder step per token for the whole batch. The learner's
action is the (masked) greedy or sampled token; the expert's comes from an ``Expert``; with
``mixing="state"`` each token is the expert's with probability β, with ``mixing="roll"``
each whole sequence is. No Python loop over examples: masking, mixing and sampling are
tensor operations over the batch.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from seqil.errors import SeqilError
from seqil.mdp.actions import ActionMaskFn, CandidateActions

MIXINGS = ("state", "roll")


class Expert(Protocol):
    """The expert policy π* during a roll-in."""

    def next_actions(self, prefix: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """[B] the expert's action for each row given its prefix [B, t] of ``lengths`` [B]."""
        ...


class OracleExpert:
    """π* from an oracle: the deterministic optimal token (its ``targets()``) at each state.

    Uses the oracle's incremental ``expert_cursor`` (O(M) per step for Hamming and
    Kendall-τ), fed with the tokens the roll-in appended since the previous query.

    Args:
        oracle: a ``seqil.oracles`` oracle.
        references: [B, M] reference ids (padded); reference_lengths: [B].
        eos_id: returned where the oracle names no token.
    """

    def __init__(
        self, oracle, references: torch.Tensor, reference_lengths: torch.Tensor, eos_id: int
    ) -> None:
        self.cursor = oracle.expert_cursor(references, reference_lengths)
        self.eos_id = eos_id
        self._seen = 0

    def next_actions(self, prefix: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        while self._seen < prefix.shape[1]:
            # A row is still live at step t when its length grew past t.
            self.cursor.advance(prefix[:, self._seen], lengths > self._seen)
            self._seen += 1
        return self.cursor.actions()


@dataclass(frozen=True)
class Rollin:
    """The result of a batched roll-in.

    Attributes:
        tokens: [B, T] the actions, EOS included, padded with ``pad_id`` after it.
        lengths: [B] actions per row, EOS included.
        from_expert: [B, T] which actions the expert chose.
        finished: [B] whether the row ended with EOS (else it hit ``max_length``).
    """

    tokens: torch.Tensor
    lengths: torch.Tensor
    from_expert: torch.Tensor
    finished: torch.Tensor

    def __post_init__(self) -> None:
        if self.tokens.shape != self.from_expert.shape:
            raise SeqilError("tokens and from_expert must have the same shape [B, T]")
        if self.lengths.shape != (self.tokens.shape[0],):
            raise SeqilError("lengths must be [B]")

    def content_lengths(self) -> torch.Tensor:
        """[B] output lengths without the final EOS."""
        return self.lengths - self.finished.long()

    def outputs(self) -> list[list[int]]:
        """Each row's output token ids without the final EOS (one copy to the host)."""
        content = self.content_lengths().tolist()
        return [row[:n] for row, n in zip(self.tokens.tolist(), content, strict=True)]


class _CandidateHead(torch.nn.Module):
    """An output layer that scores only each row's candidate actions.

    With a constrained action set (NER's tags, descrambling's bag) the full projection onto
    the vocabulary dominates a tiny model's decoder step; scoring the K allowed tokens
    instead gives the same argmax / sampling distribution over them at K/V of the cost.
    """

    def __init__(self, head: torch.nn.Linear, candidates: torch.Tensor) -> None:
        super().__init__()
        self.head = head
        self.candidates = candidates  # [B, K]

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:  # [B, 1, d] -> [B, 1, K]
        weight = self.head.weight[self.candidates]  # [B, K, d]
        logits = torch.einsum("bsd,bkd->bsk", hidden, weight)
        if self.head.bias is not None:
            logits = logits + self.head.bias[self.candidates][:, None, :]
        return logits


def _supports_candidate_head(model: torch.nn.Module) -> bool:
    # The head must be the model's last operation: BART adds final_logits_bias after it.
    head = getattr(model, "lm_head", None)
    return isinstance(head, torch.nn.Linear) and not hasattr(model, "final_logits_bias")


def _cache_kwarg(model: torch.nn.Module) -> str:
    # transformers 5 renamed ``past_key_values`` to ``cache``; accept either.
    params = inspect.signature(model.forward).parameters
    return "cache" if "cache" in params else "past_key_values"


def sample_categorical(probs: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """[B] one draw per row of ``probs`` [B, V] by inverting the CDF.

    Same distribution as ``torch.multinomial(probs, 1)``, several times cheaper on CPU
    (a cumsum and a binary search instead of multinomial's per-row setup, which dominated
    sampled roll-ins). u ∈ (0, Σp], so the first index whose CDF reaches u always has p > 0.
    """
    cdf = probs.cumsum(dim=-1)
    total = cdf[:, -1:]
    u = (1.0 - torch.rand(total.shape, generator=generator, device=probs.device)) * total
    index = torch.searchsorted(cdf, u).squeeze(1)
    return index.clamp(max=probs.shape[-1] - 1)


@torch.no_grad()
def roll_in(
    model: torch.nn.Module,
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    *,
    max_length: int,
    eos_id: int,
    pad_id: int,
    action_mask: ActionMaskFn | None = None,
    expert: Expert | None = None,
    beta: float = 0.0,
    mixing: str = "state",
    sample: bool | torch.Tensor = False,
    temperature: float = 1.0,
    generator: torch.Generator | None = None,
    forced: torch.Tensor | None = None,
    forced_lengths: torch.Tensor | None = None,
) -> Rollin:
    """Decode a batch with the mixture policy β π* + (1 − β) π̂.

    Args:
        model: an encoder-decoder ``PreTrainedModel`` (π̂).
        input_ids, attention_mask: [B, S] the sources.
        max_length: at most this many actions per row (EOS included).
        action_mask: the task's allowed actions given (source, prefix) -> [B, V] bool.
        expert: π*; required when ``beta > 0``.
        beta: the expert's share, per token (``mixing="state"``) or per sequence ("roll").
        sample: sample π̂'s action from softmax(logits / temperature) instead of argmax;
            a [B] bool tensor samples the rows marked True and decodes the others greedily
            (one decode for a self-critical batch of samples and greedy baselines).
        generator: the random source for mixing and sampling (reproducible roll-ins).
        forced, forced_lengths: [B, P] and [B]: row b's first ``forced_lengths[b]`` actions
            are ``forced[b]`` (roll-outs that continue a given prefix, as LOLS needs).
    """
    if not 0.0 <= beta <= 1.0:
        raise SeqilError(f"beta must be in [0, 1], got {beta}")
    if mixing not in MIXINGS:
        raise SeqilError(f"mixing must be one of {MIXINGS}, got {mixing!r}")
    if beta > 0 and expert is None:
        raise SeqilError("beta > 0 needs an expert")
    if temperature <= 0:
        raise SeqilError(f"temperature must be > 0, got {temperature}")
    from transformers.cache_utils import DynamicCache, EncoderDecoderCache

    was_training = model.training
    model.eval()
    device = input_ids.device
    batch = input_ids.shape[0]
    start = model.config.decoder_start_token_id
    start = pad_id if start is None else start
    encoder_outputs = model.get_encoder()(input_ids=input_ids, attention_mask=attention_mask)
    cache = EncoderDecoderCache(DynamicCache(), DynamicCache())
    cache_kw = _cache_kwarg(model)

    def uniform(shape: tuple[int, ...]) -> torch.Tensor:
        return torch.rand(shape, generator=generator, device=device)

    expert_rows = uniform((batch,)) < beta if mixing == "roll" else None
    tokens = torch.full((batch, max_length), pad_id, dtype=torch.long, device=device)
    from_expert = torch.zeros((batch, max_length), dtype=torch.bool, device=device)
    lengths = torch.zeros(batch, dtype=torch.long, device=device)
    done = torch.zeros(batch, dtype=torch.bool, device=device)
    decoder_input = torch.full((batch, 1), start, dtype=torch.long, device=device)
    vocab = model.config.vocab_size
    candidate_head = action_mask is not None and _supports_candidate_head(model)
    # A fixed candidate set for the whole roll-in (the task's, when it has one) spares
    # building a [B, V] mask and selecting its allowed ids at every step.
    fixed = None
    if candidate_head and isinstance(action_mask, CandidateActions):
        fixed = action_mask.candidates(input_ids)
        if fixed is not None:
            fixed = fixed.to(device)
            if fixed.shape[1] > vocab // 4:
                fixed = None
    for t in range(max_length):
        prefix = tokens[:, :t]
        if beta >= 1.0 and mixing == "state" and forced is None:
            # Pure expert roll-in: the learner's action is never used, so skip the decoder.
            assert expert is not None
            action = expert.next_actions(prefix, lengths).to(device)
            action = torch.where(done, torch.full_like(action, pad_id), action)
            tokens[:, t] = action
            from_expert[:, t] = ~done
            lengths += (~done).long()
            done = done | (action == eos_id)
            if done.all():
                tokens, from_expert = tokens[:, : t + 1], from_expert[:, : t + 1]
                break
            continue
        allowed = None
        candidates = None
        if fixed is not None:
            assert isinstance(action_mask, CandidateActions)
            candidates = fixed
            allowed_candidates = action_mask.candidate_mask(input_ids, prefix, fixed).to(device)
        elif action_mask is not None:
            allowed = action_mask(input_ids, prefix).to(device)[:, :vocab]
            width = int(allowed.sum(1).max())
            if candidate_head and 0 < width <= vocab // 4:
                # Allowed ids first (topk of a 0/1 mask), padded with disallowed ones.
                candidates = allowed.to(torch.int8).topk(width, dim=1, sorted=True).indices
        head = model.lm_head if candidates is not None else None
        if candidates is not None:
            model.lm_head = _CandidateHead(head, candidates)
        try:
            outputs = model(
                encoder_outputs=encoder_outputs,
                attention_mask=attention_mask,
                decoder_input_ids=decoder_input,
                use_cache=True,
                **{cache_kw: cache},
            )
        finally:
            if head is not None:
                model.lm_head = head
        logits = outputs.logits[:, -1, :].float()
        if candidates is not None:
            if fixed is None:
                assert allowed is not None
                allowed_candidates = allowed.gather(1, candidates)
            logits = logits.masked_fill(~allowed_candidates, float("-inf"))
        elif allowed is not None:
            logits = logits.masked_fill(~allowed[:, : logits.shape[-1]], float("-inf"))
        if isinstance(sample, torch.Tensor):
            drawn = sample_categorical(torch.softmax(logits / temperature, dim=-1), generator)
            learner = torch.where(sample.to(device), drawn, logits.argmax(dim=-1))
        elif sample:
            learner = sample_categorical(torch.softmax(logits / temperature, dim=-1), generator)
        else:
            learner = logits.argmax(dim=-1)
        if candidates is not None:
            learner = candidates.gather(1, learner[:, None]).squeeze(1)
        if beta > 0:
            assert expert is not None
            take_expert = expert_rows if expert_rows is not None else uniform((batch,)) < beta
            if take_expert.any():
                expert_action = expert.next_actions(prefix, lengths).to(device)
                action = torch.where(take_expert, expert_action, learner)
            else:
                action = learner
                take_expert = torch.zeros_like(done)
        else:
            action = learner
            take_expert = torch.zeros_like(done)
        if forced is not None and forced_lengths is not None and t < forced.shape[1]:
            is_forced = t < forced_lengths.to(device)
            action = torch.where(is_forced, forced[:, t].to(device), action)
            take_expert = take_expert & ~is_forced
        action = torch.where(done, torch.full_like(action, pad_id), action)
        tokens[:, t] = action
        from_expert[:, t] = take_expert & ~done
        lengths += (~done).long()
        done = done | (action == eos_id)
        if done.all():
            tokens = tokens[:, : t + 1]
            from_expert = from_expert[:, : t + 1]
            break
        decoder_input = action[:, None]
    finished = done.clone()
    if was_training:
        model.train()
    return Rollin(tokens=tokens, lengths=lengths, from_expert=from_expert, finished=finished)


def decode_dataset(
    model: torch.nn.Module,
    actions: ActionMaskFn | None,
    dataset: Any,
    *,
    max_length: int,
    eos_id: int,
    pad_id: int,
    batch_size: int,
    desc: str = "decoding",
    progress: bool = True,
    **rollin_options: Any,
) -> list[list[int]]:
    """Free-running (greedy, masked) outputs for every row of an encoded split, EOS
    stripped, in dataset order; decoded in batches of similar target length on the model's
    device (``rollin_options`` go to :func:`roll_in`)."""
    from tqdm.auto import tqdm

    from seqil.mdp.batching import length_batches, pad_batch, restore_order

    device = next(model.parameters()).device
    outputs: list[list[int]] = []
    batches = length_batches(dataset, batch_size)
    for index in tqdm(batches, desc=desc, leave=False, disable=not progress):
        input_ids = pad_batch(dataset[index]["input_ids"], pad_id).to(device)
        rollin = roll_in(
            model, input_ids, (input_ids != pad_id).long(), max_length=max_length,
            eos_id=eos_id, pad_id=pad_id, action_mask=actions, **rollin_options,
        )  # fmt: skip
        outputs.extend(rollin.outputs())
    return restore_order(batches, outputs)
