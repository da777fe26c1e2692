"""Tokenizer training: special ids, EOS post-processing, extra tokens, save / load round trip."""

from __future__ import annotations

from pathlib import Path

import pytest
from transformers import AutoTokenizer, PreTrainedTokenizerFast

from seqil.errors import SeqilError
from seqil.models import load_tokenizer, train_tokenizer
from seqil.models.tokenizer import EOS_ID, PAD_ID, UNK_ID

TEXTS = [
    "the cat sat on the mat .",
    "the dog sat on the log .",
    "a cat and a dog met on a mat , then sat .",
    "O'Neil said the dog 's mat was new .",
]


@pytest.fixture(scope="module", params=["word", "bpe"])
def tokenizer(request: pytest.FixtureRequest) -> PreTrainedTokenizerFast:
    return train_tokenizer(TEXTS, kind=request.param, vocab_size=200)


def test_special_ids_and_eos_appended(tokenizer: PreTrainedTokenizerFast) -> None:
    assert (tokenizer.pad_token_id, tokenizer.eos_token_id, tokenizer.unk_token_id) == (
        PAD_ID,
        EOS_ID,
        UNK_ID,
    )
    assert tokenizer.convert_ids_to_tokens([0, 1, 2]) == ["<pad>", "</s>", "<unk>"]
    encoded = tokenizer(["the cat sat .", "a dog"], text_target=["on the mat", "sat"])
    for ids in encoded["input_ids"] + encoded["labels"]:
        assert ids[-1] == EOS_ID and EOS_ID not in ids[:-1]
    assert "token_type_ids" not in encoded


def test_truncation_keeps_eos(tokenizer: PreTrainedTokenizerFast) -> None:
    ids = tokenizer(TEXTS[2], max_length=4, truncation=True)["input_ids"]
    assert len(ids) == 4 and ids[-1] == EOS_ID


def test_decode_joins_words_with_spaces(tokenizer: PreTrainedTokenizerFast) -> None:
    text = "the cat sat on the mat ."
    ids = tokenizer(text)["input_ids"]
    assert tokenizer.decode(ids, skip_special_tokens=True) == text


def test_save_pretrained_round_trip(tokenizer: PreTrainedTokenizerFast, tmp_path: Path) -> None:
    tokenizer.save_pretrained(tmp_path)
    for loaded in (AutoTokenizer.from_pretrained(tmp_path), load_tokenizer(tmp_path)):
        assert len(loaded) == len(tokenizer)
        assert loaded.get_vocab() == tokenizer.get_vocab()
        for text in [*TEXTS, "unseen words here"]:
            assert loaded(text)["input_ids"] == tokenizer(text)["input_ids"]
            ids = tokenizer(text)["input_ids"]
            assert loaded.decode(ids) == tokenizer.decode(ids)
        assert (loaded.pad_token_id, loaded.eos_token_id, loaded.unk_token_id) == (0, 1, 2)


def test_word_level_is_one_id_per_word_and_unknowns_map_to_unk() -> None:
    tok = train_tokenizer(TEXTS, kind="word")
    ids = tok("O'Neil saw a zebra")["input_ids"]
    assert len(ids) == 5 and ids[3] == UNK_ID  # "zebra" is unseen; "O'Neil" stays one word


def test_extra_tokens_are_single_ids_and_never_split_words() -> None:
    tags = ["O", "B-person", "I-person", "B-never-seen"]
    for kind in ("word", "bpe"):
        tok = train_tokenizer(TEXTS, kind=kind, vocab_size=300, extra_tokens=tags)
        for tag in tags:
            ids = tok(tag, add_special_tokens=False)["input_ids"]
            assert len(ids) == 1 and ids[0] != UNK_ID, (kind, tag)
        assert tok.decode(tok("O B-person I-person")["input_ids"], skip_special_tokens=True) == (
            "O B-person I-person"
        )
        # As vocabulary entries (not added tokens) the tags cannot match inside "O'Neil".
        oneil = tok("O'Neil", add_special_tokens=False)["input_ids"]
        assert tok.convert_tokens_to_ids("O") not in oneil and tok.decode(oneil) == "O'Neil"
    with pytest.raises(SeqilError, match="does not stay one token"):
        train_tokenizer(TEXTS, extra_tokens=tags, split_punctuation=True)


def test_vocab_size_and_min_frequency() -> None:
    tok = train_tokenizer(TEXTS, kind="word", vocab_size=10, extra_tokens=["X", "Y"])
    assert len(tok) <= 10 and tok.convert_tokens_to_ids("X") != UNK_ID
    rare = train_tokenizer(TEXTS, kind="word", min_frequency=2)
    assert rare.convert_tokens_to_ids("zebra") == UNK_ID
    assert rare.convert_tokens_to_ids("log") == UNK_ID  # seen once
    assert rare.convert_tokens_to_ids("sat") != UNK_ID


def test_split_punctuation_and_lowercase() -> None:
    tok = train_tokenizer(["Hello, world. Hello!"], split_punctuation=True, lowercase=True)
    tokens = tok.convert_ids_to_tokens(tok("Hello, World.", add_special_tokens=False)["input_ids"])
    assert tokens == ["hello", ",", "world", "."]


def test_bad_arguments() -> None:
    with pytest.raises(SeqilError, match="kind"):
        train_tokenizer(TEXTS, kind="unigram")
    with pytest.raises(SeqilError, match="no text"):
        train_tokenizer([], kind="word")
    with pytest.raises(SeqilError, match="vocab_size"):
        train_tokenizer(TEXTS, vocab_size=3)
    with pytest.raises(SeqilError, match="whitespace"):
        train_tokenizer(TEXTS, extra_tokens=["two words"])
    with pytest.raises(SeqilError, match="lower-case"):
        train_tokenizer(TEXTS, extra_tokens=["B-PER"], lowercase=True)
