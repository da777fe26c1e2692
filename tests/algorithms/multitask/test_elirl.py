"""elirl: each task's MaxEnt fit and Hessian, and small real runs of the lifelong sequence
and its comparisons on the embedded NER sample (three entity-type tasks) and, in the
sampled form, on two descrambling tasks of the embedded sentences."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from seqil.algorithms.multitask import elirl
from seqil.cli.main import main
from seqil.mdp.lifelong import LatticeData, task_coordinates
from seqil.models import lattice as crf

REPO = Path(__file__).resolve().parents[3]
FAMILY = str(REPO / "tasks" / "multitask" / "families" / "lifelong_smoke.yaml")
K, D = 4, 3


def toy(rows: int = 6, steps: int = 4, seed: int = 0) -> LatticeData:
    g = torch.Generator().manual_seed(seed)
    own = torch.tensor([True, True, False, True])
    allowed_tags = torch.nonzero(own).flatten()
    tags = allowed_tags[torch.randint(len(allowed_tags), (rows, steps), generator=g)]
    lengths = torch.randint(1, steps + 1, (rows,), generator=g)
    allowed = own.view(1, 1, K).expand(rows, steps, K).clone()
    return LatticeData(torch.randn(rows, steps, D, generator=g), lengths, tags, allowed)


def test_the_fit_is_a_stationary_point_and_leaves_other_tags_alone():
    data = toy()
    mine = task_coordinates(data.allowed[0, 0], D)
    theta, used = elirl.fit_reward(data, K, None, mine, ridge=0.1, steps=200)
    assert 1 <= used <= 200
    theta = theta.clone().requires_grad_(True)
    nll = crf.linear_crf_nll(theta, data.states, data.tags, data.lengths, K, data.allowed)
    objective = nll + 0.05 * ((theta * mine.float()) ** 2).sum()
    (grad,) = torch.autograd.grad(objective, theta)
    assert float(grad.abs().max()) < 1e-4  # convex: stationary means optimal
    assert torch.all(theta.detach()[~mine] == 0)


def test_the_hessian_in_chunks_is_the_whole_hessian():
    data = toy(rows=7)
    theta = torch.randn(crf.linear_crf_size(D, K), generator=torch.Generator().manual_seed(5))
    whole = crf.linear_crf_hessian(theta.double(), data.states.double(), data.tags,
                                   data.lengths, K, data.allowed)  # fmt: skip
    chunked = elirl.hessian_of(theta, data, K, None, chunk=3)
    assert torch.allclose(chunked, whole, atol=1e-10)
    assert float(torch.linalg.eigvalsh(chunked).min()) > -1e-9  # a covariance: PSD


# ---------------------------------------------------------------------- real runs
COMMON = ["--family", FAMILY, "--max-train-examples", "30", "--max-eval-examples", "20",
          "--d-model", "16", "--per-device-train-batch-size", "8", "--report-to", "none",
          "--encoder-steps", "4", "--irl-steps", "15", "--hessian-examples", "16",
          "--task-order", "family", "--seed", "0"]  # fmt: skip


def _train(out: Path, *flags: str) -> dict:
    assert main(["train", "--algo", "elirl", *COMMON, *flags, "--output-dir", str(out)]) == 0
    return json.loads((out / "lifelong.json").read_text())


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("elirl")
    out = {"elirl": root / "elirl"}
    _train(out["elirl"], "--basis-size", "2", "--sparsity", "0.01", "--reverse-transfer", "true")
    for method in ("independent", "sequential", "joint"):
        out[method] = root / method
        _train(out[method], "--method", method)
    out["exact"] = root / "exact"  # a basis wider than the tasks, no sparsity: L s^(t) = θ^(t)
    _train(out["exact"], "--basis-size", "4", "--sparsity", "0")
    return out


def test_the_run_records_the_results_matrix_and_transfer(runs):
    record = json.loads((runs["elirl"] / "lifelong.json").read_text())
    assert record["order"] == ["person", "location", "person_location"]
    results = record["results"]
    assert len(results) == 3 and all(len(r) == 3 for r in results)
    assert results[0][2] is None and all(v is not None for v in results[1] + results[2])
    for row in results:
        assert all(v is None or 0 <= v <= 1 for v in row)
    assert record["average_after"][-1] == pytest.approx(sum(results[2]) / 3)
    assert record["bwt"] == pytest.approx(((results[2][0] - results[0][0])
                                           + (results[2][1] - results[1][1])) / 2)  # fmt: skip
    metrics = json.loads((runs["elirl"] / "metrics.json").read_text())
    assert metrics["train_steps"] == 4 + metrics["lbfgs_iterations"]
    saved = json.loads((runs["elirl"] / "elirl" / "state.json").read_text())
    assert saved["seen"] == 3 and saved["basis_tasks"] == record["order"]


def test_independent_fits_never_forget_and_sequential_starts_as_they_do(runs):
    independent = json.loads((runs["independent"] / "lifelong.json").read_text())
    assert independent["bwt"] == 0.0
    sequential = json.loads((runs["sequential"] / "lifelong.json").read_text())
    assert sequential["results"][0][0] == independent["results"][0][0]  # one fit from zero
    joint = json.loads((runs["joint"] / "lifelong.json").read_text())
    assert joint["results"][0][0] == independent["results"][0][0]


def test_an_exact_basis_reproduces_the_independent_fits(runs):
    exact = json.loads((runs["exact"] / "lifelong.json").read_text())
    independent = json.loads((runs["independent"] / "lifelong.json").read_text())
    assert exact["results"] == independent["results"]  # FWT's mean code is the mean θ too


def test_an_interrupted_sequence_resumes_at_its_next_task(runs, tmp_path, monkeypatch):
    out = tmp_path / "resumed"
    flags = ["--basis-size", "2", "--sparsity", "0.01", "--reverse-transfer", "true"]
    real = elirl.learn_task
    calls = []

    def crash_on_the_third(config, tasks, state, name):
        calls.append(name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        real(config, tasks, state, name)

    monkeypatch.setattr(elirl, "learn_task", crash_on_the_third)
    # The CLI reports the interruption and exits non-zero; the first two tasks are saved.
    assert main(["train", "--algo", "elirl", *COMMON, *flags, "--output-dir", str(out)]) != 0
    assert json.loads((out / "elirl" / "state.json").read_text())["seen"] == 2
    monkeypatch.setattr(elirl, "learn_task", real)
    # Without --resume the partial run is refused, not overwritten.
    assert main(["train", "--algo", "elirl", *COMMON, *flags, "--output-dir", str(out)]) != 0
    resumed = _train(out, *flags, "--resume")
    uninterrupted = json.loads((runs["elirl"] / "lifelong.json").read_text())
    assert resumed["results"] == uninterrupted["results"]


def test_seqil_evaluate_decodes_every_task_as_training_scored_it(runs, tmp_path):
    out = tmp_path / "eval"
    assert main(["evaluate", "--model", str(runs["elirl"]), "--split", "validation",
                 "--max-examples", "20", "--output", str(out)]) == 0  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    record = json.loads((runs["elirl"] / "lifelong.json").read_text())
    for j, name in enumerate(record["order"]):
        assert report["tasks"][name]["span_f1"] == pytest.approx(record["results"][-1][j])
    assert "Lifelong report" in (out / "report.md").read_text()


# ---------------------------------------------------------------------- the sampled form
def descramble_flags(folder: Path) -> list[str]:
    """COMMON with a family of two descrambling tasks of the embedded sentences (no lattice),
    written in ``folder``: ``long`` (the default sources) and ``short`` (at most 6 tokens)."""
    family = folder / "descramble.yaml"
    family.write_text(
        "name: d\ntasks:\n  - {name: long, task: descramble}\n"
        "  - {name: short, task: descramble, options: {max_source_length: 6}}\n"
    )
    return [f if f != FAMILY else str(family) for f in COMMON]


@pytest.fixture(scope="module")
def sampled_runs(tmp_path_factory) -> dict[str, Path]:
    """Two descrambling tasks of the embedded sentences (no lattice): independent fits, and
    ELIRL with a basis wider than the tasks and no sparsity."""
    root = tmp_path_factory.mktemp("elirl_sampled")
    flags = descramble_flags(root)
    flags += ["--metric", "token_kendall_tau", "--candidates", "4"]
    out = {}
    for name, extra in (("independent", ["--method", "independent"]),
                        ("exact", ["--basis-size", "3", "--sparsity", "0"])):  # fmt: skip
        out[name] = root / name
        code = main(["train", "--algo", "elirl", *flags, *extra, "--output-dir", str(out[name])])
        assert code == 0
    return out


def test_the_sampled_form_runs_the_sequence_on_descrambling(sampled_runs):
    record = json.loads((sampled_runs["exact"] / "lifelong.json").read_text())
    assert record["form"] == "sampled" and record["candidates"] == 4
    # How far the fixed proposal carries each fit: a mean ESS over k + 1 = 5 weights.
    assert set(record["effective_samples"]) == {"long", "short"}
    assert all(1.0 <= e <= 5.0 for e in record["effective_samples"].values())
    assert record["metric"] == "token_kendall_tau" and record["order"] == ["long", "short"]
    assert all(-1 <= v <= 1 for row in record["results"] for v in row if v is not None)
    # b_j, the zero reward's decode, is the frozen policy's greedy output: a real score.
    assert all(-1 <= b <= 1 for b in record["baseline"])
    independent = json.loads((sampled_runs["independent"] / "lifelong.json").read_text())
    assert independent["bwt"] == 0.0
    # L s^(t) = θ^(t) when the basis is wider than the tasks and μ = 0 (the first k tasks'
    # θ are L's columns): the same decodes as the independent fits.
    for row, expected in zip(record["results"], independent["results"], strict=True):
        assert [v is None for v in row] == [v is None for v in expected]
        assert [v for v in row if v is not None] == pytest.approx(
            [v for v in expected if v is not None], abs=1e-9)  # fmt: skip
    saved = json.loads((sampled_runs["exact"] / "elirl" / "state.json").read_text())
    assert saved["basis_tasks"] == ["long", "short"]


def test_seqil_evaluate_redraws_the_candidates_training_scored(sampled_runs, tmp_path):
    out = tmp_path / "eval"
    assert main(["evaluate", "--model", str(sampled_runs["exact"]), "--split", "validation",
                 "--max-examples", "20", "--output", str(out)]) == 0  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    record = json.loads((sampled_runs["exact"] / "lifelong.json").read_text())
    assert report["form"] == "sampled"
    for j, name in enumerate(record["order"]):
        assert report["tasks"][name]["token_kendall_tau"] == pytest.approx(record["results"][-1][j])
    assert "highest reward" in (out / "report.md").read_text()


def test_policies_trained_on_each_final_reward_are_saved_and_scored(tmp_path):
    """--policy-steps: after the sequence each task's policy is the frozen policy trained by
    REINFORCE on its final reward, saved under policies/<task>/ and scored greedily."""
    from transformers import AutoModelForSeq2SeqLM

    flags = descramble_flags(tmp_path)
    out = tmp_path / "run"
    assert main(["train", "--algo", "elirl", *flags, "--metric", "token_kendall_tau",
                 "--candidates", "3", "--basis-size", "1", "--policy-steps", "3",
                 "--policy-samples", "2", "--output-dir", str(out)]) == 0  # fmt: skip
    record = json.loads((out / "lifelong.json").read_text())
    assert set(record["policies"]) == {"long", "short"}
    frozen = AutoModelForSeq2SeqLM.from_pretrained(out / "encoder")
    for trained in record["policies"].values():
        assert -1 <= trained["scores"]["token_kendall_tau"] <= 1
        policy = AutoModelForSeq2SeqLM.from_pretrained(out / trained["dir"])
        moved = [not torch.equal(a, b) for a, b in
                 zip(policy.parameters(), frozen.parameters(), strict=True)]  # fmt: skip
        assert any(moved)  # three Adam steps changed the copy, not the frozen policy
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["policy_steps"] == 6
    assert metrics["train_steps"] == 4 + metrics["lbfgs_iterations"] + 6


def test_token_rewards_sum_to_the_counts_return():
    """The policy's per-token reward θᵀ[φ(s_t, a_t); 1] sums, along an output, to the θᵀμ
    the fits and the candidate decode read."""
    from seqil.algorithms.multitask.elirl_policy import token_rewards
    from seqil.mdp.lifelong import counts_rows
    from seqil.models.features import StateFeatures
    from tests.conftest import tiny_descramble

    _, tok, encoded, net, actions = tiny_descramble(4)
    features = StateFeatures(net, tok.pad_token_id)
    data = counts_rows(net, features, actions, encoded, samples=2, max_length=8,
                       eos_id=tok.eos_token_id, pad_id=tok.pad_token_id, seed=1)  # fmt: skip
    theta = torch.randn(data.expert.shape[1], generator=torch.Generator().manual_seed(2))
    eos = tok.eos_token_id
    for r, source in enumerate(encoded["input_ids"]):
        output = list(data.outputs[r][1])  # sample 0
        tokens = torch.tensor([[*output, eos]])
        ids = torch.tensor([source])
        live = torch.ones_like(tokens, dtype=torch.bool)
        per_token = token_rewards(theta, features, ids, torch.ones_like(ids), tokens, live,
                                  tok.pad_token_id)  # fmt: skip
        assert float(per_token.sum()) == pytest.approx(float(data.samples[r, 0] @ theta),
                                                       abs=1e-3)  # fmt: skip


def test_the_sampled_form_names_the_metrics_it_can_score(tmp_path, capsys):
    flags = descramble_flags(tmp_path)
    code = main(["train", "--algo", "elirl", *flags, "--output-dir", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code != 0 and "metric must be one of" in err and "token_kendall_tau" in err


def test_elirl_config_refuses_bad_values(tmp_path, capsys):
    for flags, message in (
        (["--method", "ewc"], "method must be one of"),
        (["--basis-size", "0"], "basis_size must be >= 1"),
        (["--basis-ridge", "0"], "basis_ridge must be > 0"),
        (["--task-order", "person,location"], "task_order must name every"),
        (["--candidates", "0"], "candidates must be >= 1"),
        (["--policy-samples", "1"], "policy_samples must be >= 2"),
        (["--policy-steps", "2"], "policy_steps is for the sampled form"),
    ):
        code = main(["train", "--algo", "elirl", *COMMON, *flags,
                     "--output-dir", str(tmp_path / "x")])  # fmt: skip
        assert code != 0 and message in capsys.readouterr().err
