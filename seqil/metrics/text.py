"""Text-overlap metrics backed by their reference implementations.

- ROUGE (``rouge1``, ``rouge2``, ``rougeL``, ``rougeLsum``): Google's ``rouge_score``;
- BLEU and chrF (``bleu``, ``chrf``): ``sacrebleu``, on its 0–100 scale;
- GLEU (``gleu``): ``nltk.translate.gleu_score``, on the 0–1 scale, whitespace tokens.

The libraries are imported in the constructors, not at module import, so that
``import seqil.metrics`` stays cheap (``rouge_score`` and ``nltk`` pull in nltk's package
tree, sacrebleu its tokenisers).
"""

from __future__ import annotations

from typing import Any, Protocol

from seqil.errors import SeqilError
from seqil.metrics.base import Metric

ROUGE_TYPES = ("rouge1", "rouge2", "rougeL", "rougeLsum")


class RougeTokenizer(Protocol):
    """What ``rouge_score`` accepts as a tokenizer: an object with ``tokenize(text)``."""

    def tokenize(self, text: str) -> list[str]: ...


class RougeMetric(Metric):
    """ROUGE-N / ROUGE-L / ROUGE-Lsum F-measure, as ``rouge_score`` computes it.

    ``compute`` is the mean over examples of each example's F-measure, precision and recall
    (keys ``<type>``, ``<type>_precision``, ``<type>_recall``), which is what
    ``rouge_score``'s users usually report (not its bootstrap aggregator). With several
    references, each example uses ``RougeScorer.score_multi``: the reference with the
    highest F-measure, whose precision and recall are reported with it.

    ``rougeLsum`` is the summary-level LCS over sentences; sentences are the lines of the
    text (split on ``"\\n"``). We never pass ``split_summaries=True``: it needs NLTK's
    punkt data, which is not installed here. Put one sentence per line yourself.

    Options:

    - ``use_stemmer`` (default True): Porter stemming in the default tokenizer.
    - ``tokenizer``: an object with ``tokenize(text) -> list[str]`` passed to
      ``RougeScorer``. The default tokenizer lower-cases and keeps only ``[a-z0-9]``
      runs, so non-ASCII words vanish (a text in Greek or with accents loses those words
      and may score 0). ``use_stemmer`` has no effect on a tokenizer given here.
    """

    def __init__(
        self,
        rouge_type: str,
        *,
        use_stemmer: bool = True,
        tokenizer: RougeTokenizer | None = None,
    ) -> None:
        if rouge_type not in ROUGE_TYPES:
            raise SeqilError(f"unknown ROUGE type {rouge_type!r}; expected one of {ROUGE_TYPES}")
        if tokenizer is not None and not callable(getattr(tokenizer, "tokenize", None)):
            raise SeqilError(
                f"metric {rouge_type!r}: option 'tokenizer' must have a tokenize(text) method, "
                f"got {type(tokenizer).__name__}"
            )
        from rouge_score import rouge_scorer

        self.name = rouge_type
        self._scorer = rouge_scorer.RougeScorer(
            [rouge_type], use_stemmer=use_stemmer, tokenizer=tokenizer, split_summaries=False
        )

    def _example(self, prediction: str, references: list[str]) -> Any:
        if len(references) == 1:
            # score_multi with one target is the same, minus the argmax.
            return self._scorer.score(references[0], prediction)[self.name]
        return self._scorer.score_multi(references, prediction)[self.name]

    def _compute(self, predictions: list[str], references: list[list[str]]) -> dict[str, float]:
        f = p = r = 0.0
        for prediction, refs in zip(predictions, references, strict=True):
            s = self._example(prediction, refs)
            f += s.fmeasure
            p += s.precision
            r += s.recall
        n = len(predictions)
        return {self.name: f / n, f"{self.name}_precision": p / n, f"{self.name}_recall": r / n}

    def _score(self, prediction: str, references: list[str]) -> float:
        return float(self._example(prediction, references).fmeasure)


def _ref_streams(references: list[list[str]]) -> list[list[str | None]]:
    """Transpose per-example references to sacrebleu's layout: one stream per reference slot.

    Examples with fewer references than the most are padded with ``None``, which sacrebleu
    drops per segment (``Metric._cache_references``: variable reference counts are
    supported, and the signature then says ``nrefs:var``). Padding with ``""`` would be
    wrong: an empty string is a real (empty) reference and changes the brevity penalty.
    """
    width = max(len(refs) for refs in references)
    return [[refs[k] if k < len(refs) else None for refs in references] for k in range(width)]


# The one rule for the unknown token in text metrics: a decoded output keeps it visible as
# one word, ``<unk>`` (``Task.decode``, the environments' ``info["prediction"]``), and every
# text metric counts it as one word that matches no reference word. rouge-score reads
# ``<unk>`` as the single word "unk" and GLEU splits on whitespace, so both already do;
# sacrebleu's tokenisers would split it into ``< unk >``, three words (a descrambling BLEU
# length ratio of 1.24 on outputs that are permutations of the source), so for sacrebleu it
# becomes U+2047 "⁇", SentencePiece's own rendering of an unknown piece: one token that no
# reference holds.
UNK_TEXT = "<unk>"
UNK_FOR_SACREBLEU = "\u2047"


class _SacreMetric(Metric):
    """Shared plumbing: sacrebleu metric objects built once, options checked up front, and
    ``<unk>`` in a prediction counted as one word (see ``UNK_TEXT``)."""

    def _prediction(self, prediction: Any, index: int | None) -> Any:
        return super()._prediction(prediction, index).replace(UNK_TEXT, UNK_FOR_SACREBLEU)

    def _build(self, cls: Any, options: dict[str, Any]) -> Any:
        if "references" in options:
            # sacrebleu would cache these and score every call against them instead.
            raise SeqilError(f"metric {self.name!r}: 'references' is not an option")
        try:
            return cls(**options)
        except (TypeError, ValueError, KeyError, AssertionError, RuntimeError) as err:
            raise SeqilError(f"metric {self.name!r}: bad option: {err}") from err


class BleuMetric(_SacreMetric):
    """sacrebleu BLEU on the 0–100 scale (as sacrebleu prints it, not 0–1).

    ``compute`` is ``corpus_bleu`` (key ``bleu``), with ``bleu_precision_1..N`` (n-gram
    precisions, 0–100), ``bleu_brevity_penalty`` (0–1), ``bleu_length_ratio``,
    ``bleu_hyp_len`` and ``bleu_ref_len``; ``score`` is ``sentence_bleu``. Several
    references per example are sacrebleu's multi-reference BLEU (n-gram counts clipped by
    the maximum over the references, closest reference length), not a max over separate
    scores; examples may have different numbers of references.

    Options are sacrebleu's ``BLEU`` arguments (``lowercase``, ``tokenize`` (default
    ``"13a"``), ``smooth_method``, ``smooth_value``, ``max_ngram_order``,
    ``effective_order``). As in sacrebleu's ``corpus_bleu`` / ``sentence_bleu``,
    ``effective_order`` defaults to False for the corpus and True for one sentence.
    """

    name = "bleu"

    def __init__(self, **options: Any) -> None:
        from sacrebleu.metrics import BLEU

        tokenize = options.get("tokenize")
        if tokenize is not None and tokenize not in BLEU.TOKENIZERS:
            # sacrebleu would fail with a bare KeyError('name').
            raise SeqilError(
                f"metric 'bleu': unknown tokenize {tokenize!r}; expected one of: "
                + ", ".join(sorted(BLEU.TOKENIZERS))
            )
        corpus = {"effective_order": False, **options}
        sentence = {"effective_order": True, **options}
        self._corpus = self._build(BLEU, corpus)
        self._sentence = self._build(BLEU, sentence)

    def _compute(self, predictions: list[str], references: list[list[str]]) -> dict[str, float]:
        result = self._corpus.corpus_score(predictions, _ref_streams(references))
        out = {"bleu": result.score}
        for n, precision in enumerate(result.precisions, start=1):
            out[f"bleu_precision_{n}"] = precision
        out["bleu_brevity_penalty"] = result.bp
        out["bleu_length_ratio"] = result.ratio
        out["bleu_hyp_len"] = result.sys_len
        out["bleu_ref_len"] = result.ref_len
        return out

    def _score(self, prediction: str, references: list[str]) -> float:
        return float(self._sentence.sentence_score(prediction, references).score)


class ChrfMetric(_SacreMetric):
    """sacrebleu chrF on the 0–100 scale: ``corpus_chrf`` (key ``chrf``), ``sentence_chrf``.

    Options are sacrebleu's ``CHRF`` arguments (``char_order``, ``word_order`` (2 gives
    chrF++), ``beta``, ``lowercase``, ``whitespace``, ``eps_smoothing``). With several
    references sacrebleu keeps, per example, the reference with the best sentence
    F-score's statistics; reference counts may differ between examples.
    """

    name = "chrf"

    def __init__(self, **options: Any) -> None:
        from sacrebleu.metrics import CHRF

        self._metric = self._build(CHRF, options)

    def _compute(self, predictions: list[str], references: list[list[str]]) -> dict[str, float]:
        return {"chrf": self._metric.corpus_score(predictions, _ref_streams(references)).score}

    def _score(self, prediction: str, references: list[str]) -> float:
        return float(self._metric.sentence_score(prediction, references).score)


class GleuMetric(Metric):
    """Google-BLEU (Wu et al. 2016) from nltk, on whitespace tokens, 0–1 scale.

    ``score`` is ``sentence_gleu`` and ``compute`` is ``corpus_gleu`` (key ``gleu``: total
    matched n-grams over total ``max(hyp, ref)`` n-grams, not a mean of sentence scores).
    Several references: nltk uses, per example, the reference with the best ratio.
    Options: ``min_len`` (1) and ``max_len`` (4), the n-gram orders.
    """

    name = "gleu"

    def __init__(self, *, min_len: int = 1, max_len: int = 4) -> None:
        if not (isinstance(min_len, int) and isinstance(max_len, int) and 1 <= min_len <= max_len):
            raise SeqilError(
                f"metric 'gleu': need integers 1 <= min_len <= max_len, got {min_len}, {max_len}"
            )
        from nltk.translate import gleu_score

        self._gleu = gleu_score
        self.min_len = min_len
        self.max_len = max_len

    def _compute(self, predictions: list[str], references: list[list[str]]) -> dict[str, float]:
        value = self._gleu.corpus_gleu(
            [[ref.split() for ref in refs] for refs in references],
            [p.split() for p in predictions],
            min_len=self.min_len,
            max_len=self.max_len,
        )
        return {"gleu": value}

    def _score(self, prediction: str, references: list[str]) -> float:
        return self._gleu.sentence_gleu(
            [ref.split() for ref in references],
            prediction.split(),
            min_len=self.min_len,
            max_len=self.max_len,
        )
