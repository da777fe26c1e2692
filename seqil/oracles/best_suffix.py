"""Approximate best-suffix oracles for BLEU, GLEU and ROUGE-2 (SEARNN, Leblond et al. 2018).

These metrics have no cheap exact cost-to-go, so Q* is approximated as in SEARNN's roll-outs
with the reference (Leblond et al., ICLR 2018; docs/design.md §3.9): after the candidate token a,
try every suffix of the reference and keep the best:

    Q̃(s, a) = min_{σ = 0..m} ℓ(ŷ_<t · a · y*_{m−σ+1..m}, y*),    Q̃(s, EOS) = ℓ(ŷ_<t, y*).

Q̃ is the loss of a completion that exists (:meth:`BestSuffixOracle.claimed_suffix`), so it
is an upper bound on the true Q*: Q* ≤ Q̃ (``exact = False``). Loss = 1 − score; scores are
computed on token ids, one reference, and both-empty scores 1.

- ``bleu``: sentence BLEU-4 with the add-one smoothing of Lin & Och (2004, "BLEU+1") on
  orders ≥ 2: p_1 = m_1 / c_1, p_n = (m_n + 1) / (c_n + 1) for n = 2..4 (m_n clipped matches,
  c_n hypothesis n-grams), BLEU = BP · exp(¼ Σ log p_n), BP = 1 if |ŷ| > |y*| else
  exp(1 − |y*|/|ŷ|), and BLEU = 0 when no unigram matches. This equals nltk's
  ``sentence_bleu(..., smoothing_function=SmoothingFunction().method2)`` whenever |ŷ| ≥ 4;
  for shorter hypotheses nltk uses max(c_n, 1) + 1 = 2 as denominator, so that even ŷ = y*
  scores < 1 (e.g. 0.59 for one token); here an order without hypothesis n-grams has p_n = 1
  and an exact match always scores 1 (the brevity penalty still punishes short outputs).
- ``gleu``: sentence GLEU (Wu et al. 2016) = min(precision, recall) over all 1..4-grams
  = Σ_n m_n / max(Σ_n c_n, Σ_n r_n), equal to nltk's ``sentence_gleu``.
- ``rouge_2``: ROUGE-2 F1 with ``rouge_score``'s conventions: P = O/max(c_2, 1),
  R = O/max(r_2, 1), F = 2PR/(P + R) (0 when O = 0); a one-token reference has no bigrams, so
  only the empty pair scores 1.

Batched labelling counts the n-grams of ŷ_<t · a · suffix_σ as three parts: those inside the
prefix (cumulative counts per state), those inside the suffix (counts per σ), and the ≤ n
n-grams that contain a. Clipped matches are Σ_g min(count(g), count_ref(g)) over reference
n-gram types g; only the boundary n-grams depend on a, so they are looked up (integer codes,
``torch.searchsorted``) and added one by one with clipping. Cost O(B · T · M² · Σ n), no loop
over examples, positions or suffix lengths.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from collections import Counter
from collections.abc import Sequence
from functools import lru_cache
from typing import ClassVar

import torch

from seqil.errors import SeqilError
from seqil.oracles.base import LabelBatch, Oracle, StateCosts, safe_divide

#: Budget (elements) of one chunk of states in the batched path; bounds peak memory.
_CHUNK_ELEMENTS = 1 << 21


def ngrams(tokens: Sequence[int], n: int) -> Counter[tuple[int, ...]]:
    """Counts of the n-grams of ``tokens``."""
    return Counter(tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1))


@lru_cache(maxsize=256)
def _reference_ngrams(reference: tuple[int, ...], n: int) -> Counter[tuple[int, ...]]:
    # The best-suffix search scores O(m²) hypotheses per state against one reference.
    return ngrams(reference, n)


def sentence_bleu(hypothesis: list[int], reference: list[int]) -> float:
    """Smoothed sentence BLEU-4 on token ids (Lin & Och 2004 add-one); see the module doc."""
    if not hypothesis:
        return 1.0 if not reference else 0.0
    logs = []
    for n in range(1, 5):
        hyp = ngrams(hypothesis, n)
        matches = sum((hyp & _reference_ngrams(tuple(reference), n)).values())
        total = sum(hyp.values())
        if n == 1:
            if matches == 0:
                return 0.0
            logs.append(0.25 * math.log(matches / total))
        else:
            logs.append(0.25 * math.log((matches + 1) / (total + 1)))
    hyp_len, ref_len = len(hypothesis), len(reference)
    penalty = 1.0 if hyp_len > ref_len else math.exp(1 - ref_len / hyp_len)
    return penalty * math.exp(math.fsum(logs))


def sentence_gleu(hypothesis: list[int], reference: list[int]) -> float:
    """Sentence GLEU (Wu et al. 2016) over 1..4-grams on token ids; see module doc."""
    if not hypothesis and not reference:
        return 1.0
    hyp: Counter[tuple[int, ...]] = Counter()
    ref: Counter[tuple[int, ...]] = Counter()
    for n in range(1, 5):
        hyp.update(ngrams(hypothesis, n))
        ref.update(_reference_ngrams(tuple(reference), n))
    total = max(sum(hyp.values()), sum(ref.values()))
    return sum((hyp & ref).values()) / total if total else 0.0


def rouge_n_f1(hypothesis: list[int], reference: list[int], n: int = 2) -> float:
    """ROUGE-n F1 on token ids with ``rouge_score``'s conventions (both empty: 1)."""
    if not hypothesis and not reference:
        return 1.0
    hyp, ref = ngrams(hypothesis, n), _reference_ngrams(tuple(reference), n)
    overlap = sum((hyp & ref).values())
    precision = overlap / max(sum(hyp.values()), 1)
    recall = overlap / max(sum(ref.values()), 1)
    if precision + recall == 0:
        return 0.0
    return 2 * precision * recall / (precision + recall)


class BestSuffixOracle(Oracle):
    """Best-suffix approximation of Q* for an n-gram metric (SEARNN); ``exact = False``."""

    exact = False
    #: n-gram orders whose clipped match counts the score needs.
    orders: ClassVar[tuple[int, ...]]

    @abstractmethod
    def score(self, hypothesis: list[int], reference: list[int]) -> float:
        """The metric (higher is better, ≤ 1) on validated token lists."""

    @abstractmethod
    def _score_stats(
        self, matches: dict[int, torch.Tensor], hyp_len: torch.Tensor, ref_len: torch.Tensor
    ) -> torch.Tensor:
        """The metric from clipped matches per order (broadcastable float64 tensors)."""

    def _loss(self, hypothesis: list[int], reference: list[int]) -> float:
        return 1.0 - self.score(hypothesis, reference)

    def _best(self, prefix: list[int], reference: list[int], token: int) -> tuple[int, float]:
        """(σ, score) of the best suffix length after ``prefix · token``; smallest σ on ties."""
        m = len(reference)
        best_sigma, best = 0, -math.inf
        for sigma in range(m + 1):
            value = self.score(prefix + [token] + reference[m - sigma :], reference)
            if value > best:
                best_sigma, best = sigma, value
        return best_sigma, best

    def claimed_suffix(
        self, prefix: Sequence[int], reference: Sequence[int], token: int
    ) -> list[int]:
        """The completion after ``token`` whose loss Q̃(s, token) is ([] for EOS)."""
        prefix_ids, ref_ids = self._prefix(prefix), self._reference(reference)
        if token == self.eos_id:
            return []
        sigma, _ = self._best(prefix_ids, ref_ids, token)
        return ref_ids[len(ref_ids) - sigma :]

    def _state_costs(self, prefix: list[int], reference: list[int]) -> StateCosts:
        # Any token outside the reference behaves the same; pick one not used anywhere.
        outsider = max([*prefix, *reference, self.eos_id]) + 1
        ref = {token: 1.0 - self._best(prefix, reference, token)[1] for token in set(reference)}
        other = 1.0 - self._best(prefix, reference, outsider)[1]
        return StateCosts(ref, other, 1.0 - self.score(prefix, reference), self.eos_id)

    def _label(self, batch: LabelBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Best-suffix Q̃ for all states; ref_costs [B, T+1, M] (see the module docstring)."""
        size, steps, width, device = batch.batch_size, batch.steps, batch.width, batch.device
        base = width + 1  # digit alphabet of n-gram codes: 0 = "matches nothing"
        if float(base) ** max(self.orders) >= 2.0**62:
            raise SeqilError(f"references of length {width} are too long for the n-gram codes")
        m = batch.ref_lengths
        sigma = torch.arange(width + 1, device=device)
        sigma_ok = sigma.unsqueeze(0) <= m.unsqueeze(1)  # [B, M+1]
        stats = {n: _NgramTables(batch, n, base) for n in self.orders}
        states = steps + 1

        ref_costs = torch.zeros(size, states, width, dtype=torch.float64, device=device)
        other = torch.zeros(size, states, dtype=torch.float64, device=device)
        eos = torch.zeros(size, states, dtype=torch.float64, device=device)
        per_state = max(size * max(width, 1) * (width + 1) * max(self.orders), 1)
        chunk = max(1, _CHUNK_ELEMENTS // per_state)
        ref_len3 = m.view(size, 1, 1).double()
        for start in range(0, states, chunk):
            stop = min(states, start + chunk)
            t = torch.arange(start, stop, device=device)
            prefix_matches, other_matches, cand_matches = {}, {}, {}
            for n, table in stats.items():
                prefix_matches[n], other_matches[n], cand_matches[n] = table.matches(start, stop)
            eos[:, start:stop] = 1.0 - self._score_stats(
                prefix_matches, t.double().unsqueeze(0), m.double().unsqueeze(1)
            )
            # Hypothesis length t + 1 + σ: [C, M+1].
            hyp_len = (t.unsqueeze(1) + 1 + sigma.unsqueeze(0)).double()
            wasted = self._score_stats(other_matches, hyp_len.unsqueeze(0), ref_len3)
            wasted = wasted.masked_fill(~sigma_ok.unsqueeze(1), -math.inf).amax(-1)
            other[:, start:stop] = 1.0 - wasted
            if width:
                value = self._score_stats(
                    cand_matches, hyp_len.view(1, -1, 1, width + 1), m.view(size, 1, 1, 1).double()
                )
                value = value.masked_fill(~sigma_ok.view(size, 1, 1, width + 1), -math.inf)
                ref_costs[:, start:stop] = 1.0 - value.amax(-1)
        return ref_costs, other, eos


class _NgramTables:
    """Per-order n-gram statistics of one batch for the best-suffix search (internal).

    n-grams are encoded as integers in base M + 1 with digit = 1 + first reference position of
    the token, or 0 for a token outside the reference; reference n-grams never contain a 0
    digit, so a code with a 0 digit (a foreign token, or a window that runs off the sequence)
    matches nothing.
    """

    def __init__(self, batch: LabelBatch, n: int, base: int) -> None:
        self.n, self.base = n, base
        size, steps, width, device = batch.batch_size, batch.steps, batch.width, batch.device
        self.size, self.width = size, width
        m = batch.ref_lengths
        ref_digit = torch.where(batch.ref_mask, batch.group + 1, 0)  # [B, M]
        self.ref_digit = ref_digit
        hits = (batch.tokens.unsqueeze(2) == batch.refs.unsqueeze(1)) & batch.ref_mask.unsqueeze(1)
        if width:
            prefix_digit = torch.where(hits.any(-1), hits.to(torch.uint8).argmax(-1) + 1, 0)
        else:
            prefix_digit = torch.zeros(size, steps, dtype=torch.long, device=device)

        k = torch.arange(width, device=device)
        starts_ok = (k + n).unsqueeze(0) <= m.unsqueeze(1)  # n-gram at k lies inside y*
        ref_code = _window_codes(
            torch.cat([ref_digit, ref_digit.new_zeros(size, n - 1)], 1), n, base
        )
        sentinel = torch.iinfo(torch.long).max
        ref_code = ref_code.masked_fill(~starts_ok, sentinel)
        same = (ref_code.unsqueeze(2) == ref_code.unsqueeze(1)) & starts_ok.unsqueeze(2)
        same &= starts_ok.unsqueeze(1)
        self.ref_count = same.sum(-1)  # [B, M] occurrences in y* of the n-gram at k
        earlier = torch.ones(width, width, dtype=torch.bool, device=device).tril(-1)
        self.representative = starts_ok & ~(same & earlier).any(-1)  # one position per type
        self.sorted_codes, self.order = torch.sort(ref_code, dim=1)

        # Prefix counts: P[b, t, k] = occurrences of the n-gram at k inside prefix[:t].
        padded = torch.cat([prefix_digit.new_zeros(size, n - 1), prefix_digit], 1)
        self.prefix_padded = padded  # token i of the prefix sits at index i + n − 1
        ends = _window_codes(padded, n, base)[:, :steps]  # n-gram ending at each position
        found = ends.unsqueeze(2) == ref_code.unsqueeze(1)
        zeros = torch.zeros(size, 1, width, dtype=torch.long, device=device)
        self.prefix_count = torch.cat([zeros, found.long().cumsum(1)], 1)  # [B, T+1, M]

        # Suffix counts: S[b, σ, k] = occurrences of the n-gram at k inside y*_{m−σ..m−1}.
        sigma = torch.arange(width + 1, device=device)
        in_suffix = k.view(1, 1, -1) >= (m.view(-1, 1, 1) - sigma.view(1, -1, 1))
        in_suffix &= starts_ok.unsqueeze(1)  # [B, M+1, M]
        self.suffix_count = torch.bmm(in_suffix.double(), same.double())  # [B, M+1, M]

        # Suffix context: code of the first j suffix tokens y*_{m−σ..m−σ+j−1}, per σ.
        self.suffix_context = []
        for j in range(n):
            code = torch.zeros(size, width + 1, dtype=torch.long, device=device)
            for i in range(j):
                index = m.unsqueeze(1) - sigma.unsqueeze(0) + i  # [B, M+1]
                ok = (index >= 0) & (index < m.unsqueeze(1))
                if width:
                    digit = ref_digit.gather(1, index.clamp(0, width - 1))
                else:
                    digit = torch.zeros_like(index)
                code = code * base + torch.where(ok, digit, 0)
            self.suffix_context.append(code)

    def prefix_context(self, start: int, stop: int, length: int) -> torch.Tensor:
        """Codes of the last ``length`` prefix tokens before states start..stop−1: [B, C]."""
        code = torch.zeros(self.size, stop - start, dtype=torch.long, device=self.ref_digit.device)
        shift = self.n - 1 - length
        for i in range(length):
            # Token t − length + i of the prefix sits at padded index t − length + i + n − 1.
            column = self.prefix_padded[:, start + shift + i : stop + shift + i]
            code = code * self.base + column
        return code

    def matches(self, start: int, stop: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Clipped matches of order n for the states start..stop−1 (C of them).

        Returns:
            (prefix only [B, C], prefix · foreign token · suffix_σ [B, C, M+1],
            prefix · y*_i · suffix_σ [B, C, M, M+1]).
        """
        size, width, n, base = self.size, self.width, self.n, self.base
        states = stop - start
        prefix = self.prefix_count[:, start:stop].double()  # [B, C, M]
        cap = self.ref_count.double()
        rep = self.representative.double()
        prefix_only = (rep.unsqueeze(1) * torch.minimum(prefix, cap.unsqueeze(1))).sum(-1)
        inner = prefix.unsqueeze(2) + self.suffix_count.unsqueeze(1)  # [B, C, M+1, M]
        split = rep.view(size, 1, 1, width) * torch.minimum(inner, cap.view(size, 1, 1, width))
        split = split.sum(-1)  # [B, C, M+1]: n-grams inside the prefix or inside the suffix
        gain = torch.zeros(size, states, width, width + 1, dtype=torch.float64, device=cap.device)
        if width == 0:
            return prefix_only, split, gain
        # Flattened lookups: (c, i, σ) → prefix_count at (c, k), suffix_count at (σ, k).
        c_index = torch.arange(states, device=cap.device).view(1, states, 1, 1)
        s_index = torch.arange(width + 1, device=cap.device).view(1, 1, 1, width + 1)
        c_index = c_index.expand(size, states, width, width + 1).reshape(size, -1)
        s_index = s_index.expand(size, states, width, width + 1).reshape(size, -1)
        prefix_flat = self.prefix_count[:, start:stop].reshape(size, -1)
        suffix_flat = self.suffix_count.reshape(size, -1)
        earlier_codes: list[torch.Tensor] = []
        for j in range(n):  # j suffix tokens follow the candidate inside the n-gram
            left = self.prefix_context(start, stop, n - 1 - j).view(size, states, 1, 1)
            middle = self.ref_digit.view(size, 1, width, 1)
            right = self.suffix_context[j].view(size, 1, 1, width + 1)
            code = (left * base + middle) * base**j + right  # [B, C, M, M+1]
            flat = code.reshape(size, -1)
            slot = torch.searchsorted(self.sorted_codes, flat).clamp(max=width - 1)
            found = self.sorted_codes.gather(1, slot) == flat
            k = self.order.gather(1, slot)
            count = prefix_flat.gather(1, c_index * width + k).double()
            count += suffix_flat.gather(1, s_index * width + k)
            for previous in earlier_codes:  # clipping across the ≤ n boundary n-grams
                count += (previous.reshape(size, -1) == flat).double()
            useful = found & (count < cap.gather(1, k))
            gain += useful.view_as(gain).double()
            earlier_codes.append(code)
        return prefix_only, split, split.unsqueeze(2) + gain


def _window_codes(digits: torch.Tensor, n: int, base: int) -> torch.Tensor:
    """Codes of the n-digit windows starting at each index (the last n − 1 are dropped)."""
    length = digits.shape[1] - n + 1
    code = torch.zeros(digits.shape[0], max(length, 0), dtype=torch.long, device=digits.device)
    for i in range(n):
        code = code * base + digits[:, i : i + length]
    return code


class BleuOracle(BestSuffixOracle):
    """Best-suffix oracle for smoothed sentence BLEU-4 (approximate)."""

    name = "bleu"
    orders = (1, 2, 3, 4)

    def score(self, hypothesis: list[int], reference: list[int]) -> float:
        return sentence_bleu(hypothesis, reference)

    def _score_stats(
        self, matches: dict[int, torch.Tensor], hyp_len: torch.Tensor, ref_len: torch.Tensor
    ) -> torch.Tensor:
        logs = torch.log(matches[1] / hyp_len.clamp(min=1))
        for n in (2, 3, 4):
            total = (hyp_len - n + 1).clamp(min=0)
            logs = logs + torch.log((matches[n] + 1) / (total + 1))
        penalty = torch.where(
            hyp_len > ref_len,
            torch.ones_like(hyp_len),
            torch.exp(1 - ref_len / hyp_len.clamp(min=1)),
        )
        value = penalty * torch.exp(0.25 * logs)
        value = torch.where(matches[1] > 0, value, torch.zeros_like(value))
        return torch.where((hyp_len == 0) & (ref_len == 0), torch.ones_like(value), value)


class GleuOracle(BestSuffixOracle):
    """Best-suffix oracle for sentence GLEU (approximate)."""

    name = "gleu"
    orders = (1, 2, 3, 4)

    def score(self, hypothesis: list[int], reference: list[int]) -> float:
        return sentence_gleu(hypothesis, reference)

    def _score_stats(
        self, matches: dict[int, torch.Tensor], hyp_len: torch.Tensor, ref_len: torch.Tensor
    ) -> torch.Tensor:
        overlap = sum(matches[n] for n in self.orders)
        hyp_total = sum((hyp_len - n + 1).clamp(min=0) for n in self.orders)
        ref_total = sum((ref_len - n + 1).clamp(min=0) for n in self.orders)
        total = torch.maximum(hyp_total, ref_total)
        value = safe_divide(overlap, total.expand_as(overlap))
        return torch.where((hyp_len == 0) & (ref_len == 0), torch.ones_like(value), value)


class Rouge2Oracle(BestSuffixOracle):
    """Best-suffix oracle for ROUGE-2 F1 (approximate)."""

    name = "rouge_2"
    orders = (2,)

    def score(self, hypothesis: list[int], reference: list[int]) -> float:
        return rouge_n_f1(hypothesis, reference, 2)

    def _score_stats(
        self, matches: dict[int, torch.Tensor], hyp_len: torch.Tensor, ref_len: torch.Tensor
    ) -> torch.Tensor:
        overlap = matches[2]
        precision = overlap / (hyp_len - 1).clamp(min=1)
        recall = overlap / (ref_len - 1).clamp(min=1)
        value = safe_divide(2 * precision * recall, precision + recall)
        return torch.where((hyp_len == 0) & (ref_len == 0), torch.ones_like(value), value)
