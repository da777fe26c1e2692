"""Realistic text for the metric tests: summaries and translations, hand-written.

One list of (prediction, references) pairs covers what the metrics must survive: one and
several references (different counts per example), an empty prediction, an empty
reference, multi-line (sentence per line) texts for rougeLsum, punctuation, numbers,
accented / Greek / CJK text and emoji.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

PAIRS: list[tuple[str, list[str]]] = [
    (
        "The committee approved the new budget on Tuesday.",
        ["The committee approved the budget on Tuesday."],
    ),
    (
        "Researchers propose a memory-efficient method for incremental class learning.",
        [
            "A brain-inspired model for incremental class learning that stores no examples.",
            "FearNet learns new classes without storing previous examples.",
            "We propose a generative dual-memory model for incremental learning.",
        ],
    ),
    (
        "Prices rose by 3.5% in March, the fastest pace since 2008.",
        ["Consumer prices rose 3.5 percent in March, the fastest rise since 2008."],
    ),
    ("", ["The minister resigned after the vote."]),
    (
        "We show that dropout improves generalisation.\nIt also speeds up training.",
        [
            "Dropout improves generalisation.\nTraining is also faster with dropout.",
            "Dropout helps models generalise better and train faster.",
        ],
    ),
    (
        "The cat sat on the mat.",
        ["The cat is sitting on the mat.", "A cat sat on a mat."],
    ),
    (
        "Le président a annoncé une réforme des retraites.",
        ["Le président a présenté la réforme des retraites."],
    ),
    (
        "Η κυβέρνηση ανακοίνωσε νέα μέτρα για την οικονομία.",
        ["Η κυβέρνηση ανακοίνωσε μέτρα για την οικονομία."],
    ),
    ("東京で新しい博物館が開館した。", ["東京に新しい美術館が開館しました。"]),
    (
        "Great match tonight ⚽ the home team won 2-1 🎉",
        ["The home team won 2-1 in a great match tonight."],
    ),
    (
        "a novel attention mechanism for long documents",
        [
            "A new attention mechanism that scales to long documents.",
            "Sparse attention for long inputs.",
        ],
    ),
    (
        "The company reported a loss of $2 billion for the quarter.",
        ["The company reported a quarterly loss of 2 billion dollars."],
    ),
    (
        "Heavy rain caused flooding in the north of the country.",
        ["Floods hit the north after days of heavy rain.", "Heavy rain flooded the north."],
    ),
    ("Nothing in common here.", ["Completely unrelated reference sentence."]),
    ("the the the the the", ["The cat sat on the mat."]),
    (
        "We prove a lower bound on the sample complexity.",
        ["We prove a lower bound on the sample complexity."],
    ),
    (
        "The model is trained with reinforcement learning.\nRewards come from ROUGE.",
        [
            "We train the model with reinforcement learning using ROUGE rewards.",
            "RL with a ROUGE reward.\nMixed with maximum likelihood.",
            "Policy gradient on ROUGE.",
            "A reinforcement learning objective improves summaries.",
        ],
    ),
    (
        "Scientists discovered a new species of frog in the Amazon.",
        ["A new frog species was discovered in the Amazon rainforest."],
    ),
    ("Short.", ["A much longer reference that the short prediction cannot match."]),
    (
        "The central bank kept interest rates unchanged at 4.25%.",
        ["The central bank held rates at 4.25 percent.", "Interest rates were left unchanged."],
    ),
    ("   Leading and trailing   spaces  ", ["Leading and trailing spaces"]),
    (
        "Die Regierung plant höhere Steuern für große Unternehmen.",
        ["Die Regierung plant höhere Steuern für Großkonzerne."],
    ),
    (
        "An empty reference follows.",
        [""],
    ),
    (
        "We introduce a benchmark for multilingual question answering in 12 languages.",
        [
            "A multilingual question answering benchmark covering 12 languages.",
            "New QA benchmark in twelve languages.",
        ],
    ),
    (
        "The bridge, built in 1932, will be closed for repairs until June.",
        ["The 1932 bridge will close for repairs until June."],
    ),
    (
        "Our method outperforms strong baselines on three datasets.",
        ["The method beats baselines on three data sets.", "Outperforms baselines."],
    ),
    ("Ça va très bien, merci !", ["Ça va bien, merci."]),
    (
        "The storm knocked out power to 200,000 homes across the region.",
        ["Power was cut to 200,000 homes by the storm."],
    ),
    (
        "Self-critical sequence training uses the greedy output as its baseline.",
        ["SCST uses the reward of the greedy decode as the baseline for REINFORCE."],
    ),
    (
        "Voters in the city rejected the proposal by a wide margin.",
        ["City voters rejected the proposal.", "The proposal was rejected by voters."],
    ),
]


@pytest.fixture(scope="session")
def pairs() -> list[tuple[str, list[str]]]:
    return PAIRS


@pytest.fixture(scope="session")
def scitldr_rows(data_dir: Path) -> list[dict]:
    """The first rows of SciTLDR-A test (several reference TLDRs each); skips if absent."""
    path = data_dir / "scitldr_a" / "test.jsonl"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    rows = []
    with path.open(encoding="utf-8") as handle:
        for line in handle:
            rows.append(json.loads(line))
            if len(rows) == 40:
                break
    return rows
