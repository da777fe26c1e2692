"""Every report figure on policies whose behaviour is known exactly (NER, Hamming oracle:
the optimal action at state t is the reference tag y*_t whatever the prefix, then EOS)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqil.evaluation.evaluate import evaluate_exposure
from seqil.evaluation.policies import StepwisePolicy
from seqil.evaluation.report import build_report
from seqil.tasks import get_task


@pytest.fixture(scope="module")
def ner():
    task = get_task("ner")
    tok = task.build_tokenizer(task.load(split="train"))
    raw = task.load(split="validation")
    encoded = task.encode(raw, tok)
    # Keep examples with distinct sources, so a policy can look its reference up.
    seen, keep = set(), []
    for i, ids in enumerate(encoded["input_ids"]):
        if tuple(ids) not in seen:
            seen.add(tuple(ids))
            keep.append(i)
    raw, encoded = raw.select(keep), encoded.select(keep)
    refs = {tuple(r["input_ids"]): r["labels"][:-1] for r in encoded}
    return task, tok, raw, encoded, refs


class TablePolicy(StepwisePolicy):
    """Scores 10 on one chosen action per state, 0 elsewhere."""

    def __init__(self, task, tok, refs) -> None:
        self.tok, self.refs = tok, refs
        self.start_id = tok.pad_token_id
        self.tags = task.tag_ids(tok)

    def choose(self, reference: list[int], prefix: list[int]) -> int:
        raise NotImplementedError

    def logits(self, input_ids, attention_mask, decoder_input_ids):
        pad = self.tok.pad_token_id
        batch, steps = decoder_input_ids.shape
        out = torch.zeros(batch, steps, len(self.tok))
        for b in range(batch):
            reference = self.refs[tuple(i for i in input_ids[b].tolist() if i != pad)]
            for t in range(steps):
                prefix = decoder_input_ids[b, 1 : t + 1].tolist()
                out[b, t, self.choose(reference, prefix)] = 10.0
        return out

    def correct(self, reference: list[int], t: int) -> int:
        return reference[t] if t < len(reference) else self.tok.eos_token_id

    def wrong(self, reference: list[int], t: int) -> int:
        if t >= len(reference):
            return self.tok.eos_token_id  # only EOS is allowed there
        return self.tags[(self.tags.index(reference[t]) + 1) % len(self.tags)]


class Oracle(TablePolicy):
    def choose(self, reference, prefix):
        return self.correct(reference, len(prefix))


class ErrsAfterFirstMistake(TablePolicy):
    """Right on every reference prefix except at state k (its first mistake, k = m // 2);
    on any prefix off the reference it errs at every step."""

    def choose(self, reference, prefix):
        t, k = len(prefix), len(reference) // 2
        on_reference = prefix == reference[:t]
        if on_reference and t != k:
            return self.correct(reference, t)
        return self.wrong(reference, t)


class Uniform(StepwisePolicy):
    """Uniformly random among the allowed actions (i.i.d. scores, masked argmax)."""

    def __init__(self, tok, seed: int) -> None:
        self.vocab = len(tok)
        self.start_id = tok.pad_token_id
        self.generator = torch.Generator().manual_seed(seed)

    def logits(self, input_ids, attention_mask, decoder_input_ids):
        shape = (*decoder_input_ids.shape, self.vocab)
        return torch.rand(shape, generator=self.generator)


def run(ner, policy):
    task, tok, raw, encoded, _ = ner
    result = evaluate_exposure(policy, task, tok, encoded, raw, batch_size=32, progress=False)
    return result, build_report(result, min_count=1)


def test_the_oracle_has_no_error_anywhere(ner) -> None:
    task, tok, raw, encoded, refs = ner
    result, report = run(ner, Oracle(task, tok, refs))
    assert report["errors"]["tf_error"] == 0 and report["errors"]["fr_error"] == 0
    assert report["errors"]["error_gap"] == 0
    assert all(v == 0 for v in report["curves"]["tf"] + report["curves"]["fr"])
    for row in report["accumulation"]["lengths"]:
        assert row["acc_err"] == 0 and row["ex_acc_err"] == 0
    assert report["recovery"] == {"rate": None, "states": 0}
    assert report["regret"]["mean"] == 0 and report["regret"]["examples_with_error"] == 0
    assert result.metrics["greedy"]["span_f1"] == 1.0
    assert result.metrics["greedy"]["oracle_loss"] == 0
    assert report["degeneration"]["length_ratio"] == 1.0
    assert report["cumulative_fit"]["a"] == pytest.approx(0) and report["cumulative_fit"][
        "b"
    ] == pytest.approx(0)


def test_a_policy_that_errs_after_its_first_mistake(ner) -> None:
    task, tok, raw, encoded, refs = ner
    result, report = run(ner, ErrsAfterFirstMistake(task, tok, refs))
    lengths = [len(r["labels"]) - 1 for r in encoded]  # m words; states 0..m
    ks = [m // 2 for m in lengths]
    horizon = max(lengths) + 1
    # By hand: on reference prefixes one error, at state k; free-running every word state
    # from k on is wrong, and the EOS state m is not (EOS is the only allowed action).
    tf = np.zeros((len(lengths), horizon))
    fr = np.zeros((len(lengths), horizon))
    valid = np.zeros((len(lengths), horizon), bool)
    for i, (m, k) in enumerate(zip(lengths, ks, strict=True)):
        valid[i, : m + 1] = True
        tf[i, k] = 1.0
        fr[i, k:m] = 1.0
    counts = valid.sum(0)
    e_tf, e_fr = tf.sum(0) / counts, fr.sum(0) / counts
    assert report["errors"]["tf_error"] == pytest.approx(len(lengths) / valid.sum())
    assert report["errors"]["fr_error"] == pytest.approx(fr.sum() / valid.sum())
    assert report["curves"]["tf"] == pytest.approx(e_tf.tolist())
    assert report["curves"]["fr"] == pytest.approx(e_fr.tolist())
    assert report["curves"]["tf_counts"] == counts.tolist()
    for row in report["accumulation"]["lengths"]:
        n = row["length"]
        epsilon, regret = e_tf[:n].mean(), e_fr[:n].sum()
        assert row["epsilon"] == pytest.approx(epsilon)
        assert row["accumulated"] == pytest.approx(regret)
        if epsilon > 0:
            assert row["ex_acc_err"] == pytest.approx((regret - n * epsilon) / (n * epsilon) * 100)
    # Recovery: after the first error only the EOS state is optimal.
    after = sum(m - k for m, k in zip(lengths, ks, strict=True))
    assert report["recovery"]["states"] == after
    assert report["recovery"]["rate"] == pytest.approx(len(lengths) / after)
    # Regret: Hamming loss m − k, best reachable after the first wrong tag 1.
    assert result.first_error.tolist() == ks
    pairs = list(zip(lengths, ks, strict=True))
    assert result.regrets.tolist() == pytest.approx([m - k - 1 for m, k in pairs])
    assert result.metrics["greedy"]["oracle_loss"] == pytest.approx(
        np.mean([m - k for m, k in zip(lengths, ks, strict=True)])
    )
    fit = report["cumulative_fit"]
    usable = report["curves"]["usable_length"]
    cumulative = np.cumsum(e_fr[:usable])
    ls = np.arange(1, usable + 1)
    a, b = np.linalg.lstsq(np.stack([ls, ls**2], 1), cumulative, rcond=None)[0]
    assert fit["a"] == pytest.approx(a) and fit["b"] == pytest.approx(b)


def test_a_uniformly_random_policy(ner) -> None:
    task, tok, raw, encoded, refs = ner
    tags = len(task.label_names)
    result, report = run(ner, Uniform(tok, seed=0))
    lengths = np.array([len(r["labels"]) - 1 for r in encoded])
    # Each word state is wrong with probability (tags − 1) / tags, the EOS state never.
    expected = (lengths.sum() * (tags - 1) / tags) / (lengths + 1).sum()
    sd = np.sqrt(expected * (1 - expected) / (lengths + 1).sum())
    for key in ("tf_error", "fr_error"):
        assert abs(report["errors"][key] - expected) < 4 * sd, key
    assert abs(report["errors"]["error_gap"]) < 6 * sd
    # Recovery: given where the first errors fell, the W later word states are optimal with
    # probability 1 / tags and the E later EOS states always.
    first = result.first_error
    erred = first >= 0
    words_after = int((lengths[erred] - first[erred] - 1).clip(min=0).sum())
    eos_after = int(erred.sum())
    assert report["recovery"]["states"] == words_after + eos_after
    mean = (words_after / tags + eos_after) / (words_after + eos_after)
    sd_rate = np.sqrt(words_after * (1 / tags) * (1 - 1 / tags)) / (words_after + eos_after)
    assert abs(report["recovery"]["rate"] - mean) < 4 * sd_rate
    # No exposure bias: errors do not accumulate beyond their per-step rate.
    for row in report["accumulation"]["lengths"]:
        if row["length"] >= 2 and report["curves"]["tf_counts"][row["length"] - 1] >= 50:
            assert abs(row["ex_acc_err"]) < 10, row
