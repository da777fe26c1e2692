"""Inverse soft-Q imitation: V, the terminal V′ = 0 and the implied reward by hand; λ = 0 is
BC (identical weights over the vocabulary; the masked softmax's NLL over the allowed
actions); the χ² term by hand; the online form through the CLI; option errors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from seqil.algorithms.irl.iqlearn import IQLearnConfig, implied_rewards, iq_loss_sum, next_values
from seqil.errors import SeqilError
from seqil.mdp.batching import IGNORE_INDEX


def test_values_next_values_and_the_implied_reward_by_hand() -> None:
    logits = torch.log(torch.tensor([[[1.0, 2.0, 1.0], [2.0, 2.0, 4.0], [1.0, 1.0, 1.0]]]))
    actions = torch.tensor([[1, 2, 0]])
    mask = torch.tensor([[True, True, False]])  # two pairs: the second is the last
    allowed = torch.tensor([[[True, True, True], [True, False, True], [True, True, True]]])
    reward, log_pi, values = implied_rewards(logits, actions, mask, allowed, discount=0.5)
    # V_0 = log 4, V_1 = log (2 + 4) (action 1 not allowed); V after the last pair is 0.
    assert values[0, :2].tolist() == pytest.approx([math.log(4), math.log(6)])
    assert reward[0].tolist() == pytest.approx([math.log(2) - 0.5 * math.log(6), math.log(4), 0])
    assert log_pi[0].tolist() == pytest.approx([math.log(2 / 4), math.log(4 / 6), 0])
    assert next_values(values, mask)[0].tolist() == pytest.approx([math.log(6), 0, 0])


def test_the_loss_by_hand_and_lambda_zero_over_both_action_sets() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 5)
    labels = torch.tensor([[1, 2, 4], [3, 4, IGNORE_INDEX]])
    allowed = torch.rand(2, 3, 5) > 0.3
    allowed.scatter_(-1, labels.clamp(min=0).unsqueeze(-1), True)
    total, stats = iq_loss_sum(logits, labels, allowed, iq_lambda=0.0, discount=1.0)
    masked = logits.masked_fill(~allowed, float("-inf")).log_softmax(-1)
    want = -sum(float(masked[b, t, labels[b, t]]) for b, t in [(0, 0), (0, 1), (0, 2), (1, 0),
                                                                (1, 1)])  # fmt: skip
    assert float(total) == pytest.approx(want, rel=1e-6)
    vocab, _ = iq_loss_sum(logits, labels, None, iq_lambda=0.0, discount=1.0)
    ce = torch.nn.functional.cross_entropy(
        logits.reshape(-1, 5), labels.reshape(-1), ignore_index=IGNORE_INDEX, reduction="sum"
    )
    assert torch.equal(vocab, ce)  # BC's loss, the same computation
    assert float(vocab) > float(total)  # the mask removes competitors
    with_td, stats = iq_loss_sum(logits, labels, allowed, iq_lambda=0.5, discount=0.9)
    reward, _, _ = implied_rewards(logits, labels, labels != IGNORE_INDEX, allowed, 0.9)
    assert float(with_td) == pytest.approx(want + 0.5 * float((reward**2).sum()), rel=1e-6)
    assert float(stats["td_square"]) == pytest.approx(float((reward**2).sum()) / 5, rel=1e-6)


def _train(algo: str, out: Path, *extra: str) -> None:
    from seqil.cli.main import main

    args = [
        "train", "--algo", algo, "--task", "descramble", "--output-dir", str(out),
        "--max-train-examples", "32", "--max-eval-examples", "8",
        "--per-device-train-batch-size", "8", "--max-steps", "3", "--logging-steps", "1",
        "--learning-rate", "0.01", "--disable-tqdm", "true", "--seed", "0", *extra,
    ]  # fmt: skip
    assert main(args) == 0


def test_lambda_zero_over_the_vocabulary_trains_exactly_as_bc(tmp_path: Path) -> None:
    from safetensors.torch import load_file

    _train("bc", tmp_path / "bc", "--action-softmax", "full")
    _train("iqlearn", tmp_path / "iq", "--iq-lambda", "0", "--iq-action-set", "vocabulary")
    bc = load_file(str(tmp_path / "bc" / "model.safetensors"))
    iq = load_file(str(tmp_path / "iq" / "model.safetensors"))
    assert bc.keys() == iq.keys()
    assert all(torch.equal(bc[k], iq[k]) for k in bc)
    # Over the allowed actions, λ = 0 is BC with the allowed softmax (its default here: the
    # descrambling bag), computed another way (masked full logits against the candidate
    # head). SGD, so that float rounding stays rounding (Adam's first step moves every weight
    # by ±lr whatever the size of its gradient, rounding noise included).
    sgd = ("--optim", "sgd")
    _train("bc", tmp_path / "bc_allowed", *sgd)
    _train("bc", tmp_path / "bc_full", *sgd, "--action-softmax", "full")
    _train("iqlearn", tmp_path / "iq_allowed", *sgd, "--iq-lambda", "0",
           "--iq-action-set", "allowed")  # fmt: skip
    bc_allowed, bc_full, iq_allowed = (
        load_file(str(tmp_path / name / "model.safetensors"))
        for name in ("bc_allowed", "bc_full", "iq_allowed")
    )
    gap = max(float((bc_allowed[k] - iq_allowed[k]).abs().max()) for k in bc)
    softmaxes = max(float((bc_allowed[k] - bc_full[k]).abs().max()) for k in bc)
    assert gap < 1e-6 and softmaxes > 1e-4, (gap, softmaxes)
    # λ > 0 changes them.
    _train("iqlearn", tmp_path / "iq1", "--iq-lambda", "1", "--iq-action-set", "vocabulary")
    changed = load_file(str(tmp_path / "iq1" / "model.safetensors"))
    assert not all(torch.equal(bc[k], changed[k]) for k in bc)


def test_the_online_form_adds_the_samples_value_term(tmp_path: Path, monkeypatch) -> None:
    from seqil.algorithms.trainer import ImitationTrainer

    history: list[dict] = []
    original_log = ImitationTrainer.log

    def record(self, logs, *args, **kwargs):
        original_log(self, logs, *args, **kwargs)
        history.append(dict(logs))

    monkeypatch.setattr(ImitationTrainer, "log", record)
    _train("iqlearn", tmp_path / "online", "--iq-online", "true", "--samples-per-source", "2")
    logged = [h for h in history if "iq/online_td_square" in h]
    assert logged and all(math.isfinite(h["iq/online_td_square"]) for h in logged)
    assert all(math.isfinite(h["iq/implied_reward"]) for h in logged)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("iq_lambda", -1.0, "iq_lambda must be >= 0"),
        ("discount", 0.0, "discount must be in"),
        ("iq_action_set", "tags", "iq_action_set must be one of"),
        ("samples_per_source", 0, "samples_per_source must be >= 1"),
    ],
)
def test_bad_options(field: str, value, message: str) -> None:
    with pytest.raises(SeqilError, match=message):
        IQLearnConfig(output_dir="x", **{field: value})
