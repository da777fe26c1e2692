"""ROUGE, BLEU, chrF and GLEU must equal their reference libraries on realistic text."""

from __future__ import annotations

import math

import pytest
from nltk.translate.gleu_score import corpus_gleu, sentence_gleu
from rouge_score import rouge_scorer
from sacrebleu import corpus_bleu, corpus_chrf, sentence_bleu, sentence_chrf

from seqil.errors import SeqilError
from seqil.metrics import get_metric

ROUGE = ["rouge1", "rouge2", "rougeL", "rougeLsum"]


def _streams_repeating_first(references: list[list[str]]) -> list[list[str]]:
    """sacrebleu streams padded with each example's first reference.

    An independent route to the same numbers as padding with ``None``: a duplicated
    reference changes neither BLEU's clipped counts / closest length nor chrF's best
    reference. (The code under test pads with ``None``.)
    """
    width = max(len(refs) for refs in references)
    return [[refs[k] if k < len(refs) else refs[0] for refs in references] for k in range(width)]


# -- ROUGE ---------------------------------------------------------------------------------


@pytest.mark.parametrize("rouge_type", ROUGE)
def test_rouge_equals_rouge_score(rouge_type: str, pairs: list) -> None:
    predictions = [p for p, _ in pairs]
    references = [r for _, r in pairs]
    scorer = rouge_scorer.RougeScorer([rouge_type], use_stemmer=True)
    expected = [scorer.score_multi(refs, pred)[rouge_type] for pred, refs in pairs]
    n = len(pairs)

    metric = get_metric(rouge_type)
    result = metric.compute(predictions, references)

    assert set(result) == {rouge_type, f"{rouge_type}_precision", f"{rouge_type}_recall"}
    assert result[rouge_type] == pytest.approx(sum(s.fmeasure for s in expected) / n, abs=1e-9)
    assert result[f"{rouge_type}_precision"] == pytest.approx(
        sum(s.precision for s in expected) / n, abs=1e-9
    )
    assert result[f"{rouge_type}_recall"] == pytest.approx(
        sum(s.recall for s in expected) / n, abs=1e-9
    )
    for (pred, refs), s in zip(pairs, expected, strict=True):
        assert metric.score(pred, refs) == pytest.approx(s.fmeasure, abs=1e-9)
    # A single reference given as a bare string is the same as a one-item list.
    pred, refs = pairs[0]
    assert metric.score(pred, refs[0]) == metric.score(pred, refs)
    assert metric.higher_is_better and metric.name == rouge_type


def test_rouge_multi_reference_takes_the_best() -> None:
    metric = get_metric("rouge1")
    good, bad = "the cat sat on the mat", "stock markets fell sharply"
    assert metric.score("the cat sat on the mat", [bad, good]) == pytest.approx(1.0)
    assert metric.score("the cat sat on the mat", bad) == 0.0


def test_rouge_lsum_splits_sentences_on_newlines() -> None:
    # Summary-level LCS differs from one LCS over the whole text when the sentence order
    # differs: the split must actually happen.
    pred = "the cat sat on the mat\nthe dog barked at the moon"
    ref = "the dog barked at the moon\nthe cat sat on the mat"
    lsum = get_metric("rougeLsum").score(pred, ref)
    assert lsum == pytest.approx(1.0)
    assert get_metric("rougeL").score(pred, ref) < 0.6
    expected = rouge_scorer.RougeScorer(["rougeLsum"], use_stemmer=True).score(ref, pred)
    assert lsum == pytest.approx(expected["rougeLsum"].fmeasure, abs=1e-9)


class _WhitespaceTokenizer:
    def tokenize(self, text: str) -> list[str]:
        return text.lower().split()


def test_rouge_tokenizer_option_handles_non_ascii() -> None:
    pred = "Η κυβέρνηση ανακοίνωσε νέα μέτρα"
    ref = "Η κυβέρνηση ανακοίνωσε μέτρα"
    # The default tokenizer keeps only [a-z0-9]: Greek text has no tokens at all.
    assert get_metric("rouge1").score(pred, ref) == 0.0
    tokenizer = _WhitespaceTokenizer()
    value = get_metric("rouge1", tokenizer=tokenizer).score(pred, ref)
    expected = rouge_scorer.RougeScorer(["rouge1"], tokenizer=tokenizer).score(ref, pred)
    assert value == pytest.approx(expected["rouge1"].fmeasure, abs=1e-9)
    assert value == pytest.approx(2 * 4 / (5 + 4))


def test_rouge_rejects_a_tokenizer_without_tokenize() -> None:
    with pytest.raises(SeqilError, match="tokenize"):
        get_metric("rouge1", tokenizer=str.split)


def test_rouge_on_scitldr(scitldr_rows: list[dict]) -> None:
    # Real summaries with 2–4 reference TLDRs each; the prediction is a lead-2 baseline,
    # one sentence per line (so rougeLsum sees two sentences).
    predictions = ["\n".join(s.strip() for s in row["source"][:2]) for row in scitldr_rows]
    references = [row["target"] for row in scitldr_rows]
    for rouge_type in ROUGE:
        scorer = rouge_scorer.RougeScorer([rouge_type], use_stemmer=True)
        expected = [
            scorer.score_multi(refs, pred)[rouge_type].fmeasure
            for pred, refs in zip(predictions, references, strict=True)
        ]
        result = get_metric(rouge_type).compute(predictions, references)
        assert result[rouge_type] == pytest.approx(sum(expected) / len(expected), abs=1e-9)


# -- BLEU / chrF ---------------------------------------------------------------------------


def test_bleu_equals_sacrebleu_with_variable_reference_counts(pairs: list) -> None:
    predictions = [p for p, _ in pairs]
    references = [r for _, r in pairs]
    assert len({len(r) for r in references}) > 1  # the case under test

    result = get_metric("bleu").compute(predictions, references)
    expected = corpus_bleu(predictions, _streams_repeating_first(references))

    assert result["bleu"] == expected.score
    assert result["bleu_brevity_penalty"] == expected.bp
    assert result["bleu_length_ratio"] == expected.ratio
    assert result["bleu_hyp_len"] == expected.sys_len
    assert result["bleu_ref_len"] == expected.ref_len
    assert [result[f"bleu_precision_{n}"] for n in range(1, 5)] == expected.precisions
    assert 0.0 < result["bleu"] < 100.0  # sacrebleu's 0–100 scale, not 0–1


def test_bleu_equal_reference_counts_and_sentence_level(pairs: list) -> None:
    single = [(p, r[:1]) for p, r in pairs]
    predictions = [p for p, _ in single]
    streams = [[r[0] for _, r in single]]
    metric = get_metric("bleu")
    assert metric.compute(predictions, [r[0] for _, r in single])["bleu"] == (
        corpus_bleu(predictions, streams).score
    )
    for pred, refs in pairs:
        assert metric.score(pred, refs) == sentence_bleu(pred, refs).score


def test_bleu_options_pass_through(pairs: list) -> None:
    predictions = [p.upper() for p, _ in pairs]
    references = [r[:1] for _, r in pairs]
    streams = [[r[0] for r in references]]
    lower = get_metric("bleu", lowercase=True).compute(predictions, references)["bleu"]
    assert lower == corpus_bleu(predictions, streams, lowercase=True).score
    assert lower > get_metric("bleu").compute(predictions, references)["bleu"]
    with pytest.raises(SeqilError, match="bleu"):
        get_metric("bleu", no_such_option=1)
    with pytest.raises(SeqilError, match="unknown tokenize 'nope'.*13a"):
        get_metric("bleu", tokenize="nope")
    with pytest.raises(SeqilError, match="bleu"):
        get_metric("bleu", smooth_method="bad")
    with pytest.raises(SeqilError, match="references"):
        get_metric("bleu", references=[["x"]])


def test_chrf_equals_sacrebleu(pairs: list) -> None:
    predictions = [p for p, _ in pairs]
    references = [r for _, r in pairs]
    streams = _streams_repeating_first(references)
    assert get_metric("chrf").compute(predictions, references) == {
        "chrf": corpus_chrf(predictions, streams).score
    }
    plus = get_metric("chrf", word_order=2).compute(predictions, references)["chrf"]
    assert plus == corpus_chrf(predictions, streams, word_order=2).score
    metric = get_metric("chrf")
    for pred, refs in pairs:
        assert metric.score(pred, refs) == sentence_chrf(pred, refs).score


def test_bleu_and_chrf_on_scitldr(scitldr_rows: list[dict]) -> None:
    predictions = [row["source"][0].strip() for row in scitldr_rows]
    references = [row["target"] for row in scitldr_rows]
    streams = _streams_repeating_first(references)
    assert get_metric("bleu").compute(predictions, references)["bleu"] == (
        corpus_bleu(predictions, streams).score
    )
    assert get_metric("chrf").compute(predictions, references)["chrf"] == (
        corpus_chrf(predictions, streams).score
    )


# -- GLEU ----------------------------------------------------------------------------------


def test_gleu_equals_nltk(pairs: list) -> None:
    predictions = [p for p, _ in pairs]
    references = [r for _, r in pairs]
    expected = corpus_gleu(
        [[r.split() for r in refs] for refs in references], [p.split() for p in predictions]
    )
    metric = get_metric("gleu")
    assert metric.compute(predictions, references) == {"gleu": expected}
    for pred, refs in pairs:
        assert metric.score(pred, refs) == sentence_gleu([r.split() for r in refs], pred.split())
    # The corpus value pools counts; it is not the mean of sentence scores.
    mean = sum(metric.score(p, r) for p, r in pairs) / len(pairs)
    assert not math.isclose(expected, mean)


def test_gleu_options(pairs: list) -> None:
    pred, refs = pairs[0]
    value = get_metric("gleu", min_len=1, max_len=2).score(pred, refs)
    assert value == sentence_gleu([r.split() for r in refs], pred.split(), min_len=1, max_len=2)
    with pytest.raises(SeqilError, match="min_len"):
        get_metric("gleu", min_len=3, max_len=2)


def test_text_metrics_known_values() -> None:
    # Hand-checked anchors, so the equality tests cannot pass on two wrong libraries alike.
    assert get_metric("bleu").score("the cat sat on the mat", "the cat sat on the mat") == (
        pytest.approx(100.0)
    )
    assert get_metric("chrf").score("", "the cat") == 0.0
    assert get_metric("gleu").score("a b c", "a b d") == pytest.approx(3 / 6)
    assert get_metric("rouge2").score("the cat sat", "the cat ran") == pytest.approx(0.5)


@pytest.mark.parametrize("tokenize", ["13a", "intl", "none"])
def test_an_unknown_word_is_one_unmatched_word_in_bleu_and_chrf(tokenize: str) -> None:
    """sacrebleu split the literal <unk> into `< unk >`: three hypothesis words (a BLEU length
    ratio of 1.24 on permutations). Now <unk> scores exactly as a word no reference holds."""
    import sacrebleu

    hyp, ref = "the cat <unk> on the mat", "the cat sat on the mat"
    stand_in = hyp.replace("<unk>", "zzqx")  # a word in no reference, counted by sacrebleu
    ours = get_metric("bleu", tokenize=tokenize).compute([hyp], [[ref]])
    theirs = sacrebleu.corpus_bleu([stand_in], [[ref]], tokenize=tokenize)
    assert ours["bleu_hyp_len"] == theirs.sys_len == 6
    assert ours["bleu"] == pytest.approx(theirs.score)
    assert get_metric("bleu", tokenize=tokenize).score(hyp, [ref]) == pytest.approx(
        sacrebleu.sentence_bleu(stand_in, [ref], tokenize=tokenize).score
    )
    # chrF counts characters: the stand-in here is one character, as "⁇" is.
    chrf = get_metric("chrf").compute([hyp], [[ref]])["chrf"]
    assert chrf == pytest.approx(sacrebleu.corpus_chrf([hyp.replace("<unk>", "q")], [[ref]]).score)
