"""Tokenizers trained on a task's own text with the ``tokenizers`` library (docs/design.md §2.5).

Every tokenizer made here has the same special tokens at the same ids, ``<pad>`` = 0,
``</s>`` = 1 (EOS) and ``<unk>`` = 2, and a post-processor that appends ``</s>`` to every
encoded sequence, so ``tokenizer(text)["input_ids"]`` and
``tokenizer(text_target=text)["input_ids"]`` both end with EOS (what a T5 policy expects:
pad is also its decoder start token). They are wrapped in ``PreTrainedTokenizerFast`` and
round-trip through ``save_pretrained`` / ``from_pretrained`` (or ``AutoTokenizer``).

Two kinds:

- ``word``: one id per whitespace-separated word (the data sets are already tokenised), with
  an optional punctuation split for raw text. Decoding joins tokens with single spaces.
- ``bpe``: byte-pair encoding over words marked with a leading ``▁`` (Metaspace, prepended to
  every word) so each word is encoded the same way wherever it appears — a permutation of the
  words gives a permutation of the word pieces, which the descrambling bag relies on.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from seqil.errors import SeqilError

if TYPE_CHECKING:
    from transformers import PreTrainedTokenizerFast

PAD_TOKEN = "<pad>"
EOS_TOKEN = "</s>"
UNK_TOKEN = "<unk>"
SPECIAL_TOKENS: tuple[str, ...] = (PAD_TOKEN, EOS_TOKEN, UNK_TOKEN)
"""In id order: the trainers give special tokens the first ids in the order listed."""
PAD_ID, EOS_ID, UNK_ID = 0, 1, 2
TOKENIZER_KINDS: tuple[str, ...] = ("word", "bpe")


def _counting(texts: Iterable[str], counter: list[int]) -> Iterator[str]:
    # The trainers consume an iterator once; count on the way so that empty input is caught
    # without materialising a large corpus.
    for text in texts:
        if not isinstance(text, str):
            raise SeqilError(f"tokenizer training text must be strings, got {type(text).__name__}")
        counter[0] += 1
        yield text


def train_tokenizer(
    texts: Iterable[str],
    kind: str = "word",
    vocab_size: int = 8000,
    min_frequency: int = 1,
    extra_tokens: Sequence[str] = (),
    *,
    split_punctuation: bool = False,
    lowercase: bool = False,
) -> PreTrainedTokenizerFast:
    """Train a ``word`` or ``bpe`` tokenizer on ``texts``.

    Args:
        texts: the training text, one string per sentence / document.
        kind: ``"word"`` (word-level, whitespace split) or ``"bpe"``.
        vocab_size: the most ids the tokenizer has, special and extra tokens included.
        min_frequency: a word (or merge) seen fewer times is left out (maps to ``<unk>``).
        extra_tokens: tokens that must each be exactly one id whether or not the text has
            them (NER tags). They join the model's vocabulary itself (for ``bpe`` as
            ``▁token``, with whole-word lookup before merges), so they are matched only as
            whole whitespace-separated words — never inside a word such as ``O'Neil`` — and
            decode with normal spacing. One that the pre-tokenizer would split (punctuation
            with ``split_punctuation=True``) raises SeqilError.
        split_punctuation: split punctuation off words before the word / BPE model (for raw
            text such as abstracts; pre-tokenised data does not need it).
        lowercase: lower-case the text in the normaliser (decoded text is then lower-case).
    """
    from tokenizers import (
        Tokenizer,
        decoders,
        models,
        normalizers,
        pre_tokenizers,
        processors,
        trainers,
    )
    from transformers import PreTrainedTokenizerFast

    if kind not in TOKENIZER_KINDS:
        raise SeqilError(
            f"tokenizer kind must be one of {', '.join(TOKENIZER_KINDS)}, got {kind!r}"
        )
    extras = [t for t in dict.fromkeys(extra_tokens) if t not in SPECIAL_TOKENS]
    for token in extras:
        if not token or any(c.isspace() for c in token):
            raise SeqilError(f"extra token {token!r} must be non-empty and contain no whitespace")
        if lowercase and token != token.lower():
            raise SeqilError(
                f"extra token {token!r} is not lower-case but lowercase=True would never let "
                "the text match it"
            )
    smallest = len(SPECIAL_TOKENS) + len(extras) + 1
    if vocab_size < smallest:
        raise SeqilError(f"vocab_size must be at least {smallest} here, got {vocab_size}")
    if min_frequency < 1:
        raise SeqilError(f"min_frequency must be >= 1, got {min_frequency}")

    # Extra tokens come out of the trained budget so the total stays within vocab_size.
    trained_size = vocab_size - len(extras)
    counter = [0]
    if kind == "word":
        tokenizer = Tokenizer(models.WordLevel(unk_token=UNK_TOKEN))
        trainer = trainers.WordLevelTrainer(
            vocab_size=trained_size,
            min_frequency=min_frequency,
            special_tokens=list(SPECIAL_TOKENS),
            show_progress=False,
        )
    else:
        tokenizer = Tokenizer(models.BPE(unk_token=UNK_TOKEN))
        trainer = trainers.BpeTrainer(
            vocab_size=trained_size,
            min_frequency=min_frequency,
            special_tokens=list(SPECIAL_TOKENS),
            show_progress=False,
        )
        tokenizer.decoder = decoders.Metaspace(replacement="▁", prepend_scheme="always")
    # Whitespace first (the data are tokenised), then punctuation off the words, then (BPE)
    # the word-boundary mark on every piece: punctuation split before the whitespace would
    # leave stray "▁" pieces for the spaces next to punctuation.
    steps = [pre_tokenizers.WhitespaceSplit()]
    if split_punctuation:
        steps.append(pre_tokenizers.Punctuation("isolated"))
    if kind == "bpe":
        steps.append(
            pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="always", split=False)
        )
    tokenizer.pre_tokenizer = steps[0] if len(steps) == 1 else pre_tokenizers.Sequence(steps)
    if lowercase:
        tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.train_from_iterator(_counting(texts, counter), trainer=trainer)
    if counter[0] == 0:
        raise SeqilError("no text to train the tokenizer on (the dataset is empty)")

    if extras:
        tokenizer = _with_extra_tokens(tokenizer, kind, extras)

    for token, expected in zip(SPECIAL_TOKENS, (PAD_ID, EOS_ID, UNK_ID), strict=True):
        got = tokenizer.token_to_id(token)
        if got != expected:  # a guard on the trainers' ordering, which the models rely on
            raise AssertionError(f"{token} got id {got}, expected {expected}")
    for token in extras:
        pieces = tokenizer.encode(token, add_special_tokens=False).ids
        if len(pieces) != 1:
            raise SeqilError(
                f"extra token {token!r} does not stay one token under this pre-tokenizer "
                f"(split_punctuation={split_punctuation}): it becomes {len(pieces)} pieces"
            )
    tokenizer.post_processor = processors.TemplateProcessing(
        single=f"$A {EOS_TOKEN}",
        pair=f"$A {EOS_TOKEN} $B {EOS_TOKEN}",
        special_tokens=[(EOS_TOKEN, EOS_ID)],
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        pad_token=PAD_TOKEN,
        eos_token=EOS_TOKEN,
        unk_token=UNK_TOKEN,
        model_input_names=["input_ids", "attention_mask"],
        # Decoded text must be exactly the tokens joined by spaces: the default clean-up
        # would glue " ." and " 's" to the previous word and change descrambled outputs.
        clean_up_tokenization_spaces=False,
        padding_side="right",
    )


def _with_extra_tokens(tokenizer: Any, kind: str, extras: Sequence[str]) -> Any:
    """``tokenizer`` with every extra token as a whole-word entry of its model's vocabulary.

    Vocabulary entries rather than "added tokens": added tokens are matched inside words and
    lose their spacing in the Metaspace decoder. For BPE the entry is ``▁token`` (the form of
    a whole word) and ``ignore_merges`` makes the model look a word up before merging, as
    Llama 3's tokenizer does; a word that is a vocabulary entry then maps to that one id.
    """
    from tokenizers import Tokenizer

    state = json.loads(tokenizer.to_str())
    vocab = state["model"]["vocab"]
    prefix = "▁" if kind == "bpe" else ""
    taken = [*vocab.values(), *(t["id"] for t in state.get("added_tokens", []))]
    next_id = max(taken) + 1
    for token in extras:
        if prefix + token not in vocab:
            vocab[prefix + token] = next_id
            next_id += 1
    if kind == "bpe":
        state["model"]["ignore_merges"] = True
    return Tokenizer.from_str(json.dumps(state))
