"""What the evaluation needs of a policy, for a Hugging Face model and for hand-made ones.

A policy scores every position of given decoder inputs in one pass (``logits``, the
teacher-forced forward) and decodes free-running (``greedy``; a model also ``beam``).
:class:`ModelPolicy` wraps any encoder-decoder ``PreTrainedModel`` (KV-cached greedy roll-in,
``generate`` for beams, both constrained by the task's action mask); :class:`StepwisePolicy`
is the base for policies written by hand (tests, baselines), which decode by re-scoring the
whole prefix at each step.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch

from seqil.errors import SeqilError


class Policy(Protocol):
    """A policy under evaluation."""

    start_id: int

    def logits(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, decoder_input_ids: torch.Tensor
    ) -> torch.Tensor:
        """[B, T, V] scores of the next action after each prefix decoder_input_ids[:, :t+1]."""
        ...

    def greedy(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int,
    ) -> list[list[int]]:  # fmt: skip
        """Masked greedy outputs, EOS stripped (at most ``max_length`` actions, EOS included)."""
        ...


class ModelPolicy:
    """An encoder-decoder model as a policy.

    Args:
        model: a ``PreTrainedModel`` with ``get_encoder`` (T5, BART, …).
        pad_id: used as decoder start when the config names none.
    """

    def __init__(self, model: torch.nn.Module, pad_id: int) -> None:
        self.model = model
        start = getattr(model.config, "decoder_start_token_id", None)
        self.start_id = int(pad_id if start is None else start)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.no_grad()
    def logits(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, decoder_input_ids: torch.Tensor
    ) -> torch.Tensor:
        device = self.device
        out = self.model(
            input_ids=input_ids.to(device),
            attention_mask=attention_mask.to(device),
            decoder_input_ids=decoder_input_ids.to(device),
        )
        return out.logits.float().cpu()

    def greedy(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int,
    ) -> list[list[int]]:  # fmt: skip
        from seqil.mdp.rollin import roll_in

        device = self.device
        rollin = roll_in(
            self.model, input_ids.to(device), attention_mask.to(device), max_length=max_length,
            eos_id=eos_id, pad_id=pad_id, action_mask=actions,
        )  # fmt: skip
        content = rollin.content_lengths().tolist()
        return [row[:n] for row, n in zip(rollin.tokens.cpu().tolist(), content, strict=True)]

    @torch.no_grad()
    def beam(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int, num_beams: int,
    ) -> list[list[int]]:  # fmt: skip
        """Beam search (``generate``) with the task's mask applied to every beam's scores."""
        from transformers import LogitsProcessor, LogitsProcessorList

        source = input_ids.repeat_interleave(num_beams, dim=0)

        class TaskMask(LogitsProcessor):
            def __call__(self, decoder_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
                # decoder_ids start with the decoder-start token, which the mask ignores (pad).
                allowed = actions(source.to(decoder_ids.device), decoder_ids[:, 1:])
                return scores.masked_fill(~allowed[:, : scores.shape[-1]], float("-inf"))

        was_training = self.model.training
        self.model.eval()
        device = self.device
        sequences = self.model.generate(
            input_ids=input_ids.to(device),
            attention_mask=attention_mask.to(device),
            num_beams=num_beams,
            do_sample=False,
            max_new_tokens=max_length,
            early_stopping=True,
            logits_processor=LogitsProcessorList([TaskMask()]),
            eos_token_id=eos_id,
            pad_token_id=pad_id,
        )
        if was_training:
            self.model.train()
        outputs = []
        for row in sequences[:, 1:].cpu().tolist():
            out = []
            for token in row:
                if token == eos_id:
                    break
                out.append(token)
            outputs.append(out)
        return outputs


class StepwisePolicy:
    """Base for hand-written policies: implement ``logits``; greedy decoding re-scores the
    whole prefix at every step (no cache — meant for small tests and baselines)."""

    start_id: int = 0

    def logits(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, decoder_input_ids: torch.Tensor
    ) -> torch.Tensor:
        raise NotImplementedError

    def next_scores(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, tokens: torch.Tensor
    ) -> torch.Tensor:
        """[B, V] scores of the next action after the prefix ``tokens`` [B, t]: by default the
        last position of ``logits`` on the whole prefix (override when cheaper)."""
        start = torch.full((tokens.shape[0], 1), self.start_id, dtype=torch.long)
        decoder = torch.cat([start, tokens], dim=1)
        return self.logits(input_ids, attention_mask, decoder)[:, -1]

    def greedy(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int,
    ) -> list[list[int]]:  # fmt: skip
        batch = input_ids.shape[0]
        tokens = torch.full((batch, 0), pad_id, dtype=torch.long)
        done = torch.zeros(batch, dtype=torch.bool)
        for _ in range(max_length):
            scores = self.next_scores(input_ids, attention_mask, tokens)
            allowed = actions(input_ids, tokens)[:, : scores.shape[-1]]
            action = scores.masked_fill(~allowed, float("-inf")).argmax(-1)
            action = torch.where(done, torch.full_like(action, pad_id), action)
            tokens = torch.cat([tokens, action[:, None]], dim=1)
            done = done | (action == eos_id)
            if done.all():
                break
        outputs = []
        for row in tokens.tolist():
            out = []
            for token in row:
                if token == eos_id or token == pad_id:
                    break
                out.append(token)
            outputs.append(out)
        return outputs

    def beam(self, *args: Any, **kwargs: Any) -> list[list[int]]:
        raise SeqilError(f"{type(self).__name__} decodes greedily only (no beam search)")


class MixturePolicy:
    """K policies and a fixed route per source (an ``em_mixture`` run routed at test time):
    every pass sends each row to its source's policy and gathers the rows back in order.

    Args:
        models: the K encoder-decoder models (one tokenizer).
        routes: {source token ids without padding: policy index}.
        pad_id: the padding id (and decoder start when the configs name none).
    """

    def __init__(
        self, models: list[torch.nn.Module], routes: dict[tuple[int, ...], int], pad_id: int
    ) -> None:
        self.policies = [ModelPolicy(m, pad_id) for m in models]
        starts = {p.start_id for p in self.policies}
        if len(starts) != 1:
            raise SeqilError(f"the mixture's policies start decoding differently: {starts}")
        self.start_id = starts.pop()
        self.routes, self.pad_id = routes, int(pad_id)

    def route(self, input_ids: torch.Tensor) -> list[int]:
        out = []
        for row in input_ids.tolist():
            key = tuple(t for t in row if t != self.pad_id)
            if key not in self.routes:
                raise SeqilError("a source the mixture was not routed for (route the split first)")
            out.append(self.routes[key])
        return out

    def _parts(self, input_ids: torch.Tensor) -> list[tuple[int, list[int]]]:
        routes = self.route(input_ids)
        return [(j, [i for i, r in enumerate(routes) if r == j]) for j in sorted(set(routes))]

    @torch.no_grad()
    def logits(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, decoder_input_ids: torch.Tensor
    ) -> torch.Tensor:
        out: torch.Tensor | None = None
        for j, rows in self._parts(input_ids):
            index = torch.tensor(rows)
            part = self.policies[j].logits(input_ids[index], attention_mask[index],
                                           decoder_input_ids[index])  # fmt: skip
            if out is None:
                out = torch.empty((input_ids.shape[0], *part.shape[1:]), dtype=part.dtype)
            out[index] = part
        assert out is not None
        return out

    def _decode(self, how: str, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                **kwargs: Any) -> list[list[int]]:  # fmt: skip
        actions = kwargs.pop("actions")
        out: list[list[int]] = [[] for _ in range(input_ids.shape[0])]
        for j, rows in self._parts(input_ids):
            index = torch.tensor(rows)
            decoded = getattr(self.policies[j], how)(
                input_ids[index], attention_mask[index], actions=actions, **kwargs
            )
            for i, row in zip(rows, decoded, strict=True):
                out[i] = row
        return out

    def greedy(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int,
    ) -> list[list[int]]:  # fmt: skip
        return self._decode("greedy", input_ids, attention_mask, actions=actions,
                            max_length=max_length, eos_id=eos_id, pad_id=pad_id)  # fmt: skip

    def beam(
        self, input_ids: torch.Tensor, attention_mask: torch.Tensor, *, actions: Any,
        max_length: int, eos_id: int, pad_id: int, num_beams: int,
    ) -> list[list[int]]:  # fmt: skip
        return self._decode("beam", input_ids, attention_mask, actions=actions,
                            max_length=max_length, eos_id=eos_id, pad_id=pad_id,
                            num_beams=num_beams)  # fmt: skip
