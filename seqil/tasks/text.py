"""Small, dependency-free text helpers: a word / punctuation tokeniser and a sentence splitter.

They exist so that the embedded default corpora (built from CPython's documentation text) and
the ``tokenize=True`` option of the descrambling task do not need NLTK data, which is not
installed on these machines (docs/design.md §10). They are deliberately simple and deterministic:
the same text gives the same tokens on every machine and Python version.
"""

from __future__ import annotations

import re

# A word is a run of word characters, optionally joined by inner hyphens or apostrophes
# ("non-empty", "don't", "container’s"); every other non-space character is its own token.
_TOKEN = re.compile(r"\w+(?:[-'’]\w+)*|[^\w\s]")

# A sentence ends at . ! or ? followed by whitespace and a capital letter (optionally after
# an opening quote or parenthesis). Abbreviations such as "e.g. the" are not split because
# the next word is lower-case; "Mr. Smith" would be, which is acceptable for our corpora.
_SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[\"'“‘(]?[A-Z])")


def word_tokenize(text: str) -> list[str]:
    """Split ``text`` into words and punctuation marks.

    >>> word_tokenize("The for-loop isn't over, yet.")
    ['The', 'for-loop', "isn't", 'over', ',', 'yet', '.']
    """
    return _TOKEN.findall(text)


def split_sentences(text: str) -> list[str]:
    """Split running text (one paragraph, newlines already joined) into sentences.

    >>> split_sentences("It works. See also the code module. e.g. this stays.")
    ['It works.', 'See also the code module. e.g. this stays.']
    """
    text = " ".join(text.split())
    if not text:
        return []
    return [part.strip() for part in _SENTENCE_END.split(text) if part.strip()]
