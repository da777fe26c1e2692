"""The summarize task's ``no_repeat_ngram_size`` option: n-gram blocking in the action mask.

The rule is transformers' ``no_repeat_ngram_size`` (Paulus et al. 2018, §2.5 use trigram
blocking at test time), but inside the task's allowed-action mask, so that every decoder
honouring the mask (greedy roll-ins, RL sampling, beam search, the teacher-forced /
free-running errors) blocks the same tokens. Checked against a pure-Python brute force.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
import torch

from seqil.errors import SeqilError
from seqil.tasks import get_task

MAX_TARGET = 40


@pytest.fixture(scope="module")
def tok():
    task = get_task("summarize", max_source_length=32, max_target_length=MAX_TARGET)
    return task.build_tokenizer(task.load(split="train"))


def blocked_by_brute_force(prefix: list[int], n: int, pad: int) -> set[int]:
    """The tokens that would complete an n-gram already in ``prefix`` (pads dropped)."""
    seq = [x for x in prefix if x != pad]
    if n < 1 or len(seq) < n:
        return set()
    suffix = seq[len(seq) - n + 1 :]
    return {seq[i + n - 1] for i in range(len(seq) - n + 1) if seq[i : i + n - 1] == suffix}


def random_prefixes(tok, rng: random.Random, rows: int, width: int) -> torch.Tensor:
    """[rows, width] prefixes over few ids (so n-grams repeat), with pads at the front (the
    decoder-start token), at the back (shorter rows of a batch) and in the middle, and some
    finished rows (EOS, then pads)."""
    pad, eos = tok.pad_token_id, tok.eos_token_id
    alphabet = [tok.unk_token_id, 5, 6, 7, 8, 9]
    out = []
    for _ in range(rows):
        length = rng.randint(0, width)
        row = [rng.choice(alphabet) for _ in range(length)]
        kind = rng.random()
        if kind < 0.25 and row:
            row.insert(0, pad)
        elif kind < 0.35 and len(row) > 2:
            row.insert(rng.randrange(1, len(row)), pad)
        elif kind < 0.45 and row:
            row[rng.randrange(len(row))] = eos
        out.append((row + [pad] * width)[:width])
    return torch.tensor(out, dtype=torch.long)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_mask_matches_brute_force(tok, n: int) -> None:
    base = get_task("summarize", max_target_length=MAX_TARGET)
    task = get_task("summarize", max_target_length=MAX_TARGET, no_repeat_ngram_size=n)
    pad, eos = tok.pad_token_id, tok.eos_token_id
    rng = random.Random(n)
    hits = 0
    for width in (0, 1, 2, 5, 12, 30):
        prefix = random_prefixes(tok, rng, 48, width)
        sources = torch.full((prefix.shape[0], 3), 5)
        for vocab in (None, len(tok) + 7):  # the model's output size may exceed the tokenizer
            old = base.action_mask(sources, prefix, tok, vocab)
            new = task.action_mask(sources, prefix, tok, vocab)
            for b, row in enumerate(prefix.tolist()):
                expected = old[b].clone()
                blocked = blocked_by_brute_force(row, n, pad) - {eos}
                expected[sorted(blocked)] = False
                hits += bool(old[b, sorted(blocked)].any()) if blocked else 0
                assert torch.equal(new[b], expected), (n, row)
                assert new[b, eos] == old[b, eos]  # EOS is never blocked
    assert hits > 20  # the prefixes did repeat n-grams of unfinished rows


def test_candidate_mask_agrees(tok) -> None:
    task = get_task("summarize", max_target_length=MAX_TARGET, no_repeat_ngram_size=2)
    assert task.action_candidates(torch.tensor([[5, 6, 1]]), tok) is None
    prefix = random_prefixes(tok, random.Random(7), 16, 10)
    sources = torch.full((16, 3), 5)
    candidates = torch.tensor([[0, 1, 2, 5, 6, 7, 8, 9, 10]]).expand(16, -1)
    full = task.action_mask(sources, prefix, tok)
    narrow = task.candidate_mask(sources, prefix, candidates, tok)
    assert torch.equal(narrow, full.gather(1, candidates))


def test_eos_stays_allowed_when_every_word_is_blocked(tok) -> None:
    task = get_task("summarize", max_target_length=len(tok) + 2, no_repeat_ngram_size=1)
    words = torch.arange(3, len(tok))[None, :]  # every non-special id once
    mask = task.action_mask(torch.tensor([[5, 1]]), words, tok)
    assert mask[0].nonzero().flatten().tolist() == [tok.eos_token_id]


def test_zero_is_off_and_validation(tok) -> None:
    base = get_task("summarize", max_target_length=MAX_TARGET)
    off = get_task("summarize", max_target_length=MAX_TARGET, no_repeat_ngram_size=0)
    assert base.options.no_repeat_ngram_size == 0
    prefix = random_prefixes(tok, random.Random(3), 32, 12)
    sources = torch.full((32, 3), 5)
    today = base.action_mask(sources, prefix, tok)
    assert torch.equal(off.action_mask(sources, prefix, tok), today)
    pad, eos, unk = tok.pad_token_id, tok.eos_token_id, tok.unk_token_id
    for b, row in enumerate(prefix.tolist()):  # today's rule, by hand
        words = [x for x in row if x not in (pad, eos)]
        expected = torch.ones(len(tok), dtype=torch.bool)
        expected[[pad, unk]] = False
        if eos in row or len(words) >= MAX_TARGET - 1:
            expected[:] = False
            expected[eos] = True
        assert torch.equal(today[b], expected)
    for bad in (-1, 2.5, "3", True):
        with pytest.raises(SeqilError, match="no_repeat_ngram_size"):
            get_task("summarize", no_repeat_ngram_size=bad)


def has_repeated_ngram(tokens: list[int], n: int) -> bool:
    grams = [tuple(tokens[i : i + n]) for i in range(len(tokens) - n + 1)]
    return len(grams) != len(set(grams))


def _prepared(out: Path, n: int):
    from seqil.algorithms import get_algorithm
    from seqil.algorithms.config import parse_config
    from seqil.algorithms.setup import prepare

    config_class, _ = get_algorithm("bc")
    args = [
        "--task", "summarize", "--output-dir", str(out), "--seed", "0",
        "--max-train-examples", "16", "--max-eval-examples", "6", "--disable-tqdm", "true",
        "--task-options", json.dumps({"max_target_length": 24, "no_repeat_ngram_size": n}),
    ]  # fmt: skip
    torch.manual_seed(0)
    return prepare(parse_config(config_class, args, algo="bc"))


def test_greedy_decode_and_evaluate_block_repeats(tmp_path: Path) -> None:
    from seqil.evaluation import run_evaluation
    from seqil.runs import save_run

    unblocked = _prepared(tmp_path / "plain", 0)
    plain = unblocked.decode(unblocked.eval)
    assert any(has_repeated_ngram(o, 3) for o in plain)  # the untrained policy repeats itself
    prepared = _prepared(tmp_path / "blocked", 3)
    assert prepared.task.options.no_repeat_ngram_size == 3
    outputs = prepared.decode(prepared.eval)
    assert outputs and not any(has_repeated_ngram(o, 3) for o in outputs)
    assert sum(map(len, outputs)) > len(outputs)  # the outputs are not all empty

    # The option is saved with the run and `seqil evaluate` on the folder uses it.
    run = save_run(prepared, tmp_path / "blocked", {})
    saved = json.loads((run / "config.seqil.json").read_text(encoding="utf-8"))
    assert json.loads(saved["task_options"])["no_repeat_ngram_size"] == 3
    report = run_evaluation(
        str(run), split="test", max_examples=4, batch_size=4, progress=False, beams=(1, 2)
    )
    assert report["task_options"]["no_repeat_ngram_size"] == 3
    assert report["degeneration"]["repeated_trigram_rate"] == 0.0  # greedy and beam outputs
