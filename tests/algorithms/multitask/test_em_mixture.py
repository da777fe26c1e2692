"""em_mixture: the EM arithmetic against brute force, EM on a toy mixture of two
deterministic experts (exact and generalised M-steps), and small real seq2seq runs."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest
import torch

from seqil.algorithms.multitask.em_mixture import (
    EMResult,
    e_step,
    kmeans_responsibilities,
    m_step_priors,
    run_em,
    weighted_log_likelihoods,
)
from seqil.cli.main import main
from seqil.errors import SeqilError
from seqil.metrics.clustering import cluster_agreement, cluster_origins

REPO = Path(__file__).resolve().parents[3]
POOL = str(REPO / "tasks" / "multitask" / "families" / "pool_smoke.yaml")


# ---------------------------------------------------------------------- the arithmetic
def test_e_step_equals_bayes_rule_and_rows_sum_to_one():
    generator = torch.Generator().manual_seed(0)
    log_lik = -20 * torch.rand(6, 3, generator=generator, dtype=torch.float64)
    priors = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
    z, total = e_step(log_lik, priors.log())
    for i in range(6):
        joint = [float(priors[j]) * math.exp(float(log_lik[i, j])) for j in range(3)]
        for j in range(3):
            assert float(z[i, j]) == pytest.approx(joint[j] / sum(joint), rel=1e-12)
    assert torch.allclose(z.sum(1), torch.ones(6, dtype=torch.float64))
    brute = sum(math.log(sum(float(priors[j]) * math.exp(float(log_lik[i, j])) for j in range(3)))
                for i in range(6))  # fmt: skip
    assert total == pytest.approx(float(brute), rel=1e-12)


def test_e_step_is_stable_in_log_space():
    z, total = e_step(torch.tensor([[-5000.0, -5001.0]]), torch.log(torch.tensor([0.5, 0.5])))
    assert float(z[0, 0]) == pytest.approx(1 / (1 + math.exp(-1)))
    assert math.isfinite(total)


def test_priors_and_weighted_likelihoods():
    z = torch.tensor([[1.0, 0.0], [0.25, 0.75], [0.5, 0.5]])
    assert m_step_priors(z).tolist() == pytest.approx([1.75 / 3, 1.25 / 3])
    ll = torch.tensor([[-1.0, -2.0], [-3.0, -4.0], [-5.0, -6.0]])
    assert weighted_log_likelihoods(z, ll).tolist() == pytest.approx(
        [-1 - 0.75 - 2.5, 0 - 3.0 - 3.0]
    )


def test_agreement_against_sklearn_and_majorities():
    from sklearn.metrics import adjusted_rand_score

    assign, origin = [0, 0, 1, 1, 1], ["a", "a", "b", "b", "a"]
    scores = cluster_agreement(assign, origin)
    assert scores["purity"] == pytest.approx(4 / 5)
    assert scores["adjusted_rand"] == pytest.approx(adjusted_rand_score(origin, assign))
    assert cluster_origins(assign, origin, 3) == ["a", "b", ""]
    assert cluster_agreement([1, 1, 0, 0], ["x", "x", "y", "y"]) == {
        "purity": 1.0, "adjusted_rand": 1.0,
    }  # fmt: skip
    with pytest.raises(SeqilError, match="origins"):
        cluster_agreement([0], ["a", "b"])


def test_result_validates_itself():
    with pytest.raises(SeqilError, match="sum to 1"):
        EMResult(torch.tensor([[0.5, 0.2]]), torch.tensor([0.5, 0.5]), (0.0,), ((True, True),),
                 False)  # fmt: skip


def test_kmeans_separates_two_vocabularies():
    sources = [f"cat dog bird {i}" for i in range(6)] + [f"stock bond rate {i}" for i in range(6)]
    z = kmeans_responsibilities(sources, 2, dims=5, seed=0)
    labels = z.argmax(1).tolist()
    assert cluster_agreement(labels, ["pets"] * 6 + ["money"] * 6)["adjusted_rand"] == 1.0
    assert torch.equal(z.sum(1), torch.ones(12, dtype=torch.float64))


# ---------------------------------------------------------------------- the toy mixture
class TabularMixture:
    """K tabular policies π_j(a | s) over S states and A actions; demonstrations are
    sequences of (state, action). ``noise`` > 0 makes the M-step generalised: the exact
    weighted-count solution mixed with a random policy."""

    def __init__(self, demos, k, states, actions, noise=0.0, seed=0):
        self.demos, self.k, self.S, self.A, self.noise = demos, k, states, actions, noise
        self.generator = torch.Generator().manual_seed(seed)
        self.tables = torch.full((k, states, actions), 1.0 / actions, dtype=torch.float64)
        self._saved = None

    def fit(self, z):
        counts = torch.zeros(self.k, self.S, self.A, dtype=torch.float64)
        for i, demo in enumerate(self.demos):
            for s, a in demo:
                counts[:, s, a] += z[i].double()
        exact = counts / counts.sum(-1, keepdim=True).clamp(min=1e-300)
        exact = torch.where(counts.sum(-1, keepdim=True) > 0, exact, self.tables)
        if self.noise:
            random = torch.rand(exact.shape, generator=self.generator, dtype=torch.float64)
            random = random / random.sum(-1, keepdim=True)
            exact = (1 - self.noise) * exact + self.noise * random
        self.tables = exact

    def log_likelihoods(self):
        out = torch.zeros(len(self.demos), self.k, dtype=torch.float64)
        for i, demo in enumerate(self.demos):
            for s, a in demo:
                out[i] += self.tables[:, s, a].log()
        return out

    def snapshot(self):
        self._saved = self.tables.clone()

    def revert(self, cluster):
        self.tables[cluster] = self._saved[cluster]


def two_experts(n=40, length=6, states=5, seed=0):
    """Demonstrations of expert 0 (a = s mod 3) and expert 1 (a = (s + 1) mod 3)."""
    generator = torch.Generator().manual_seed(seed)
    demos, origin = [], []
    for i in range(n):
        expert = i % 2
        visited = torch.randint(states, (length,), generator=generator).tolist()
        demos.append([(s, (s + expert) % 3) for s in visited])
        origin.append(f"expert{expert}")
    return demos, origin


def random_responsibilities(n, k, seed):
    generator = torch.Generator().manual_seed(seed)
    return torch.softmax(torch.randn(n, k, generator=generator, dtype=torch.float64), dim=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_em_recovers_the_partition_and_never_falls(seed):
    demos, origin = two_experts(seed=seed)
    model = TabularMixture(demos, 2, 5, 3)
    result = run_em(model, random_responsibilities(len(demos), 2, seed), iterations=30,
                    tolerance=0.0, check=False)  # fmt: skip
    history = result.log_likelihoods
    assert all(b >= a - 1e-9 * abs(a) for a, b in itertools.pairwise(history))
    assert result.falls == [] or max(-f for f in result.falls) < 1e-9 * abs(history[0])
    labels = result.responsibilities.argmax(1).tolist()
    assert cluster_agreement(labels, origin)["adjusted_rand"] == 1.0
    assert result.priors.tolist() == pytest.approx([0.5, 0.5], abs=1e-6)
    assert history[-1] == pytest.approx(len(demos) * math.log(0.5), abs=1e-4)  # π exact


def test_generalised_em_falls_without_the_check_and_never_with_it():
    demos, _ = two_experts(seed=3)
    z0 = random_responsibilities(len(demos), 2, 3)
    loose = run_em(TabularMixture(demos, 2, 5, 3, noise=0.6, seed=1), z0, 25, check=False)
    assert loose.falls, "a noisy M-step should lower L somewhere (else this test tests nothing)"
    checked = run_em(TabularMixture(demos, 2, 5, 3, noise=0.6, seed=1), z0, 25, check=True)
    history = checked.log_likelihoods
    assert all(b >= a - 1e-9 * abs(a) for a, b in itertools.pairwise(history))
    assert not all(all(row) for row in checked.kept), "some noisy M-step was refused"


def test_em_stops_at_the_tolerance():
    demos, _ = two_experts(seed=4)
    result = run_em(TabularMixture(demos, 2, 5, 3), random_responsibilities(len(demos), 2, 4),
                    iterations=100, tolerance=1e-6, check=False)  # fmt: skip
    assert result.converged and len(result.log_likelihoods) < 100
    a, b = result.log_likelihoods[-2:]
    assert abs(b - a) / len(demos) < 1e-6


# ---------------------------------------------------------------------- seq2seq runs
COMMON = ["--family", POOL, "--max-train-examples", "40", "--max-eval-examples", "10",
          "--d-model", "32", "--per-device-train-batch-size", "8", "--report-to", "none",
          "--init-steps", "6", "--m-step-steps", "4", "--seed", "0"]  # fmt: skip


@pytest.fixture(scope="module")
def em_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("em") / "run"
    flags = ["--init", "perturbed_bc", "--em-iterations", "3", "--tolerance", "0"]
    assert main(["train", "--algo", "em_mixture", *COMMON, *flags, "--output-dir", str(out)]) == 0
    return out


def test_em_run_folder_holds_clusters_priors_and_responsibilities(em_run: Path):
    mixture = json.loads((em_run / "mixture.json").read_text())
    assert mixture["format"] == 1 and mixture["clusters"] == 2 and mixture["init"] == "perturbed_bc"
    assert sum(mixture["priors"]) == pytest.approx(1.0)
    history = mixture["log_likelihoods"]
    assert len(history) == 3
    assert all(b >= a - 1e-6 * abs(a) for a, b in itertools.pairwise(history))  # the GEM check
    rows = json.loads((em_run / "responsibilities.json").read_text())["rows"]
    assert len(rows) == 80  # 40 per expert
    assert all(sum(r["z"]) == pytest.approx(1.0) for r in rows)
    assert {r["origin"] for r in rows} == {"persons", "locations"}
    metrics = json.loads((em_run / "metrics.json").read_text())
    # 6 BC steps, 2 × 4 perturbed-copy steps, 3 iterations × 2 clusters × 4 steps.
    assert metrics["train_steps"] == 6 + 2 * 4 + 3 * 2 * 4
    assert metrics["routed_to_0"] + metrics["routed_to_1"] == metrics["examples"] == 20
    assert 0 <= metrics["train_purity"] <= 1 and "persons/span_f1" in metrics
    for j in range(2):
        cluster = em_run / "clusters" / f"cluster-{j}"
        assert (cluster / "model.safetensors").is_file()
        assert json.loads((cluster / "metrics.json").read_text())["prior"] == pytest.approx(
            mixture["priors"][j]
        )


def test_em_resumes_from_its_saved_iteration(em_run: Path, tmp_path: Path):
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(em_run, out)
    (out / "metrics.json").unlink()
    state = json.loads((out / "em" / "state.json").read_text())
    assert state["iteration"] == 3
    assert main(["train", "--algo", "em_mixture", *COMMON, "--init", "perturbed_bc",
                 "--em-iterations", "4", "--tolerance", "0", "--output-dir", str(out),
                 "--resume"]) == 0  # fmt: skip
    mixture = json.loads((out / "mixture.json").read_text())
    before = json.loads((em_run / "mixture.json").read_text())["log_likelihoods"]
    assert mixture["log_likelihoods"][:3] == pytest.approx(before)
    assert len(mixture["log_likelihoods"]) == 4
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_steps"] == 6 + 2 * 4 + 4 * 2 * 4


def test_em_config_refuses_bad_values(tmp_path: Path, capsys):
    for flags, message in ((["--clusters", "1"], "clusters must be >= 2"),
                           (["--init", "random"], "init must be one of"),
                           (["--m-step-steps", "0"], "m_step_steps must be >= 1")):  # fmt: skip
        code = main(["train", "--algo", "em_mixture", *COMMON, *flags,
                     "--output-dir", str(tmp_path / "x")])  # fmt: skip
        assert code != 0 and message in capsys.readouterr().err
        assert not (tmp_path / "x").exists()


def test_seqil_evaluate_routes_the_mixture(em_run: Path, tmp_path: Path):
    out = tmp_path / "eval"
    assert main(["evaluate", "--model", str(em_run), "--split", "test", "--max-examples", "6",
                 "--output", str(out)]) == 0  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    block = report["mixture"]
    assert block["clusters"] == 2 and sum(block["routed"]) == report["examples"] == 12
    assert set(block["per_origin"]) == {"persons", "locations"}
    assert all(row["examples"] == 6 for row in block["per_origin"].values())
    records = [json.loads(line) for line in (out / "predictions.jsonl").open()]
    assert {r["cluster"] for r in records} <= {0, 1}
    # Each routed prediction is its cluster's own greedy output: evaluate that cluster alone.
    for j in range(2):
        alone = tmp_path / f"alone{j}"
        cluster = str(em_run / "clusters" / f"cluster-{j}")
        flags = ["--split", "test", "--max-examples", "6", "--output", str(alone)]
        assert main(["evaluate", "--model", cluster, *flags]) == 0
        own = [json.loads(line) for line in (alone / "predictions.jsonl").open()]
        for mine, theirs in zip(records, own, strict=True):
            assert mine["source"] == theirs["source"]
            if mine["cluster"] == j:
                assert mine["prediction"] == theirs["prediction"]
