"""DRIL (Brantley et al. 2020): the ensemble variance and its ±1 clipping against a hand
computation on a fake 3-member ensemble, the quantile rule, the members' seeds and bootstrap
resamples, and `seqil train --algo dril` through the CLI on the embedded descrambling data:
the ensemble is saved in the run folder and a resumed run reuses it instead of retraining."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import seqil.algorithms.reward_learning.dril as dril
from seqil.algorithms.config import parse_config
from seqil.algorithms.reward_learning.dril import (
    DRILConfig,
    EnsembleDisagreement,
    bootstrap_indices,
    clipped_cost,
    ensemble_variance,
    member_seeds,
    quantile_threshold,
)
from seqil.algorithms.reward_learning.token_rl import PairBatch
from seqil.errors import SeqilError

VOCAB = 4


class FixedPolicy(torch.nn.Module):
    """A fake member: the same next-action distribution ``probs`` [T, V] for every row."""

    def __init__(self, probs: list[list[float]]) -> None:
        super().__init__()
        self.register_buffer("log_probs", torch.tensor(probs).log())

    def forward(self, input_ids, attention_mask, decoder_input_ids):
        rows, steps = decoder_input_ids.shape
        return SimpleNamespace(logits=self.log_probs[:steps].expand(rows, steps, VOCAB))


def all_but_last(source: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
    """Task actions: every action allowed except the last (id VOCAB − 1)."""
    allowed = torch.ones(source.shape[0], VOCAB, dtype=torch.bool)
    allowed[:, -1] = False
    return allowed


def pair_batch(actions: list[list[int]], mask: list[list[bool]]) -> PairBatch:
    actions_ = torch.tensor(actions)
    batch, steps = actions_.shape
    return PairBatch(
        input_ids=torch.ones(batch, 3, dtype=torch.long),
        attention_mask=torch.ones(batch, 3, dtype=torch.long),
        actions=actions_,
        mask=torch.tensor(mask),
        states=torch.zeros(batch, steps + 1, 2),
        pairs=torch.zeros(batch, steps, 4),
    )


# π_e(· | s_t) at steps t = 0, 1 (4 actions; the last one masked out by the task).
MEMBERS = [
    [[0.2, 0.3, 0.1, 0.4], [0.5, 0.25, 0.25, 0.0]],
    [[0.4, 0.3, 0.1, 0.2], [0.5, 0.25, 0.25, 0.0]],
    [[0.6, 0.1, 0.2, 0.1], [0.5, 0.25, 0.25, 0.0]],
]


def test_variance_and_clipping_by_hand() -> None:
    """C_U = the sample variance of π_e(a | s) over 3 members, π_e renormalised over the
    allowed actions; C_clip = −1 at or below q, +1 above; reward −C_clip; 0 off the mask."""
    ensemble = [FixedPolicy(p) for p in MEMBERS]
    model = EnsembleDisagreement(ensemble, all_but_last, 0.01, 0.98, start_id=0, pad_id=0)
    assert not any(m.training for m in model.members)  # eval mode
    # Restricted to actions 0-2 the step-0 distributions are (2, 3, 1) / 6, (4, 3, 1) / 8,
    # (6, 1, 2) / 9; step 1 is the same for every member.
    p0 = np.array([[2 / 6, 3 / 6, 1 / 6], [4 / 8, 3 / 8, 1 / 8], [6 / 9, 1 / 9, 2 / 9]])
    variance = p0.var(axis=0, ddof=1)  # per action at step 0
    policy = pair_batch([[0, 1], [1, 2], [2, 0]], [[True, True], [True, True], [True, False]])
    expert = pair_batch([[0, 0]], [[True, True]])
    stats = model.update(expert, policy)
    (got,) = model.variances(policy)
    want = torch.tensor([[variance[0], 0.0], [variance[1], 0.0], [variance[2], 0.0]])
    assert torch.allclose(got.double(), want, atol=1e-6)
    # q = 0.01: action 0 (var ≈ 0.0279) and action 1 (≈ 0.0416) are above it, action 2
    # (≈ 0.0027) and every step-1 pair (0) at or below.
    assert variance[0] > 0.01 and variance[1] > 0.01 and variance[2] < 0.01
    reward = model.rewards(policy)
    assert torch.equal(reward, torch.tensor([[-1.0, 1.0], [-1.0, 1.0], [1.0, 0.0]]))
    assert stats["policy_cost"] == pytest.approx((1 - 1 + 1 - 1 - 1) / 5)  # C_clip = −r
    assert stats["expert_cost"] == pytest.approx(0.0)  # +1 at step 0, −1 at step 1
    assert stats["expert_variance"] == pytest.approx(variance[0] / 2, abs=1e-6)
    assert stats["threshold"] == pytest.approx(0.01)
    # A batch it has not just seen is computed afresh, with the same result.
    fresh = pair_batch([[0, 1], [1, 2], [2, 0]], [[True, True], [True, True], [True, False]])
    assert torch.equal(model.rewards(fresh), reward)
    # The state kept with checkpoints: q and its level.
    other = EnsembleDisagreement(ensemble, all_but_last, 0.5, 0.5, start_id=0, pad_id=0)
    other.load_state_dict(model.state_dict())
    assert (other.threshold, other.quantile) == (0.01, 0.98)


def test_the_pieces_by_hand() -> None:
    probs = torch.tensor([[0.2, 0.5, 0.9], [0.4, 0.5, 0.1], [0.6, 0.5, 0.5]])
    variance = ensemble_variance(probs)
    assert torch.allclose(variance, torch.tensor([0.04, 0.0, 0.16]))  # 1 / (E − 1)
    assert torch.equal(clipped_cost(variance, 0.05), torch.tensor([-1.0, -1.0, 1.0]))
    # At q itself the cost is −1 (C_U ≤ q), just above it +1.
    at = torch.tensor([0.25, 0.25 + 1e-6, 0.5])
    assert torch.equal(clipped_cost(at, 0.25), torch.tensor([-1.0, 1.0, 1.0]))
    with pytest.raises(SeqilError, match=">= 2 members"):
        ensemble_variance(probs[:1])
    with pytest.raises(SeqilError, match=">= 2 ensemble members"):
        EnsembleDisagreement([FixedPolicy(MEMBERS[0])], all_but_last, 0.1, 0.9, 0, 0)


def test_quantile_rule() -> None:
    """q is the level-quantile of the expert pairs' costs with linear interpolation (as
    np.quantile): on 1 … 100 the 0.98 quantile is 98.02, and 2 % of values lie above it."""
    values = torch.arange(1, 101, dtype=torch.float64)
    q = quantile_threshold(values, 0.98)
    assert q == pytest.approx(98.02)
    assert float((clipped_cost(values, q) > 0).double().mean()) == pytest.approx(0.02)
    assert quantile_threshold(values, 0.5) == pytest.approx(50.5)
    with pytest.raises(SeqilError, match="no expert pairs"):
        quantile_threshold(torch.zeros(0), 0.9)


def test_member_seeds_and_bootstrap_resamples() -> None:
    seeds = [member_seeds(0, e) for e in range(5)]
    flat = [s[k] for s in seeds for k in ("init", "bootstrap", "train")]
    assert len(set(flat)) == len(flat)  # distinct streams for every member and purpose
    assert member_seeds(0, 3) == seeds[3] and member_seeds(1, 3) != seeds[3]
    rows = bootstrap_indices(50, seeds[0]["bootstrap"])
    assert len(rows) == 50 and all(0 <= r < 50 for r in rows)
    assert len(set(rows)) < 50  # drawn with replacement
    assert rows == bootstrap_indices(50, seeds[0]["bootstrap"])
    assert rows != bootstrap_indices(50, seeds[1]["bootstrap"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--ensemble-size", "1"], r"ensemble_size must be >= 2 \(one member has no variance\)"),
        (["--dril-quantile", "1"], r"dril_quantile must be in \(0, 1\), got 1.0"),
        (["--dril-quantile", "0"], r"dril_quantile must be in \(0, 1\), got 0.0"),
        (["--ensemble-epochs", "0"], "ensemble_epochs must be > 0"),
        (["--ensemble-learning-rate", "-1"], "ensemble_learning_rate must be > 0"),
        (["--ensemble-init", "zeros"], "ensemble_init must be one of auto, fresh, copy"),
        (["--bc-steps", "2"], "rl_steps and bc_steps must both be 1"),
        (["--rl-steps", "2"], "rl_steps and bc_steps must both be 1"),
    ],
)
def test_bad_options_are_one_line_errors(args, message, tmp_path: Path, capsys) -> None:
    from seqil.cli.main import main

    with pytest.raises(SeqilError, match=message):
        parse_config(DRILConfig, [*args, "--output-dir", str(tmp_path)])
    assert main(["train", "--algo", "dril", *args, "--output-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("seqil: error: ") and "\n" not in err, err


def test_ensemble_init_follows_the_starting_model(tmp_path: Path) -> None:
    out = ["--output-dir", str(tmp_path)]
    assert parse_config(DRILConfig, out).resolved_init() == "fresh"
    assert parse_config(DRILConfig, [*out, "--model", "some/model"]).resolved_init() == "copy"
    config = parse_config(DRILConfig, [*out, "--model", "m", "--ensemble-init", "fresh"])
    assert config.resolved_init() == "fresh"


TINY = [
    "--task", "descramble", "--max-train-examples", "16", "--max-eval-examples", "8",
    "--per-device-train-batch-size", "8", "--max-steps", "4", "--samples-per-source", "2",
    "--logging-steps", "1", "--disable-tqdm", "true", "--seed", "0",
    "--ensemble-size", "2", "--ensemble-epochs", "1",
]  # fmt: skip


def _members(out: Path) -> dict[str, dict[str, torch.Tensor]]:
    from safetensors.torch import load_file

    return {
        p.name: load_file(str(p / "model.safetensors"))
        for p in sorted((out / "ensemble").glob("member-*"))
    }


def test_per_action_and_single_thresholds_clip_differently() -> None:
    """Two members. Action 0's variance over the demonstration states is small, action 1's
    large: one q over everything lets a policy pair of action 0 at a variance well above
    anything the demonstrations showed for it count as agreement (−1); its own q_a does not."""
    from seqil.algorithms.reward_learning.dril import clipped_cost, per_action_thresholds

    # Per demonstration state, the two members' probabilities of actions 0 and 1.
    members = torch.tensor(
        [
            [[0.50, 0.10], [0.50, 0.20], [0.52, 0.30], [0.50, 0.40]],
            [[0.50, 0.90], [0.52, 0.80], [0.50, 0.70], [0.54, 0.60]],
        ]
    )  # [E = 2, states = 4, actions = 2]
    variance = ensemble_variance(members)  # [4, 2]
    ids = torch.tensor([0, 1]).repeat(4)
    q_a = per_action_thresholds(ids, variance.reshape(-1), 0.98, vocab=3, fallback=-1.0)
    single = float(np.quantile(variance.reshape(-1).numpy(), 0.98))
    assert float(q_a[0]) == pytest.approx(float(np.quantile(variance[:, 0].numpy(), 0.98)))
    assert float(q_a[1]) == pytest.approx(float(np.quantile(variance[:, 1].numpy(), 0.98)))
    assert float(q_a[2]) == -1.0  # never allowed: the fallback
    # A policy pair of action 0 whose members give 0.3 and 0.7.
    pair = ensemble_variance(torch.tensor([[0.3], [0.7]]))
    assert float(q_a[0]) < float(pair) < single
    assert float(clipped_cost(pair, single)) == -1.0
    assert float(clipped_cost(pair, q_a[torch.tensor([0])])) == 1.0


def test_train_evaluate_and_resume_through_the_cli(tmp_path: Path, capsys, monkeypatch) -> None:
    from safetensors.torch import load_file

    from seqil.algorithms.setup import prepare
    from seqil.cli.main import main

    out = tmp_path / "dril"
    trained: list[int] = []
    original = dril.train_member

    def counting(prepared, config, index):
        trained.append(index)
        return original(prepared, config, index)

    monkeypatch.setattr(dril, "train_member", counting)
    assert main(["train", "--algo", "dril", "--output-dir", str(out), *TINY]) == 0
    assert trained == [0, 1]
    logged = capsys.readouterr().out
    for name in ("expert_variance", "policy_variance", "policy_cost", "threshold"):
        assert f"'reward_model/{name}'" in logged, name
    assert "'bc_step': '1'" in logged and "'bc_step': '0'" in logged  # BC and RL alternate

    # The run folder: the policy, the reward model's state, the ensemble and its manifest.
    assert {"reward_model.safetensors", "metrics.json", "README.md", "ensemble"} <= {
        p.name for p in out.iterdir()
    }
    manifest = json.loads((out / "ensemble" / "manifest.json").read_text())
    assert manifest["format_version"] == dril.FORMAT_VERSION
    assert (manifest["ensemble_size"], manifest["epochs"], manifest["init"]) == (2, 1.0, "fresh")
    assert manifest["seeds"] == [member_seeds(0, 0), member_seeds(0, 1)]
    assert [m["finished"] for m in manifest["members"]] == [True, True]
    assert all(m["steps"] == 2 for m in manifest["members"])  # 16 resampled rows, batch 8
    # Every step counts: the ensemble's 2 × 2 BC steps are reported beside the policy's.
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ensemble_steps"] == 4
    assert metrics["total_steps"] == metrics["train_steps"] + 4
    members = _members(out)
    assert set(members) == {"member-0", "member-1"}
    assert any(  # fresh initialisations, different resamples: different members
        not torch.equal(v, members["member-1"][k]) for k, v in members["member-0"].items()
    )
    threshold = manifest["threshold"]["value"]
    state = load_file(str(out / "reward_model.safetensors"))
    assert manifest["threshold"]["rule"] == "per_action"
    assert torch.allclose(state["threshold"], torch.tensor(threshold, dtype=torch.float64))

    # q_a is the 0.98 quantile of each action's ensemble variance over the demonstration
    # states where it is allowed; unseen actions get the expert pairs' single q.
    config = parse_config(DRILConfig, ["--output-dir", str(tmp_path / "unused"), *TINY])
    prepared = prepare(config)
    ensemble = [
        type(prepared.model).from_pretrained(str(out / "ensemble" / f"member-{e}")).eval()
        for e in range(2)
    ]
    values, (ids, entries) = dril.expert_variances(ensemble, prepared, 8, per_action=True)
    # Counted independently, one sentence at a time (no padding anywhere): one entry per
    # allowed action per reference state, one expert pair per reference token.
    from seqil.mdp.actions import state_masks

    vocab = prepared.model.config.vocab_size
    allowed_count = pairs = 0
    for row in prepared.train:
        source, labels = torch.tensor([row["input_ids"]]), torch.tensor([row["labels"]])
        allowed = state_masks(prepared.action_mask(), source, labels, labels.shape[1], vocab)
        allowed_count += int(allowed.sum())
        pairs += labels.shape[1]
    assert ids.numel() == entries.numel() == allowed_count
    assert manifest["threshold"]["pairs"] == values.numel() == pairs
    single_values, none = dril.expert_variances(ensemble, prepared, 8)
    assert none is None and single_values.numel() == pairs  # the single rule: no padding either
    assert torch.allclose(single_values, values, atol=1e-6)
    single = float(np.quantile(values.numpy(), 0.98))
    table = torch.tensor(threshold, dtype=torch.float64)
    seen = torch.unique(ids)
    for action in seen[:5].tolist():
        by_hand = float(np.quantile(entries[ids == action].numpy(), 0.98))
        assert float(table[action]) == pytest.approx(by_hand)
    unseen = torch.ones(vocab, dtype=torch.bool)
    unseen[seen] = False
    assert torch.allclose(table[unseen], torch.tensor(single, dtype=torch.float64))

    # The policy moved.
    start = prepared.model.state_dict()
    policy = load_file(str(out / "model.safetensors"))
    assert any(k in start and not torch.equal(v, start[k]) for k, v in policy.items())

    # `seqil evaluate` reads the folder.
    report = tmp_path / "report"
    argv = ["evaluate", "--model", str(out), "--split", "validation", "--max-examples", "8",
            "--output", str(report)]  # fmt: skip
    assert main(argv) == 0 and (report / "report.json").is_file()

    # --resume on the finished run: nothing trains and nothing is rewritten.
    trained.clear()
    assert main(["train", "--algo", "dril", "--output-dir", str(out), *TINY, "--resume"]) == 0
    assert trained == []
    assert json.loads((out / "ensemble" / "manifest.json").read_text()) == manifest
    # Killed after the ensemble (no metrics.json): the finished members are loaded, none
    # retrained; same q, same policy.
    (out / "metrics.json").unlink()
    assert main(["train", "--algo", "dril", "--output-dir", str(out), *TINY, "--resume"]) == 0
    assert trained == []
    assert json.loads((out / "ensemble" / "manifest.json").read_text()) == manifest
    resumed = load_file(str(out / "model.safetensors"))
    assert all(torch.equal(v, policy[k]) for k, v in resumed.items())  # the run reproduces

    # A member that did not finish (killed mid-ensemble) is the only one trained again,
    # and it comes out the same: its seeds depend on (seed, index) only.
    partial = json.loads((out / "ensemble" / "manifest.json").read_text())
    partial["members"] = partial["members"][:1]
    partial["threshold"] = None
    (out / "ensemble" / "manifest.json").write_text(json.dumps(partial))
    (out / "metrics.json").unlink()  # a run killed mid-ensemble never finished
    assert main(["train", "--algo", "dril", "--output-dir", str(out), *TINY, "--resume"]) == 0
    assert trained == [1]
    again = _members(out)
    assert all(torch.equal(v, members["member-1"][k]) for k, v in again["member-1"].items())
    final = json.loads((out / "ensemble" / "manifest.json").read_text())
    assert np.allclose(final["threshold"]["value"], threshold, rtol=1e-9)

    # Other ensemble options cannot resume this ensemble; a fresh start retrains it.
    capsys.readouterr()
    argv = ["train", "--algo", "dril", "--output-dir", str(out), *TINY, "--resume",
            "--ensemble-epochs", "2"]  # fmt: skip
    assert main(argv) == 2  # the finished run: its saved config refuses the change
    assert "ensemble_epochs: 1.0 → 2.0" in capsys.readouterr().err
    (out / "metrics.json").unlink()  # unfinished: the ensemble's manifest refuses it
    assert main(argv) == 2
    assert "epochs=1.0 (now 2.0)" in capsys.readouterr().err
    trained.clear()
    argv = ["train", "--algo", "dril", "--output-dir", str(out), *TINY, "--overwrite-output-dir"]
    assert main(argv) == 0
    assert trained == [0, 1]


def test_a_killed_dril_run_resumes_without_retraining_its_ensemble(
    tmp_path: Path, monkeypatch
) -> None:
    """With Trainer checkpoints on, the members' own training writes none (the run's
    checkpoints stay the policy's); killed at step 3, --resume continues from checkpoint-2
    with the saved members and q."""
    from safetensors.torch import load_file

    from seqil.algorithms.reward_learning import token_rl
    from seqil.cli.main import main

    class KilledAtStep3(token_rl.RewardModelCheckpoint):
        def on_step_end(self, args, state, control, **kwargs):
            if state.global_step == 3:
                raise KeyboardInterrupt
            return control

    out = tmp_path / "run"
    args = ["--output-dir", str(out), *TINY, "--save-strategy", "steps", "--save-steps", "1"]
    with monkeypatch.context() as patch:
        patch.setattr(token_rl, "RewardModelCheckpoint", KilledAtStep3)
        assert main(["train", "--algo", "dril", *args]) == 130
    assert sorted(p.name for p in out.glob("**/checkpoint-*")) == ["checkpoint-1", "checkpoint-2"]
    assert {p.name for p in (out / "ensemble").iterdir()} == {
        "manifest.json", "member-0", "member-1",
    }  # fmt: skip
    saved = load_file(str(out / "checkpoint-2" / token_rl.REWARD_MODEL_FILE))

    def refuse(*args, **kwargs):
        raise AssertionError("a finished member was retrained")

    monkeypatch.setattr(dril, "train_member", refuse)
    assert main(["train", "--algo", "dril", *args, "--resume", "true"]) == 0
    resumed = json.loads((out / "metrics.json").read_text())
    assert resumed["train_steps"] == 4
    assert resumed["ensemble_steps"] == 4  # the loaded members' steps, from the manifest
    final = load_file(str(out / token_rl.REWARD_MODEL_FILE))
    assert torch.equal(final["threshold"], saved["threshold"])
