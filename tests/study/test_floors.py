"""The strongest floors: a lookup tagger, a position sort and lead-k, against hand-computed
toys; fitted on the training split only; shown first by ``seqil evaluate --floors``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from seqil.study.baselines import LookupTagger, PositionSort, lead, measure_floors


def test_the_lookup_tagger_by_hand() -> None:
    tagger = LookupTagger.fit(
        ["Paris is nice", "New York is big", "paris"],
        ["B-LOC O O", "B-LOC I-LOC O O", "B-PER"],
    )
    assert tagger.by_form == {"Paris": "B-LOC", "is": "O", "nice": "O", "New": "B-LOC",
                              "York": "I-LOC", "big": "O", "paris": "B-PER"}  # fmt: skip
    assert tagger.by_lower["paris"] == "B-LOC"  # a tie (1 B-LOC, 1 B-PER): sorted order
    # PARIS backs off to the lower-cased form; Rome was never seen: O; adjacent words of one
    # type form one entity, whatever B- / I- the lookup gave them.
    assert tagger.tag(["PARIS", "New", "York", "Rome", "paris", "York"]) == [
        "B-LOC", "I-LOC", "I-LOC", "O", "B-PER", "B-LOC"
    ]  # fmt: skip


def test_the_position_sort_by_hand() -> None:
    # Mean relative positions: 1 → (0 + 0 + 1) / 3, 2 → (0.5 + 0.5) / 2 (a one-token
    # target counts 0.5), 3 → (1 + 1) / 2; 9 is <unk>, never ranked.
    sorter = PositionSort.fit([[1, 2, 3], [1, 3], [2], [9, 1]], unk_id=9)
    assert sorter.mean_position == {1: pytest.approx(1 / 3), 2: 0.5, 3: 1.0}
    sorter = PositionSort.fit([[1, 2, 3], [1, 3], [2]], unk_id=9)
    assert sorter.mean_position == {1: 0.0, 2: 0.5, 3: 1.0}
    # Seen tokens fill their own slots in order of their means; <unk> (9) and a token no
    # training target holds (7) keep their source positions.
    assert sorter.order([3, 9, 1, 7, 2]) == [1, 9, 2, 7, 3]
    assert sorter.order([2, 2, 1]) == [1, 2, 2]  # equal means keep source order


def test_lead_is_the_first_k_source_tokens() -> None:
    assert lead([[1, 2, 3], [4]], 2) == [[1, 2], [4]]


def _conll(path: Path, sentences: list[list[tuple[str, str]]]) -> None:
    path.write_text("\n\n".join("\n".join(f"{w} {t}" for w, t in s) for s in sentences) + "\n",
                    encoding="utf-8")  # fmt: skip


def test_the_floors_never_see_dev_or_test(tmp_path: Path, capsys) -> None:
    """Zanzibar is a LOC in dev and test only: the tagger fitted on train cannot know it
    (span F1 0 on a test split whose only entity it is); once train holds it, F1 is 1."""
    from seqil.cli.main import main

    data = tmp_path / "data"
    data.mkdir()
    plain = [[("we", "O"), ("went", "O"), ("home", "O")]] * 6
    _conll(data / "train.conll", plain + [[("Paris", "B-LOC"), ("is", "O")]])
    zanzibar = [[("to", "O"), ("Zanzibar", "B-LOC")]] * 3
    _conll(data / "dev.conll", zanzibar)
    _conll(data / "test.conll", zanzibar)
    run = tmp_path / "run"
    flags = ["--task", "ner", "--data", str(data), "--max-steps", "1", "--max-eval-examples",
             "2", "--disable-tqdm", "true", "--report-to", "none"]  # fmt: skip
    assert main(["train", "--algo", "bc", *flags, "--output-dir", str(run)]) == 0
    floors = measure_floors(run, split="test")
    assert floors["metric"] == "span_f1" and floors["examples"] == 3
    assert floors["strongest"]["name"].startswith("lookup tagger")
    assert floors["strongest"]["metrics"]["span_f1"] == 0.0
    assert floors["trivial"]["metrics"]["span_f1"] == 0.0
    _conll(data / "train.conll", plain + [[("Paris", "B-LOC"), ("is", "O")]] + zanzibar)
    seen = tmp_path / "seen"
    assert main(["train", "--algo", "bc", *flags, "--output-dir", str(seen)]) == 0
    assert measure_floors(seen, split="test")["strongest"]["metrics"]["span_f1"] == 1.0

    # seqil evaluate --floors: the floors first, on the same rows, kept in report.json.
    capsys.readouterr()
    report = tmp_path / "report"
    assert main(["evaluate", "--model", str(seen), "--floors", "--output", str(report)]) == 0
    printed = capsys.readouterr().out
    assert printed.index("strongest floor: lookup tagger") < printed.index("| figure | value |")
    saved = json.loads((report / "report.json").read_text(encoding="utf-8"))
    assert saved["floors"]["strongest"]["metrics"]["span_f1"] == 1.0
    assert "not above the strongest floor" in printed  # a 1-step BC is not


def test_descrambling_and_summarisation_floors_on_the_embedded_data(tmp_path: Path) -> None:
    from .test_baselines import make_run

    floors = measure_floors(make_run(tmp_path / "d", "descramble"), split="test")
    assert floors["strongest"]["name"].startswith("position sort")
    # Counting positions beats copying the scrambled source by far on this data.
    tau = floors["strongest"]["metrics"]["token_kendall_tau"]
    assert tau > floors["trivial"]["metrics"]["token_kendall_tau"] + 0.2
    floors = measure_floors(make_run(tmp_path / "s", "summarize"), split="test")
    fit = floors["strongest"]["fit"]
    assert (
        floors["strongest"]["name"] == f"lead-{fit['k']} (first {fit['k']} source tokens; "
        "k chosen on dev)"
    )
    assert fit["dev"][str(fit["k"])] == max(fit["dev"].values())  # chosen on dev, not test
    assert floors["strongest"]["metrics"]["rougeL"] > floors["trivial"]["metrics"]["rougeL"]


def test_floors_refuse_what_has_none(tmp_path: Path, capsys) -> None:
    from seqil.cli.main import main

    (tmp_path / "m").mkdir()
    code = main(["evaluate", "--model", str(tmp_path / "m"), "--floors"])
    err = capsys.readouterr().err
    assert code == 2 and "--floors needs a run of one of the tasks" in err


def test_floor_gate_is_a_t_interval_of_the_per_seed_differences() -> None:
    import math

    from scipy import stats

    from seqil.study.report import floor_gate

    gate = floor_gate([0.30, 0.32, 0.34], 0.25)
    half = stats.t.ppf(0.975, 2) * 0.02 / math.sqrt(3)  # the differences' std is 0.02
    assert gate["difference"] == pytest.approx(0.07)
    assert (gate["low"], gate["high"]) == (pytest.approx(0.07 - half), pytest.approx(0.07 + half))
    assert gate["beyond_noise"]
    # Above the floor on average but not beyond seed noise: the gate fails.
    assert not floor_gate([0.20, 0.40, 0.28], 0.25)["beyond_noise"]
    one = floor_gate([0.26], 0.25)
    assert one["low"] is None and one["beyond_noise"]


def test_floor_gate_pairs_per_seed_floors_with_the_scores() -> None:
    """A floor fitted on each seed's own demonstrations is paired with that seed's score:
    the differences are per seed, so a floor that moves with the score cancels its noise."""
    from seqil.study.report import floor_gate

    scores, floors = [0.30, 0.50, 0.40], [0.25, 0.45, 0.35]
    paired = floor_gate(scores, floors)
    assert paired["difference"] == pytest.approx(0.05)
    assert paired["score"] == pytest.approx(0.35)
    assert paired["low"] == pytest.approx(0.05) and paired["high"] == pytest.approx(0.05)
    assert paired["beyond_noise"]
    # Against the floors' mean as one number the same scores are within noise.
    assert not floor_gate(scores, 0.35)["beyond_noise"]
    with pytest.raises(ValueError, match="3 scores paired with 2"):
        floor_gate(scores, floors[:2])
