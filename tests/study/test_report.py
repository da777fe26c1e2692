"""The report's statistics on synthetic scores: rliable's estimators equal the hand / numpy
values, their intervals bracket them, and the report puts each where it belongs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rliable import metrics as rl_metrics

from seqil.errors import SeqilError
from seqil.study.baselines import normalise
from seqil.study.config import parse_study
from seqil.study.report import (
    build_report,
    interval_estimates,
    mann_whitney_improvement,
    probability_of_improvement,
    to_markdown,
    write_figures,
)
from seqil.study.runner import SCORE_FILE, plan

# 8 runs x 3 tasks; some scores above 1 (clipped by the optimality gap), some below 0.
SCORES = np.array(
    [[0.10, 0.52, 1.30], [0.22, 0.48, 0.95], [0.05, 0.61, 1.10], [0.31, 0.40, 0.80],
     [0.18, 0.55, 0.99], [-0.05, 0.47, 1.05], [0.27, 0.58, 0.90], [0.12, 0.50, 1.20]]
)  # fmt: skip


def test_aggregates_equal_the_hand_values_and_the_intervals_bracket_them() -> None:
    stats = interval_estimates(SCORES, reps=300, seed=1)
    flat = np.sort(SCORES.ravel())  # 24 values: the IQM is the mean of the middle 12
    assert stats["iqm"]["point"] == pytest.approx(flat[6:18].mean())
    assert stats["mean"]["point"] == pytest.approx(SCORES.mean())
    assert stats["median"]["point"] == pytest.approx(np.median(SCORES.mean(axis=0)))
    assert stats["optimality_gap"]["point"] == pytest.approx(np.mean(1 - np.minimum(SCORES, 1)))
    for name, stat in stats.items():
        assert stat["low"] <= stat["point"] <= stat["high"], name
        assert stat["low"] < stat["high"], name
    # And equal to rliable's own estimators on the same scores.
    assert stats["iqm"]["point"] == pytest.approx(rl_metrics.aggregate_iqm(SCORES))
    assert stats["optimality_gap"]["point"] == pytest.approx(
        rl_metrics.aggregate_optimality_gap(SCORES)
    )
    # Reproducible: the same seed gives the same intervals.
    assert interval_estimates(SCORES, reps=300, seed=1) == stats


def test_per_task_median_is_over_seeds() -> None:
    column = SCORES[:, 1:2]
    stats = interval_estimates(column, reps=200, seed=0, per_task=True)
    assert stats["median"]["point"] == pytest.approx(np.median(column))
    assert stats["mean"]["point"] == pytest.approx(column.mean())


def test_probability_of_improvement_on_constructed_cases() -> None:
    low = np.array([[0.1, 0.2], [0.15, 0.25], [0.12, 0.22]])
    high = low + 0.5
    better = probability_of_improvement(high, low, reps=200, seed=0)
    assert better == {"point": 1.0, "low": 1.0, "high": 1.0}
    assert probability_of_improvement(low, high, reps=200, seed=0)["point"] == 0.0
    assert probability_of_improvement(low, low, reps=200, seed=0)["point"] == 0.5
    # Half the pairs above on one task, all on the other: (0.5 + 1) / 2.
    x = np.array([[1.0, 5.0], [3.0, 6.0]])
    y = np.array([[2.0, 1.0], [2.0, 2.0]])
    assert probability_of_improvement(x, y, reps=200, seed=0)["point"] == pytest.approx(0.75)


def test_the_pairwise_count_is_rliables_probability_of_improvement() -> None:
    from rliable import metrics

    rng = np.random.default_rng(0)
    for m, n in ((5, 5), (3, 7), (1, 4)):
        # Rounded to one decimal, so many scores tie within and across learners.
        x = np.round(rng.normal(size=(m, 3)), 1)
        y = np.round(rng.normal(size=(n, 3)), 1)
        y[:, 0] = np.round(rng.choice(x[:, 0], size=n), 1)  # ties across on task 0
        expected = metrics.probability_of_improvement(x, y)
        assert mann_whitney_improvement(x, y) == pytest.approx(expected, abs=1e-12)
    same = np.round(rng.normal(size=(4, 2)), 1)
    assert mann_whitney_improvement(same, same) == metrics.probability_of_improvement(same, same)


def test_normalisation() -> None:
    assert normalise(0.3, 0.1, 0.5) == pytest.approx(0.5)
    assert normalise(0.1, 0.1, 0.5) == 0.0 and normalise(0.5, 0.1, 0.5) == 1.0
    assert normalise(0.0, 0.1, 0.5) == pytest.approx(-0.25)  # below random is negative
    assert normalise(4.0, 10.0, 0.0) == pytest.approx(0.6)  # lower is better works too
    with pytest.raises(SeqilError, match="cannot be normalised"):
        normalise(0.3, 0.2, 0.2)


# ---------------------------------------------------------------------- the whole report
RAW = {  # task -> learner -> score per seed
    "descramble": {"bc": [0.40, 0.42, 0.44], "gail": [0.20, 0.25, 0.30],
                   "bc_gail": [0.45, 0.47, 0.50]},
    "ner": {"bc": [0.05, 0.06, 0.04], "gail": [0.01, 0.02, 0.00],
            "bc_gail": [0.06, 0.07, 0.05]},
}  # fmt: skip
ANCHORS = {  # random 0.1 / oracle 0.9 on descramble; on NER BC never beats the trivial policy
    "descramble": {"random": 0.1, "oracle": 0.9, "trivial": ("source order copied", 0.15)},
    "ner": {"random": 0.02, "oracle": 0.82, "trivial": ("all-O (majority tag)", 0.10)},
}
METRIC = {"descramble": "token_kendall_tau", "ner": "span_f1"}


def fake_study(tmp_path: Path, skip: set[str] = frozenset()):
    config = parse_study(
        {"output_dir": str(tmp_path), "tasks": {"descramble": None, "ner": None},
         "learners": ["bc", "gail", "bc_gail"], "seeds": [0, 1, 2], "bootstrap_reps": 300,
         "improvement_reps": 200, "profile_reps": 100},
    )  # fmt: skip
    cells = plan(config, check=False)
    for cell in cells:
        if cell.name in skip:
            continue
        value = RAW[cell.task.name][cell.learner.name][cell.seed]
        cell.directory.mkdir(parents=True)
        score = {
            "settings": cell.settings(), "metric": METRIC[cell.task.name], "score": value,
            "test_metrics": {METRIC[cell.task.name]: value, "exact_match": 0.0},
            "errors": {"tf_error": 0.3, "fr_error": 0.4 + 0.01 * cell.seed,
                       "error_gap": 0.1 + 0.01 * cell.seed},
            "train_steps": 10, "tokenizer_digest": "abc",
        }  # fmt: skip
        (cell.directory / SCORE_FILE).write_text(json.dumps(score), encoding="utf-8")
    anchors = {
        task: {"random": {METRIC[task]: a["random"]}, "oracle": {METRIC[task]: a["oracle"]},
               "trivial": {"name": a["trivial"][0], "metrics": {METRIC[task]: a["trivial"][1]}},
               "examples": 50, "run": "r", "signature": {"tokenizer_digest": "abc"}}
        for task, a in ANCHORS.items()
    }  # fmt: skip
    return config, cells, anchors


def norm(task: str, learner: str) -> np.ndarray:
    a = ANCHORS[task]
    return (np.array(RAW[task][learner]) - a["random"]) / (a["oracle"] - a["random"])


def test_report_on_synthetic_scores(tmp_path: Path) -> None:
    config, cells, anchors = fake_study(tmp_path)
    report = build_report(config, cells, anchors)
    assert report["format"] == "seqil.study_report" and report["version"] == 1
    assert report["cells"] == {"total": 18, "finished": 18, "failed": 0, "not_run": 0,
                               "stale": []}  # fmt: skip
    (condition,) = report["conditions"]
    descramble, ner = condition["tasks"]
    rows = {row["name"]: row for row in descramble["learners"]}
    assert rows["gail"]["normalised"] == pytest.approx(list(norm("descramble", "gail")))
    assert rows["bc"]["raw_mean"] == pytest.approx(0.42)
    assert rows["bc"]["stats"]["mean"]["point"] == pytest.approx(norm("descramble", "bc").mean())
    # BC has learnt descrambling, not NER (never above all-O there).
    assert descramble["bc_check"]["learnt"] is True
    assert ner["bc_check"]["learnt"] is False
    assert ner["bc_check"]["floor_policy"] == "all-O (majority tag)"
    gap = descramble["bc_check"]["gap"]
    assert gap["mean"] == pytest.approx(0.11) and gap["beyond_noise"] is True
    # The aggregate equals rliable on the same [seeds, tasks] matrix.
    aggregate = {row["name"]: row for row in condition["aggregate"]["learners"]}
    matrix = np.stack([norm("descramble", "gail"), norm("ner", "gail")], axis=1)
    assert aggregate["gail"]["stats"]["iqm"]["point"] == pytest.approx(
        rl_metrics.aggregate_iqm(matrix)
    )
    assert aggregate["gail"]["stats"]["optimality_gap"]["point"] == pytest.approx(
        rl_metrics.aggregate_optimality_gap(matrix)
    )
    assert aggregate["gail"]["stats"]["median"]["point"] == pytest.approx(
        np.median(matrix.mean(axis=0))
    )
    pairs = {(p["x"], p["y"]): p for p in condition["improvement"]}
    assert list(pairs) == [("bc_gail", "gail"), ("gail", "bc"), ("bc_gail", "bc")]
    assert pairs["bc_gail", "gail"]["point"] == 1.0  # every bc_gail run above every gail run
    assert pairs["gail", "bc"]["point"] == 0.0
    profiles = condition["profiles"]
    assert profiles["tau"][0] <= 0 and profiles["tau"][-1] >= 1
    assert profiles["learners"]["bc"]["profile"][0] == 1.0  # every run above the lowest τ
    text = to_markdown(report)
    assert "| descramble | token_kendall_tau | 0.1 |" in text
    assert "**NO**: comparisons on this task say little" in text
    assert "| bc_gail | gail | 1.000 [1.000, 1.000] | bc_X over X |" in text


def test_few_seed_statistics_say_what_they_are(tmp_path: Path) -> None:
    """3 seeds: the t interval over seeds is printed beside the bootstrap (which covers
    about 76 % there), and an IQM of 3 runs is labelled the mean it is."""
    from scipy import stats

    from seqil.study.report import t_interval

    config, cells, anchors = fake_study(tmp_path)
    report = build_report(config, cells, anchors)
    (condition,) = report["conditions"]
    rows = {row["name"]: row for row in condition["tasks"][0]["learners"]}
    values = norm("descramble", "gail")
    half = stats.t.ppf(0.975, 2) * values.std(ddof=1) / np.sqrt(3)  # 0.975: two-sided 95 %
    low, high = rows["gail"]["t_interval"]
    assert (low, high) == pytest.approx((values.mean() - half, values.mean() + half))
    assert high - low == pytest.approx(2 * 4.303 * values.std(ddof=1) / np.sqrt(3), rel=1e-3)
    # Over the seeds, not a collapsed axis: the bootstrap interval has width too.
    boot = rows["gail"]["stats"]["mean"]
    assert boot["high"] - boot["low"] > 0 and (high - low) > (boot["high"] - boot["low"])
    aggregate = {row["name"]: row for row in condition["aggregate"]["learners"]}
    per_seed = np.stack([norm("descramble", "gail"), norm("ner", "gail")], axis=1).mean(axis=1)
    assert aggregate["gail"]["t_interval"] == pytest.approx(t_interval(per_seed))
    text = to_markdown(report)
    assert f"· t [{low:.3f}, {high:.3f}]" in text
    assert "= mean (3 runs < 4: nothing to trim)" in text
    assert t_interval([1.0]) is None


def test_bc_has_learnt_only_if_every_seed_clears_the_floor() -> None:
    """The minimum over seeds, not the mean: one seed at or under the trivial policy fails
    the check even when the mean clears it."""
    from seqil.study.report import _bc_check

    anchors = {"trivial": {"name": "all-O", "normalised": 0.10}}
    one_bad_seed = {"normalised": [0.40, 0.45, 0.08], "error_gaps": []}
    assert np.mean(one_bad_seed["normalised"]) > 0.10
    check = _bc_check(one_bad_seed, anchors, margin=0.05)
    assert check["learnt"] is False and check["min_normalised"] == pytest.approx(0.08)
    assert _bc_check({"normalised": [0.40, 0.45, 0.12], "error_gaps": []}, anchors, 0.05)["learnt"]


def test_every_bc_x_is_also_compared_with_the_bc_cr_control() -> None:
    from seqil.study.report import _pairs

    pairs = _pairs(["bc", "cr", "bc_cr", "gail", "bc_gail", "bc_red"])
    assert ("bc_gail", "bc_cr", "bc_X over bc_cr") in pairs
    assert ("bc_red", "bc_cr", "bc_X over bc_cr") in pairs
    assert not any(x == "bc_cr" and y == "bc_cr" for x, y, _ in pairs)
    assert ("bc_gail", "gail", "bc_X over X") in pairs and ("gail", "bc", "X over bc") in pairs
    assert not any(y == "bc_cr" for _, y, _ in _pairs(["bc", "gail", "bc_gail"]))
    # The equal-steps control: every learner but bc over bc_continued, which is no bc_X.
    pairs = _pairs(["bc", "bc_continued", "gail", "bc_gail"])
    over = [x for x, y, _ in pairs if y == "bc_continued"]
    assert over == ["gail", "bc_gail"]
    assert ("bc_continued", "bc", "X over bc") in pairs
    assert not any(x == "bc_continued" and kind == "bc_X over X" for x, _, kind in pairs)


def test_a_learner_missing_a_task_is_left_out_of_the_aggregate(tmp_path: Path) -> None:
    skip = {f"ner/gail/seed-{s}" for s in range(3)} | {"descramble/bc/seed-2"}
    config, cells, anchors = fake_study(tmp_path, skip=skip)
    report = build_report(config, cells, anchors)
    (condition,) = report["conditions"]
    assert condition["aggregate"]["excluded"] == {"gail": "no finished cell on ner"}
    aggregate = {row["name"]: row for row in condition["aggregate"]["learners"]}
    assert aggregate["bc"]["seeds"] == [0, 1]  # seed 2 is not finished on every task
    assert [p["x"] for p in condition["improvement"]] == ["bc_gail"]
    assert report["cells"]["not_run"] == 4


def test_figures_are_written(tmp_path: Path) -> None:
    config, cells, anchors = fake_study(tmp_path / "study")
    report = build_report(config, cells, anchors)
    written = write_figures(report, tmp_path)
    assert written == {"1.0": {"aggregates": "aggregates.png", "profiles": "profiles.png",
                               "improvement": "improvement.png"}}  # fmt: skip
    for name in written["1.0"].values():
        data = (tmp_path / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000


def test_the_strongest_floor_gates_and_an_unlearnt_task_ranks_nothing(tmp_path: Path) -> None:
    """BC above the trivial policy is not enough: descrambling's BC (0.40–0.44) is below a
    position sort at 0.45 at every seed, so descrambling ranks nothing and the aggregate is
    over the learnt tasks alone; NER's BC is above its lookup tagger (0.01) beyond noise
    but still fails the trivial check, so neither task is ranked."""
    from seqil.study.report import _bc_check

    config, cells, anchors = fake_study(tmp_path)
    anchors["descramble"]["strongest"] = {"name": "position sort", "metrics":
                                          {"token_kendall_tau": 0.45}}  # fmt: skip
    anchors["ner"]["strongest"] = {"name": "lookup tagger", "metrics": {"span_f1": 0.01}}
    report = build_report(config, cells, anchors)
    (condition,) = report["conditions"]
    descramble, ner = condition["tasks"]
    check = descramble["bc_check"]
    assert check["learnt"] is False and check["strongest"]["beyond_noise"] is False
    assert check["strongest"]["difference"] == pytest.approx(0.42 - 0.45)
    low, high = check["strongest"]["low"], check["strongest"]["high"]
    assert low < -0.03 < 0 < high  # the paired t interval over 3 seeds: 0 inside it
    assert ner["bc_check"]["strongest"]["beyond_noise"] is True  # 0.04–0.06 vs 0.01
    assert descramble["anchors"]["strongest"]["score"] == 0.45
    assert condition["aggregate"]["learners"] == []  # no task is learnt: nothing ranked
    text = to_markdown(report)
    assert "BC has not learnt descramble: no learner comparison" in text
    assert text.index("strongest floor (BC's gate)") < text.index("trivial policy")
    # The paired rule on its own: three seeds all above the floor, beyond noise.
    bc = {"raw": [0.50, 0.52, 0.55], "normalised": [0.5, 0.52, 0.55], "error_gaps": []}
    floors = {"trivial": None, "strongest": {"name": "s", "score": 0.45}}
    assert _bc_check(bc, floors, margin=0.05)["learnt"] is True
    # A study that ranks anyway (a smoke run of the harness) keeps both tasks.
    ranked = parse_study({"output_dir": str(tmp_path), "tasks": {"descramble": None, "ner": None},
                          "learners": ["bc", "gail", "bc_gail"], "seeds": [0, 1, 2],
                          "bootstrap_reps": 300, "improvement_reps": 200, "profile_reps": 100,
                          "rank_unlearnt": True})  # fmt: skip
    (kept,) = build_report(ranked, cells, anchors)["conditions"]
    assert kept["aggregate"]["learners"]
