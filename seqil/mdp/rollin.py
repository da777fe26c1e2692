"""Batched, KV-cached roll-ins: π_i = β π* + (1 − β) π̂ (docs/design.md §4.1, §4.4).

One encoder pass, then one cached decoder step per token for the whole batch. The learner's
action is the (masked) greedy or sampled token; the expert's comes from an ``Expert``; with
``mixing="state"`` each token is the expert's with probability β, with ``mixing="roll"``
each whole sequence is. No Python loop over examples: masking, mixing and sampling are
tensor operations over the batch.

The state — prefix buffer, lengths, which rows ended with EOS or at ``max_length``, padding
of finished rows — is a reward-free ``seqil.mdp.batched.TokenMDP`` stepped with the chosen
actions: the one implementation of the dynamics. Decoding stays on the policy's device:
masks, candidates, the expert's cursor and the random draws are built there, and the step
loop reads nothing back to the host (tests/mdp/test_device.py) — whether every row has
ended is learnt from a flag copied to the host asynchronously (see ``_EndWatch``).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from seqil.errors import SeqilError
from seqil.mdp.actions import ActionMaskFn, CandidateActions
from seqil.mdp.batched import TokenMDP
from seqil.models.heads import CandidateHead, supports_candidate_head

MIXINGS = ("state", "roll")


class Expert(Protocol):
    """The expert policy π* during a roll-in."""

    def next_actions(self, prefix: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """[B] the expert's action for each row given its prefix [B, t] of ``lengths`` [B]."""
        ...


class OracleExpert:
    """π* from an oracle: the deterministic optimal token (its ``targets()``) at each state.

    Uses the oracle's incremental ``expert_cursor`` (O(M) per step for Hamming and
    Kendall-τ), fed with the tokens the roll-in appended since the previous query. The
    cursor's state lives on the roll-in's device: references given elsewhere (the
    callers keep them on the host for labelling) are moved there once, at the first query,
    so a step never copies anything between host and device.

    Args:
        oracle: a ``seqil.oracles`` oracle.
        references: [B, M] reference ids (padded); reference_lengths: [B].
        eos_id: returned where the oracle names no token.
        sources: [B, S] the rows' source ids (a task family's oracle routes by them).
    """

    def __init__(
        self,
        oracle,
        references: torch.Tensor,
        reference_lengths: torch.Tensor,
        eos_id: int,
        sources: torch.Tensor | None = None,
    ) -> None:
        self.oracle = oracle
        self.references, self.reference_lengths = references, reference_lengths
        self.sources = sources
        self.cursor = oracle.expert_cursor(references, reference_lengths, sources=sources)
        self.device = references.device
        self.eos_id = eos_id
        self._seen = 0

    def next_actions(self, prefix: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        if prefix.device != self.device:
            if self._seen:
                raise SeqilError(f"the roll-in moved from {self.device} to {prefix.device} mid-way")
            self.device = prefix.device
            self.cursor = self.oracle.expert_cursor(
                self.references.to(self.device),
                self.reference_lengths.to(self.device),
                sources=None if self.sources is None else self.sources.to(self.device),
            )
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


class _EndWatch:
    """Whether every row of a roll-in has ended, learnt without stalling the device.

    After each step the flag ``done.all()`` is copied into a host buffer. On CUDA the copy
    is asynchronous (pinned memory, an event per step) and the loop reads the flag of the
    step ``CUDA_LAG`` steps back, which the device has long finished: the host never waits
    for the step it has just queued, and the roll-in runs exactly ``CUDA_LAG`` steps past
    the end (a fixed number, so the random draws stay reproducible); the surplus
    all-padding columns are trimmed once at the end. On the CPU the copy is immediate and
    the loop stops at the step where the last row ends (``HOST_LAG`` = 0), as a plain
    ``if done.all()`` would; other devices copy synchronously.
    """

    CUDA_LAG = 2
    HOST_LAG = 0

    def __init__(self, device: torch.device, steps: int) -> None:
        self.cuda = device.type == "cuda"
        self.device = device
        self.lag = self.CUDA_LAG if self.cuda else self.HOST_LAG
        self.flags = torch.zeros(steps, dtype=torch.bool, pin_memory=self.cuda)
        self.host = self.flags.numpy()  # reads host memory: no tensor op, no device sync
        self.events: list[Any] = []

    def post(self, t: int, done: torch.Tensor) -> None:
        """Queue step t's flag."""
        self.flags[t].copy_(done.all(), non_blocking=self.cuda)
        if self.cuda:
            event = torch.cuda.Event()
            event.record(torch.cuda.current_stream(self.device))
            self.events.append(event)

    def ended(self, t: int) -> bool:
        """After step t: whether the roll-in may stop (every row ended ``lag`` steps ago)."""
        seen = t - self.lag
        if seen < 0:
            return False
        if self.cuda:
            self.events[seen].synchronize()  # finished long ago: no wait in practice
        return bool(self.host[seen])

    def steps(self, last: int) -> int:
        """The columns to keep after the loop stopped at step ``last``: up to the step
        where every row had ended, else all of them."""
        if self.cuda:
            self.events[last].synchronize()
        ended = np.flatnonzero(self.host[: last + 1])
        return int(ended[0]) + 1 if ended.size else last + 1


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
    encoder_hidden: torch.Tensor | None = None,
) -> Rollin:
    """Decode a batch with the mixture policy β π* + (1 − β) π̂, on ``input_ids``' device.

    Args:
        model: an encoder-decoder ``PreTrainedModel`` (π̂).
        input_ids, attention_mask: [B, S] the sources.
        max_length: at most this many actions per row (EOS included).
        action_mask: the task's allowed actions given (source, prefix) -> [B, V] bool. A
            ``CandidateActions`` mask with a small fixed set per source (``TaskActions`` of
            NER, bag descrambling) has the decoder score only those candidates.
        expert: π*; required when ``beta > 0``. Its actions are computed at every step
            (where no row takes them they are discarded: asking would read the device).
        beta: the expert's share, per token (``mixing="state"``) or per sequence ("roll").
        sample: sample π̂'s action from softmax(logits / temperature) instead of argmax;
            a [B] bool tensor samples the rows marked True and decodes the others greedily
            (one decode for a self-critical batch of samples and greedy baselines).
        generator: the random source for mixing and sampling (reproducible roll-ins), on
            the device of ``input_ids``.
        forced, forced_lengths: [B, P] and [B]: row b's first ``forced_lengths[b]`` actions
            are ``forced[b]`` (roll-outs that continue a given prefix, as LOLS needs).
        encoder_hidden: [B, S, d] the encoder's last hidden states over ``input_ids`` in
            eval mode, when the caller has them already (an RL step encodes once with
            gradients for its scoring pass); read detached, in place of an encoder pass.
    """
    if not 0.0 <= beta <= 1.0:
        raise SeqilError(f"beta must be in [0, 1], got {beta}")
    if mixing not in MIXINGS:
        raise SeqilError(f"mixing must be one of {MIXINGS}, got {mixing!r}")
    if beta > 0 and expert is None:
        raise SeqilError("beta > 0 needs an expert")
    if temperature <= 0:
        raise SeqilError(f"temperature must be > 0, got {temperature}")
    if max_length < 1:
        raise SeqilError(f"max_length must be >= 1, got {max_length}")
    if encoder_hidden is not None and encoder_hidden.shape[:2] != input_ids.shape:
        raise SeqilError(
            f"encoder_hidden must be [B, S, d] over input_ids {tuple(input_ids.shape)}, "
            f"got {tuple(encoder_hidden.shape)}"
        )
    from transformers.cache_utils import DynamicCache, EncoderDecoderCache

    device = input_ids.device
    batch = input_ids.shape[0]
    vocab = model.config.vocab_size
    mdp = TokenMDP(eos_id=eos_id, pad_id=pad_id, max_length=max_length, vocab_size=vocab)
    state = mdp.reset(input_ids)  # no references: dynamics only, no rewards
    from_expert = torch.zeros((batch, max_length), dtype=torch.bool, device=device)
    watch = _EndWatch(device, max_length)

    def uniform(shape: tuple[int, ...]) -> torch.Tensor:
        return torch.rand(shape, generator=generator, device=device)

    # Everything a step reads is put on the device once, here.
    sample_rows = sample.to(device) if isinstance(sample, torch.Tensor) else None
    if forced is not None and forced_lengths is not None:
        forced, forced_lengths = forced.to(device), forced_lengths.to(device)
    else:
        forced = forced_lengths = None
    expert_rows = uniform((batch,)) < beta if mixing == "roll" else None
    # The one host read before the loop: a roll-in with no expert sequence never asks.
    use_expert = beta > 0 and (expert_rows is None or bool(expert_rows.any()))
    last = 0
    if beta >= 1.0 and mixing == "state" and forced is None:
        # Pure expert roll-in: the learner's action is never used, so skip the decoder.
        assert expert is not None
        for t in range(max_length):
            live = ~state.done
            action = expert.next_actions(state.prefix, state.lengths).to(device)
            state = mdp.step(action, check=False).state
            from_expert[:, t] = live
            watch.post(t, state.done)
            last = t
            if watch.ended(t):
                break
        return _finish(state, from_expert, watch.steps(last))

    was_training = model.training
    model.eval()
    start = model.config.decoder_start_token_id
    start = pad_id if start is None else start
    if encoder_hidden is None:
        encoder_outputs = model.get_encoder()(input_ids=input_ids, attention_mask=attention_mask)
    else:
        from transformers.modeling_outputs import BaseModelOutput

        encoder_outputs = BaseModelOutput(last_hidden_state=encoder_hidden.detach())
    cache = EncoderDecoderCache(DynamicCache(), DynamicCache())
    cache_kw = _cache_kwarg(model)
    decoder_input = torch.full((batch, 1), start, dtype=torch.long, device=device)
    # Without padding the cross-attention needs no mask; given one, transformers checks
    # ``mask.all()`` at every decoder step (a host read inside the model), so ask once here.
    cross_mask = None if bool(attention_mask.all()) else attention_mask
    # A fixed candidate set for the whole roll-in (the task's, when it has one) has the
    # decoder score only those ids and spares building a [B, V] mask at every step. Any
    # other mask is applied to the full projection: choosing a candidate width per step
    # would read the mask's row sums back to the host.
    fixed = None
    if (
        isinstance(action_mask, CandidateActions)
        and supports_candidate_head(model)
        and (fixed := action_mask.candidates(input_ids)) is not None
    ):
        fixed = fixed.to(device)
        if fixed.shape[1] > vocab // 4:
            fixed = None
    head = model.lm_head if fixed is not None else None
    if head is not None:
        model.lm_head = CandidateHead(head, fixed)
    try:
        for t in range(max_length):
            prefix = state.prefix
            allowed = None
            if fixed is not None:
                assert isinstance(action_mask, CandidateActions)
                allowed = action_mask.candidate_mask(input_ids, prefix, fixed).to(device)
            elif action_mask is not None:
                allowed = action_mask(input_ids, prefix).to(device)[:, :vocab]
            outputs = model(
                encoder_outputs=encoder_outputs,
                attention_mask=cross_mask,
                decoder_input_ids=decoder_input,
                use_cache=True,
                **{cache_kw: cache},
            )
            logits = outputs.logits[:, -1, :].float()
            if allowed is not None:
                logits = logits.masked_fill(~allowed[:, : logits.shape[-1]], float("-inf"))
            if sample_rows is not None:
                drawn = sample_categorical(torch.softmax(logits / temperature, dim=-1), generator)
                learner = torch.where(sample_rows, drawn, logits.argmax(dim=-1))
            elif sample:
                learner = sample_categorical(torch.softmax(logits / temperature, dim=-1), generator)
            else:
                learner = logits.argmax(dim=-1)
            if fixed is not None:
                learner = fixed.gather(1, learner[:, None]).squeeze(1)
            action, take_expert = learner, None
            if use_expert:
                assert expert is not None
                take_expert = expert_rows if expert_rows is not None else uniform((batch,)) < beta
                expert_action = expert.next_actions(prefix, state.lengths).to(device)
                action = torch.where(take_expert, expert_action, learner)
            if forced is not None and t < forced.shape[1]:
                assert forced_lengths is not None
                is_forced = t < forced_lengths
                action = torch.where(is_forced, forced[:, t], action)
                if take_expert is not None:
                    take_expert = take_expert & ~is_forced
            live = ~state.done
            state = mdp.step(action, check=False).state
            if take_expert is not None:
                from_expert[:, t] = take_expert & live
            watch.post(t, state.done)
            last = t
            if watch.ended(t):
                break
            decoder_input = state.prefix[:, t : t + 1]  # finished rows feed padding
    finally:
        if head is not None:
            model.lm_head = head
        if was_training:
            model.train()
    return _finish(state, from_expert, watch.steps(last))


def _finish(state: Any, from_expert: torch.Tensor, steps: int) -> Rollin:
    """The roll-in's result from the MDP's final state, trimmed to ``steps`` columns."""
    return Rollin(
        tokens=state.prefix[:, :steps],
        lengths=state.lengths,
        from_expert=from_expert[:, :steps],
        finished=state.terminated,
    )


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
