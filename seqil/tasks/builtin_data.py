"""The embedded default data sets: built in code, deterministically, with no download.

- :func:`pydoc_sentences` — **real English**: sentences of the documentation text that every
  CPython ships (``pydoc_data.topics``, the text behind ``help("assert")``), split, tokenised
  into words and punctuation, filtered to prose of 4–16 tokens and de-duplicated. The
  descrambling task's default.
- :func:`pydoc_documents` — **a constructed summarisation sample** from the same text: each
  document is the first sentences (2–5) of a prose paragraph, its summary the paragraph's lead
  sentence. Real text, but an artificial (extractive, lead-1) task: for smoke runs only.
- :func:`synthetic_ner` — **synthetic NER data** (not real data): template sentences in a
  social-media register filled from small gazetteers of the six WNUT-17 entity types, tagged
  in IOB2. For smoke runs only; real NER results need real data (WNUT-17, CoNLL-2003).

``pydoc_data`` differs between Python versions, so the two pydoc corpora are the same on every
machine with the same Python minor version (the counts in the docstrings are for 3.11).
Everything here is pure Python and cached per process.
"""

from __future__ import annotations

import functools
import random
import re

from seqil.tasks.text import split_sentences, word_tokenize

# ---------------------------------------------------------------------------- pydoc text

# A heading's underline ("*****", "=====", "-----", "~~~~~") in the rendered reST.
_RULE = re.compile(r"^\s*([*=\-~^\"+#])\1{2,}\s*$")
# List markers in front of an item ("* ", "- ", "1. ", "(2) ").
_BULLET = re.compile(r"^(?:[*\-•]|\d+\.|\(\d+\))\s+")
# Marks of code rather than prose: identifiers with underscores, operators, brackets, calls,
# "a:b" / "x.y" without a space, grammar rules. A sentence with any of them is not used as a
# descrambling example (its word order is not English word order).
_CODE = re.compile(r"[_=*\[\]{}<>|\\#@^~%+`&$/]|\w\(|\(\s*\)|[:;](?=\S)|\.\w")

DESCRAMBLE_MIN_TOKENS = 4
DESCRAMBLE_MAX_TOKENS = 16
SUMMARY_MAX_SENTENCES = 5
SUMMARY_MAX_LEAD_WORDS = 40


def _pydoc_topics() -> dict[str, str]:
    from pydoc_data.topics import topics

    return topics


def pydoc_paragraphs() -> list[tuple[str, str]]:
    """``(topic, paragraph)`` pairs of ``pydoc_data.topics``, in sorted topic order.

    Paragraphs are separated by blank lines and heading underlines; heading lines themselves
    are dropped, list markers removed and wrapped lines joined. Indented code blocks are kept
    here (the callers filter sentences).
    """
    out: list[tuple[str, str]] = []
    topics = _pydoc_topics()
    for topic in sorted(topics):
        lines = topics[topic].splitlines()
        current: list[str] = []
        for i, line in enumerate(lines):
            following = lines[i + 1] if i + 1 < len(lines) else ""
            # A blank line, an underline, or a heading (the line above an underline) ends the
            # current paragraph and is not part of any.
            if not line.strip() or _RULE.match(line) or _RULE.match(following):
                if current:
                    out.append((topic, " ".join(current)))
                    current = []
                continue
            current.append(_BULLET.sub("", line.strip()))
        if current:
            out.append((topic, " ".join(current)))
    return out


@functools.lru_cache(maxsize=1)
def pydoc_sentences() -> tuple[str, ...]:
    """Prose sentences of CPython's documentation, space-tokenised, unique, in text order.

    Kept: starts with a capital, ends with ``.``/``!``/``?``, has no code-like characters,
    4–16 tokens after tokenisation. Double quotes are dropped first: pydoc renders inline code
    markup as quotes (``the "assert" statement``), which would leave unmatched quote tokens.
    Python 3.11: 556 sentences.
    """
    seen: dict[str, None] = {}
    for _, paragraph in pydoc_paragraphs():
        for sentence in split_sentences(paragraph):
            if _CODE.search(sentence) or not sentence[:1].isupper():
                continue
            tokens = word_tokenize(sentence.replace('"', ""))
            if not DESCRAMBLE_MIN_TOKENS <= len(tokens) <= DESCRAMBLE_MAX_TOKENS:
                continue
            if tokens[-1] not in (".", "!", "?"):
                continue
            seen.setdefault(" ".join(tokens), None)
    return tuple(seen)


@functools.lru_cache(maxsize=1)
def pydoc_documents() -> tuple[tuple[str, str], ...]:
    """``(document, lead sentence)`` pairs built from pydoc paragraphs, unique by document.

    A document is the first sentences of a paragraph, up to the first one that does not end
    like prose (``.``/``!``/``?``) and at most 5; it needs at least 2, and a lead sentence of at
    most 40 words. The text is kept exactly as pydoc has it (no tokenisation).
    Python 3.11: 607 documents (median 42 words; leads: median 15 words).
    """
    seen: dict[str, str] = {}
    for _, paragraph in pydoc_paragraphs():
        kept: list[str] = []
        for sentence in split_sentences(paragraph):
            if not sentence.endswith((".", "!", "?")):
                break
            kept.append(sentence)
            if len(kept) == SUMMARY_MAX_SENTENCES:
                break
        if len(kept) < 2 or len(kept[0].split()) > SUMMARY_MAX_LEAD_WORDS:
            continue
        seen.setdefault(" ".join(kept), kept[0])
    return tuple(seen.items())


# ---------------------------------------------------------------------------- synthetic NER

WNUT_LABELS: tuple[str, ...] = (
    "O",
    "B-corporation",
    "I-corporation",
    "B-creative-work",
    "I-creative-work",
    "B-group",
    "I-group",
    "B-location",
    "I-location",
    "B-person",
    "I-person",
    "B-product",
    "I-product",
)
"""The WNUT-17 tag set (IOB2 over six types), in the hub's ClassLabel order."""

_FIRST_NAMES = (
    "Maria", "James", "Aisha", "Kenji", "Olivia", "Mateo", "Priya", "Liam", "Fatima", "Noah",
    "Chloe", "Diego", "Hannah", "Tariq", "Sofia", "Ethan", "Mei", "Lucas", "Amara", "Jonas",
)  # fmt: skip
_LAST_NAMES = (
    "Lopez", "Chen", "Okafor", "Tanaka", "Smith", "Novak", "Patel", "Murphy", "Haddad", "Kim",
    "Dubois", "Silva", "Berg", "Rossi", "Nguyen", "Walker", "Ivanova", "Mensah",
)  # fmt: skip
_LOCATIONS = (
    "New York", "London", "Paris", "Texas", "Tokyo", "Chicago", "Berlin", "Brooklyn",
    "Los Angeles", "Toronto", "Mumbai", "Sydney", "Florida", "Seattle", "Dublin", "Cape Town",
    "Rio de Janeiro", "Lagos", "Boston", "Madrid", "Nairobi", "Lisbon", "Oslo", "Manila",
)  # fmt: skip
_CORPORATIONS = (
    "Google", "Apple", "Microsoft", "Amazon", "Netflix", "Starbucks", "Twitter", "Nike",
    "Walmart", "Samsung", "Tesla", "Spotify", "Coca-Cola", "Uber", "Disney", "BBC", "Sony",
    "Ikea", "Target", "Verizon",
)  # fmt: skip
_GROUPS = (
    "Coldplay", "Arsenal", "Lakers", "Red Sox", "One Direction", "Real Madrid", "Green Day",
    "Manchester United", "Chicago Bulls", "Metallica", "BTS", "Foo Fighters", "Yankees",
    "Radiohead", "Arcade Fire", "Seahawks", "Little Mix", "Juventus",
)  # fmt: skip
_PRODUCTS = (
    "iPhone", "PlayStation 4", "Xbox One", "Galaxy S7", "Kindle", "MacBook Pro", "Windows 10",
    "Nintendo Switch", "Android", "iPad", "Fitbit", "GoPro", "AirPods", "Chromebook",
    "Model 3", "Echo Dot", "Apple Watch", "Surface Pro",
)  # fmt: skip
_CREATIVE_WORKS = (
    "Game of Thrones", "Star Wars", "Harry Potter", "Stranger Things", "The Walking Dead",
    "Hamlet", "Bohemian Rhapsody", "Breaking Bad", "Frozen", "The Office", "Black Mirror",
    "Hotline Bling", "La La Land", "The Simpsons", "Moby Dick", "Interstellar", "Thriller",
    "Purple Rain",
)  # fmt: skip

# Slots are {type}; every other token is tagged O. Tokens are already split WNUT-style.
_TEMPLATES = (
    "just saw {person} at the airport in {location} lol",
    "{person} is playing {creative-work} live tonight in {location} !",
    "can't believe {corporation} is hiring in {location}",
    "my new {product} from {corporation} already broke :(",
    "watching {creative-work} with {person} tonight",
    "@user have you seen the new {creative-work} trailer ?",
    "{group} concert in {location} was amazing",
    "anyone selling a used {product} near {location} ?",
    "{person} just tweeted about {corporation} again",
    "heading to {location} for the weekend with {person}",
    "{corporation} stock is down after the {product} launch",
    "reading {creative-work} for the third time",
    "{person} and {person} are the best thing about {group}",
    "RT @user : {group} fans are the best",
    "who else is going to see {group} in {location} next week ?",
    "{person} signed with {group} today",
    "finally got my {product} delivered by {corporation}",
    "lol i love {creative-work} so much",
    "the {corporation} store in {location} is packed",
    "{person} from {location} wins the award for {creative-work}",
    "is the {product} worth it or should i wait ?",
    "live from {location} : {person} talks about {creative-work}",
    "traffic in {location} is terrible today",
    "can someone explain why {corporation} bought {corporation} ?",
    "my brother met {person} at a {group} game",
    "listening to {creative-work} by {group} on repeat",
    "new post : my review of the {product}",
    "happy birthday {person} !",
    "{group} just announced a tour of {location}",
    "{corporation} says the {product} will ship in {location} first",
)
_PLAIN_TEMPLATES = (
    "so tired of this rain",
    "good morning everyone , happy friday !",
    "i need coffee before this meeting",
    "cannot sleep again tonight",
    "best day ever , thanks guys",
    "who is up for lunch ?",
)
_PLAIN_FRACTION = 0.1  # share of sentences without entities, as in tweets
_LOWERCASE_FRACTION = 0.2  # social-media text often drops capitals; tags are unchanged
_HELD_OUT_EVERY = 4  # every 4th gazetteer entry appears only in dev / test ("emerging")


def _persons() -> tuple[str, ...]:
    # Full names pair each first name with a deterministic surname; every 5th person goes by
    # the first name alone, as people often do in tweets.
    names = []
    for i, first in enumerate(_FIRST_NAMES):
        if i % 5 == 4:
            names.append(first)
        else:
            names.append(f"{first} {_LAST_NAMES[(i * 7) % len(_LAST_NAMES)]}")
    return tuple(names)


def _gazetteers() -> dict[str, tuple[str, ...]]:
    return {
        "person": _persons(),
        "location": _LOCATIONS,
        "corporation": _CORPORATIONS,
        "group": _GROUPS,
        "product": _PRODUCTS,
        "creative-work": _CREATIVE_WORKS,
    }


def _fill(template: str, rng: random.Random, pools: dict[str, tuple[str, ...]]):
    words: list[str] = []
    tags: list[str] = []
    lowercase = rng.random() < _LOWERCASE_FRACTION
    for token in template.split():
        if token.startswith("{") and token.endswith("}"):
            kind = token[1:-1]
            entity = rng.choice(pools[kind]).split()
            if lowercase:
                entity = [w.lower() for w in entity]
            words.extend(entity)
            tags.extend([f"B-{kind}"] + [f"I-{kind}"] * (len(entity) - 1))
        else:
            words.append(token)
            tags.append("O")
    return words, tags


@functools.lru_cache(maxsize=8)
def synthetic_ner(
    split: str, size: int, seed: int = 0
) -> tuple[tuple[tuple[str, ...], tuple[str, ...]], ...]:
    """``size`` synthetic ``(words, tags)`` sentences of ``split`` (train / validation / test).

    SYNTHETIC, not real data. Each split has its own random stream (seeded by the string
    ``"{seed}-{split}"``: Python seeds ``random.Random`` from a string through SHA-512, so the
    stream is the same in every process, unlike ``hash()``). Training sentences draw entities
    from three quarters of each gazetteer; validation and test draw from all of it, so about a
    quarter of their entity mentions are unseen in training (WNUT's "emerging" entities).
    """
    rng = random.Random(f"{seed}-{split}")
    gazetteers = _gazetteers()
    if split == "train":
        pools = {
            kind: tuple(e for i, e in enumerate(entries) if i % _HELD_OUT_EVERY != 3)
            for kind, entries in gazetteers.items()
        }
    else:
        pools = gazetteers
    out = []
    for _ in range(size):
        if rng.random() < _PLAIN_FRACTION:
            template = rng.choice(_PLAIN_TEMPLATES)
        else:
            template = rng.choice(_TEMPLATES)
        words, tags = _fill(template, rng, pools)
        out.append((tuple(words), tuple(tags)))
    return tuple(out)
