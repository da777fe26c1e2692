"""MaxEnt IRL (Ziebart et al. 2008): the NER lattice is the action mask's, the token rewards
sum to the CRF's R(y), the sampled estimator converges to the exact E_p[μ] as samples grow,
the exact reward update converges on a toy problem (feature matching, the expert's action
ranked first), refusals, and short runs of both estimators through the CLI."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest
import torch

from seqil.algorithms.irl.maxent_irl import (
    LatticeMaxEntReward,
    effective_sample_size,
    entropy_regularised,
    importance_log_weights,
    resolved_estimator,
    sampled_log_partition,
)
from seqil.algorithms.reward_learning.token_rl import REWARD_MODEL_FILE, PairBatch
from seqil.errors import SeqilError
from seqil.models import lattice as crf
from seqil.models.lattice import TagLattice

EOS, PAD = 1, 0
TAGS = (3, 4, 5)  # token ids of the lattice's three tags


def tiny_encoder(seed: int = 0, vocab: int = 12) -> torch.nn.Module:
    from seqil.models.t5 import build_default_model

    torch.manual_seed(seed)
    return build_default_model(vocab, pad_id=PAD, eos_id=EOS, d_model=16, d_ff=32,
                               num_layers=1, num_heads=2, d_kv=8).eval()  # fmt: skip


def batch(sources: list[list[int]], actions: list[list[int]], log_probs=None) -> PairBatch:
    width = max(len(s) for s in sources) + 1
    steps = max(len(a) for a in actions)
    ids = torch.full((len(sources), width), PAD)
    attn = torch.zeros_like(ids)
    acts = torch.full((len(actions), steps), PAD)
    mask = torch.zeros(len(actions), steps, dtype=torch.bool)
    for i, (src, act) in enumerate(zip(sources, actions, strict=True)):
        ids[i, : len(src) + 1] = torch.tensor([*src, EOS])
        attn[i, : len(src) + 1] = 1
        acts[i, : len(act)] = torch.tensor(act)
        mask[i, : len(act)] = True
    empty = torch.zeros(len(actions), steps + 1, 0)
    return PairBatch(ids, attn, acts, mask, empty, empty[:, :-1], log_probs)


def reward_model(lattice: TagLattice | None = None, seed: int = 0, lr: float = 0.05):
    torch.manual_seed(seed)
    model = LatticeMaxEntReward(
        tiny_encoder(seed), lattice or TagLattice(TAGS), 12, EOS, lr, entropy_weight=1.0
    )
    with torch.no_grad():  # non-zero potentials, so the by-hand sums test something
        for p in model.networks.parameters():
            p.normal_(0.0, 0.5)
    return model


# ---------------------------------------------------------------------- the NER lattice
def test_the_ner_lattice_allows_exactly_what_the_action_mask_allows() -> None:
    from seqil.tasks import get_task

    task = get_task("ner", iob2_constraints=True)
    tokenizer = task.build_tokenizer(task.load(split="train"))
    lattice = task.lattice(tokenizer)
    labels = task.label_names
    assert [tokenizer.convert_ids_to_tokens(i) for i in lattice.tag_ids] == labels
    source = tokenizer(" ".join(["word"] * 3), return_tensors="pt")["input_ids"]
    for tags in itertools.product(range(len(labels)), repeat=3):
        prefix = torch.tensor([[lattice.tag_ids[k] for k in tags]])
        mask_ok = all(
            bool(task.action_mask(source, prefix[:, :t], tokenizer)[0, lattice.tag_ids[tags[t]]])
            for t in range(3)
        )
        lattice_ok = bool(lattice.start_allowed[tags[0]]) and all(
            bool(lattice.pair_allowed[a, b]) for a, b in itertools.pairwise(tags)
        )
        assert mask_ok == lattice_ok, [labels[k] for k in tags]
    plain = get_task("ner")
    plain.load(split="train")  # the tag set is the data's
    assert plain.lattice(tokenizer).pair_allowed is None  # no constraints
    assert get_task("descramble").lattice(tokenizer) is None


# ---------------------------------------------------------------------- rewards by hand
def test_token_rewards_sum_to_the_crf_reward_and_eos_earns_the_end() -> None:
    model = reward_model()
    sources = [[5, 6, 7], [8]]
    tags = [[2, 0, 1], [1]]
    actions = [[TAGS[k] for k in row] + [EOS] for row in tags]
    pairs = batch(sources, actions)
    rewards = model.token_rewards(pairs)
    unary, transitions, start, end, lengths, _ = model.tagger.terms(pairs.input_ids,
                                                             pairs.attention_mask)  # fmt: skip
    p = model.tagger.potentials.requires_grad_(False)
    u = unary.detach()
    # Row 0 by hand: start + u, then transitions, then the end reward on EOS.
    want = [
        float(p.start[2] + u[0, 0, 2]),
        float(p.transitions[2, 0] + u[0, 1, 0]),
        float(p.transitions[0, 1] + u[0, 2, 1]),
        float(p.end[1]),
    ]
    assert rewards[0].tolist() == pytest.approx(want, abs=1e-5)
    assert rewards[1, :2].tolist() == pytest.approx([float(p.start[1] + u[1, 0, 1]),
                                                     float(p.end[1])], abs=1e-5)  # fmt: skip
    assert float(rewards[1, 2:].abs().sum()) == 0.0  # no pair there
    padded = torch.tensor([[2, 0, 1], [1, 0, 0]])
    total = crf.sequence_score(padded, u, transitions.detach(), start.detach(), end.detach(),
                               lengths)  # fmt: skip
    torch.testing.assert_close(rewards.sum(dim=1), total, atol=1e-5, rtol=0)
    # The policy's reward adds the entropy term −α log π.
    log_probs = -torch.rand(2, 4)
    pairs = batch(sources, actions, log_probs)
    got = model.rewards(pairs)
    torch.testing.assert_close(got, (rewards - log_probs) * pairs.mask, atol=1e-6, rtol=0)
    assert torch.equal(entropy_regularised(rewards, log_probs, 0.0), rewards)


# ---------------------------------------------------------------------- the estimators
def lattice_problem(seed: int):
    g = torch.Generator().manual_seed(seed)
    unary = torch.randn(1, 4, 3, generator=g, dtype=torch.float64)
    transitions = torch.randn(3, 3, generator=g, dtype=torch.float64)
    start = torch.randn(3, generator=g, dtype=torch.float64)
    end = torch.randn(3, generator=g, dtype=torch.float64)
    return unary, transitions, start, end, torch.tensor([4])


def test_the_sampled_estimator_approaches_the_exact_expectation_as_samples_grow() -> None:
    """E_p[μ] (here the node marginals) by self-normalised importance weights over samples
    of a uniform proposal: its error falls with the number of samples and is small at 4k."""
    unary, transitions, start, end, lengths = lattice_problem(0)
    exact, _ = crf.marginals(unary, transitions, start, end, lengths)
    exact_log_z = crf.log_partition(unary, transitions, start, end, lengths)
    g = torch.Generator().manual_seed(1)
    errors, log_z_errors = {}, {}
    for samples in (16, 256, 4096):
        err, zerr = [], []
        for _ in range(20):
            tags = torch.randint(0, 3, (samples, 4), generator=g)
            returns = crf.sequence_score(
                tags, unary.expand(samples, -1, -1), transitions, start, end,
                lengths.expand(samples),
            )  # fmt: skip
            log_q = torch.full((samples,), 4 * -math.log(3), dtype=torch.float64)
            log_w = importance_log_weights(returns, log_q, samples)
            weights = torch.softmax(log_w, dim=1)[0]
            counts = torch.nn.functional.one_hot(tags, 3).double()  # [M, T, K]
            estimate = (weights[:, None, None] * counts).sum(0)
            err.append(float((estimate - exact[0]).abs().max()))
            zerr.append(abs(float(sampled_log_partition(log_w)[0] - exact_log_z[0])))
        errors[samples], log_z_errors[samples] = sum(err) / 20, sum(zerr) / 20
    assert errors[16] > errors[256] > errors[4096] and errors[4096] < 0.03, errors
    assert log_z_errors[16] > log_z_errors[4096] and log_z_errors[4096] < 0.05, log_z_errors


def test_weights_that_are_not_all_finite_are_refused_and_ess_is_bounded() -> None:
    returns = torch.tensor([0.0, 1.0, 2.0, 3.0])
    log_q = torch.tensor([-1.0, float("-inf"), -1.0, -1.0])
    with pytest.raises(SeqilError, match="importance weights"):
        importance_log_weights(returns, log_q, 2)
    with pytest.raises(SeqilError, match="not k = 3 per source"):
        importance_log_weights(returns, torch.zeros(4), 3)
    log_w = importance_log_weights(returns, torch.zeros(4), 2)
    assert log_w.tolist() == [[0.0, 1.0], [2.0, 3.0]]
    ess = effective_sample_size(torch.tensor([[0.0, 0.0], [0.0, -100.0]]))
    assert ess.tolist() == pytest.approx([2.0, 1.0])
    assert float(sampled_log_partition(torch.zeros(1, 4))[0]) == pytest.approx(0.0)


def test_the_exact_update_matches_features_and_ranks_the_expert_first() -> None:
    """Toy problem: the expert tags word w with tag (w mod 3). Ascending the exact MaxEnt
    likelihood drives the feature-matching residual ‖μ_D − E_p[μ]‖ below a tolerance, and
    the recovered reward ranks the expert's tag first at the expert's states."""
    model = reward_model(lr=0.05)
    g = torch.Generator().manual_seed(0)
    sources = [torch.randint(3, 12, (int(n),), generator=g).tolist()
               for n in torch.randint(2, 6, (24,), generator=g)]  # fmt: skip
    actions = [[TAGS[w % 3] for w in src] + [EOS] for src in sources]
    expert = batch(sources, actions)
    first = model.update(expert, expert)["feature_residual"]
    for _ in range(400):
        stats = model.update(expert, expert)
    assert stats["feature_residual"] < 0.05 * first, (first, stats)
    terms = model.tagger.terms(expert.input_ids, expert.attention_mask)
    unary, transitions, start, end, lengths, _ = terms
    tags = torch.tensor([[w % 3 for w in src] + [0] * (5 - len(src)) for src in sources])
    # At the expert's state (t, previous expert tag) the expert's tag has the highest Q.
    values = crf.soft_values(unary.detach(), transitions.detach(), start.detach(),
                             end.detach(), lengths)  # fmt: skip
    right = total = 0
    for row, src in enumerate(sources):
        for t in range(len(src)):
            before = start.detach() if t == 0 else transitions.detach()[tags[row, t - 1]]
            q = before + unary.detach()[row, t] + values[row, t + 1]
            right += int(q.argmax()) == int(tags[row, t])
            total += 1
    assert right == total
    decoded = model.decode(expert.input_ids, expert.attention_mask)
    assert decoded == [row[:-1] for row in actions]


def test_exact_needs_a_lattice_and_options_are_checked() -> None:
    from seqil.algorithms.irl.maxent_irl import BCMaxEntIRLConfig, MaxEntIRLConfig
    from seqil.tasks import get_task

    config = MaxEntIRLConfig(output_dir="x", maxent_estimator="exact")
    with pytest.raises(SeqilError, match="needs a task whose outputs are a tag lattice"):
        resolved_estimator(config, get_task("descramble"), None)
    auto = MaxEntIRLConfig(output_dir="x")
    assert resolved_estimator(auto, get_task("descramble"), None) == "sampled"
    with pytest.raises(SeqilError, match="maxent_estimator must be one of"):
        MaxEntIRLConfig(output_dir="x", maxent_estimator="both")
    with pytest.raises(SeqilError, match="entropy_weight must be >= 0"):
        MaxEntIRLConfig(output_dir="x", entropy_weight=-1.0)
    with pytest.raises(SeqilError, match="bc_steps"):
        BCMaxEntIRLConfig(output_dir="x", bc_steps=0)


# ---------------------------------------------------------------------- through the CLI
def test_exact_maxent_irl_trains_on_ner_and_reports_the_lattice_policy(tmp_path: Path) -> None:
    from safetensors.torch import load_file

    from seqil.cli.main import main

    out = tmp_path / "maxent"
    args = [
        "train", "--algo", "maxent_irl", "--task", "ner", "--output-dir", str(out),
        "--max-train-examples", "32", "--max-eval-examples", "8",
        "--per-device-train-batch-size", "8", "--max-steps", "3", "--samples-per-source", "2",
        "--disable-tqdm", "true", "--seed", "0",
    ]  # fmt: skip
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["lattice_span_f1"] <= 1.0 and "span_f1" in metrics
    assert math.isfinite(metrics["reward_model/feature_residual"])
    saved = load_file(str(out / REWARD_MODEL_FILE))
    assert {"lattice.transitions", "lattice.unary.weight", "adam.0.step"} <= set(saved)
    assert float(saved["adam.0.step"]) == 3.0
    # seqil evaluate scores the lattice policy (from the run folder alone) beside the
    # seq2seq decodes; on the dev rows it decodes as the run's end-of-training pass did.
    report_dir = tmp_path / "report"
    assert main(["evaluate", "--model", str(out), "--split", "validation", "--max-examples",
                 "8", "--output", str(report_dir)]) == 0  # fmt: skip
    report = json.loads((report_dir / "report.json").read_text())
    viterbi = report["metrics"]["lattice_viterbi"]
    assert set(viterbi) == set(report["metrics"]["greedy"])
    assert viterbi["span_f1"] == pytest.approx(metrics["lattice_span_f1"])
    assert "| lattice_viterbi |" in (report_dir / "report.md").read_text()


def test_sampled_bc_maxent_irl_trains_on_descrambling(tmp_path: Path) -> None:
    from safetensors.torch import load_file

    from seqil.cli.main import main

    out = tmp_path / "bc_maxent"
    args = [
        "train", "--algo", "bc_maxent_irl", "--task", "descramble", "--output-dir", str(out),
        "--max-train-examples", "32", "--max-eval-examples", "8",
        "--per-device-train-batch-size", "8", "--max-steps", "4", "--samples-per-source", "2",
        "--logging-steps", "2", "--disable-tqdm", "true", "--seed", "0",
    ]  # fmt: skip
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_steps"] == 4 and math.isfinite(metrics["final_reward"])
    assert "lattice_span_f1" not in metrics
    saved = load_file(str(out / REWARD_MODEL_FILE))
    assert {"r.weight", "adam.0.step"} <= set(saved)
    assert float(saved["adam.0.step"]) == 2.0  # steps 0 and 2 are RL, 1 and 3 BC
    assert main(["evaluate", "--model", str(out), "--max-examples", "6", "--output",
                 str(tmp_path / "report")]) == 0  # fmt: skip
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert "token_kendall_tau" in report["metrics"]["greedy"]
    assert "lattice_viterbi" not in report["metrics"]  # the sampled form has no lattice


def test_the_lattice_reward_round_trips_through_its_state_dict() -> None:
    """What --resume restores (reward_model.safetensors): potentials and Adam's moments."""
    model = reward_model(seed=1)
    sources, actions = [[5, 6], [7, 8, 9]], [[3, 4, EOS], [5, 5, 3, EOS]]
    expert = batch(sources, actions)
    model.update(expert, expert)
    state = model.state_dict()
    assert {"lattice.transitions", "lattice.start", "lattice.end", "adam.0.exp_avg"} <= set(state)
    loaded = reward_model(seed=1)  # the same frozen encoder (the run's start policy) ...
    with torch.no_grad():  # ... and other potentials, which the state must overwrite
        for p in loaded.networks.parameters():
            p.normal_(0.0, 1.0)
    assert not torch.allclose(loaded.token_rewards(expert), model.token_rewards(expert))
    loaded.load_state_dict(state)
    torch.testing.assert_close(loaded.token_rewards(expert), model.token_rewards(expert))
    # The next step is the same step: Adam's moments came back too.
    assert loaded.update(expert, expert) == model.update(expert, expert)


def test_the_saved_reward_holds_its_frozen_encoder_and_decodes_alone(tmp_path: Path) -> None:
    """A finished run's lattice policy is decoded from reward_model.safetensors alone (the
    test split beside the seq2seq policy): the file holds the frozen encoder it reads, so
    another policy of the same architecture only lends its shape."""
    from safetensors.torch import save_file

    from seqil.models.crf_tagger import load_crf_tagger

    model = reward_model(seed=1)
    sources, actions = [[5, 6], [7, 8, 9]], [[3, 4, EOS], [5, 5, 3, EOS]]
    expert = batch(sources, actions)
    model.update(expert, expert)
    state = model.state_dict()
    assert any(k.startswith("frozen_encoder.") for k in state)
    # Over another encoder, loading the state restores the rewards: the encoder came back.
    other = LatticeMaxEntReward(tiny_encoder(seed=7), TagLattice(TAGS), 12, EOS, 0.05, 1.0)
    assert not torch.allclose(other.token_rewards(expert), model.token_rewards(expert))
    other.load_state_dict(state)
    torch.testing.assert_close(other.token_rewards(expert), model.token_rewards(expert))

    path = tmp_path / REWARD_MODEL_FILE
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    lender = tiny_encoder(seed=9)
    before = {k: v.clone() for k, v in lender.state_dict().items()}
    tagger = load_crf_tagger(path, lender, TagLattice(TAGS), 12)
    assert tagger is not None
    assert tagger.decode(expert.input_ids, expert.attention_mask) == model.decode(
        expert.input_ids, expert.attention_mask
    )
    assert all(torch.equal(v, lender.state_dict()[k]) for k, v in before.items())  # untouched
    save_file({"r.weight": torch.zeros(1, 4)}, str(tmp_path / "sampled.safetensors"))
    assert load_crf_tagger(tmp_path / "sampled.safetensors", lender, TagLattice(TAGS), 12) is None
    assert load_crf_tagger(tmp_path / "absent.safetensors", lender, TagLattice(TAGS), 12) is None
    no_encoder = {k: v for k, v in state.items() if not k.startswith("frozen_encoder.")}
    save_file({k: v.contiguous() for k, v in no_encoder.items()}, str(path))
    with pytest.raises(SeqilError, match="without its frozen encoder"):
        load_crf_tagger(path, lender, TagLattice(TAGS), 12)
