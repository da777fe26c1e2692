"""Decoding stays on the policy's device (issue 11, item 7).

On CPU a host "sync" costs nothing, so it cannot be timed; instead every call that would
stall an accelerator — a device-to-host read (``.cpu()``, ``.item()``, ``.tolist()``,
``.numpy()``, ``bool`` / ``int`` / ``float`` of a tensor, ``nonzero``, boolean-mask
indexing) or a per-step host-to-device copy of Python data (``torch.tensor(list)``) — is
counted while a roll-in's step loop runs, outside the model's own forward, and must not
happen at all. Where CUDA is present a short DAgger round and an evaluation run there.
"""

from __future__ import annotations

import functools
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import torch

from seqil.mdp.actions import TaskActions
from seqil.mdp.batching import pad_batch
from seqil.mdp.rollin import OracleExpert, roll_in
from seqil.models import build_default_model
from seqil.oracles import get_oracle

PAD, EOS, V = 0, 1, 24  # the toy vocabulary of conftest.py's model and batch
READS = ("cpu", "item", "tolist", "numpy", "nonzero", "__bool__", "__int__", "__float__")
READS += ("__index__",)


class HostSyncs:
    """Counts host syncs made outside the model between its first and last decoder step.

    A call made after decoder step k is committed when step k + 1 starts, so the set-up
    before the first step and the wrap-up after the last one are not counted (one sync
    there per roll-in is fine); nor is anything the model does inside its forward.
    """

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.steps = 0
        self._inside = False
        self._pending: list[str] = []

    def record(self, what: str) -> None:
        if self.steps and not self._inside:
            caller = next(
                (f for f in reversed(traceback.extract_stack()[:-2]) if "test_device" not in f[0]),
                None,
            )
            where = f"{Path(caller.filename).name}:{caller.lineno}" if caller else "?"
            self._pending.append(f"{what} at {where}")

    def step_begins(self, *_: Any) -> None:
        self.calls.extend(self._pending)
        self._pending = []
        self.steps += 1
        self._inside = True

    def step_ends(self, *_: Any) -> None:
        self._inside = False


def _is_mask_index(index: Any) -> bool:
    parts = index if isinstance(index, tuple) else (index,)
    return any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts)


@contextmanager
def host_syncs(monkeypatch: pytest.MonkeyPatch, model: torch.nn.Module) -> Iterator[HostSyncs]:
    """Patch torch's host reads for the duration; the model's forward marks the steps."""
    counter = HostSyncs()

    def counted(name: str, original: Callable) -> Callable:
        @functools.wraps(original)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            counter.record(name)
            return original(*args, **kwargs)

        return wrapper

    for name in READS:
        monkeypatch.setattr(torch.Tensor, name, counted(name, getattr(torch.Tensor, name)))
    monkeypatch.setattr(torch, "nonzero", counted("torch.nonzero", torch.nonzero))
    monkeypatch.setattr(torch, "tensor", counted("torch.tensor", torch.tensor))
    as_tensor, where = torch.as_tensor, torch.where

    def as_tensor_counted(data: Any, *args: Any, **kwargs: Any) -> torch.Tensor:
        if not isinstance(data, torch.Tensor):
            counter.record("torch.as_tensor(python data)")
        return as_tensor(data, *args, **kwargs)

    def where_counted(*args: Any, **kwargs: Any) -> Any:
        if len(args) + len(kwargs) == 1:
            counter.record("torch.where(condition)")
        return where(*args, **kwargs)

    monkeypatch.setattr(torch, "as_tensor", as_tensor_counted)
    monkeypatch.setattr(torch, "where", where_counted)
    for name in ("__getitem__", "__setitem__"):
        original = getattr(torch.Tensor, name)

        def indexed(self, index, *rest, _original=original, _name=name):
            if _is_mask_index(index):
                counter.record(f"boolean-mask {_name}")
            return _original(self, index, *rest)

        monkeypatch.setattr(torch.Tensor, name, indexed)
    handles = [
        model.register_forward_pre_hook(counter.step_begins),
        model.register_forward_hook(counter.step_ends),
    ]
    try:
        yield counter
    finally:
        for handle in handles:
            handle.remove()
        monkeypatch.undo()


def _assert_no_syncs(counter: HostSyncs, min_steps: int = 3) -> None:
    assert counter.steps >= min_steps, f"only {counter.steps} decoder steps: nothing measured"
    assert counter.calls == [], f"host syncs inside the step loop: {counter.calls}"


# ------------------------------------------------------------ on the toy model (conftest.py)


def test_the_counter_sees_a_sync(monkeypatch, model, batch) -> None:
    """The instrument itself: a mask that reads a tensor on the host is caught."""
    source, mask, _, _ = batch

    def syncing(src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        allowed = torch.ones(src.shape[0], V, dtype=torch.bool)
        allowed[:, PAD] = bool(prefix.shape[1] < 4) and not bool((prefix == 7).all())
        return allowed

    with host_syncs(monkeypatch, model) as counter:
        roll_in(model, source, mask, max_length=6, eos_id=EOS, pad_id=PAD, action_mask=syncing)
    assert counter.steps >= 3 and any(c.startswith("__bool__") for c in counter.calls)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"sample": True},
        {"sample": torch.tensor([True, False] * 3), "temperature": 2.0},
        {"beta": 0.5},
        {"beta": 0.5, "mixing": "roll"},
        {"beta": 0.5, "sample": True},
        {"forced": torch.full((6, 2), 9), "forced_lengths": torch.tensor([2, 1, 0, 2, 1, 0])},
    ],
    ids=["greedy", "sampled", "per-row-sample", "mixed", "mixed-roll", "mixed-sampled", "forced"],
)
def test_toy_roll_ins_make_no_host_sync(monkeypatch, model, batch, options) -> None:
    source, mask, refs, lengths = batch
    options = dict(options)
    if options.get("beta"):
        options["expert"] = OracleExpert(get_oracle("hamming", eos_id=EOS), refs, lengths, EOS)
    options.setdefault("generator", torch.Generator().manual_seed(3))
    with host_syncs(monkeypatch, model) as counter:
        roll_in(model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD, **options)
    _assert_no_syncs(counter)


# ---------------------------------------------------------------------- the tasks


def _task_setup(name: str, **options: Any):
    from seqil.tasks import get_task

    task = get_task(name, max_source_length=12, **options)
    train = task.load(split="train").select(range(12))
    tok = task.build_tokenizer(train)
    encoded = task.encode(train, tok)
    torch.manual_seed(0)
    net = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id).eval()
    source = pad_batch(encoded["input_ids"], tok.pad_token_id)
    refs = pad_batch([r[:-1] for r in encoded["labels"]], tok.pad_token_id)
    ref_lengths = torch.tensor([len(r) - 1 for r in encoded["labels"]])
    return task, tok, net, source, refs, ref_lengths


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("ner", {"max_target_length": 12}),
        ("ner", {"max_target_length": 12, "oracle": "span", "iob2_constraints": True}),
        ("descramble", {"max_target_length": 12, "bag_constrained": True}),
        ("descramble", {"max_target_length": 12, "bag_constrained": False}),
        ("summarize", {"max_target_length": 16, "no_repeat_ngram_size": 2}),
    ],
    ids=["ner-candidates", "ner-span-iob2", "descramble-bag", "descramble-open", "summarize-dense"],
)
@pytest.mark.parametrize("beta", [0.0, 0.5], ids=["greedy", "mixed"])
@pytest.mark.parametrize("sample", [False, True], ids=["argmax", "sampled"])
def test_task_roll_ins_make_no_host_sync(monkeypatch, name, options, beta, sample) -> None:
    if name == "summarize" and beta:
        pytest.skip("ROUGE-L has no incremental expert cursor: its labels are host-side")
    task, tok, net, source, refs, ref_lengths = _task_setup(name, **options)
    actions = TaskActions(task, tok, net.config.vocab_size)
    if name == "ner" or options.get("bag_constrained"):
        assert actions.candidates(source) is not None  # the candidate-head path
    else:
        assert actions.candidates(source) is None  # the dense [B, V] mask path
    expert = None
    if beta:
        expert = OracleExpert(task.oracle(tok), refs, ref_lengths, tok.eos_token_id)
    attention = (source != tok.pad_token_id).long()
    with host_syncs(monkeypatch, net) as counter:
        out = roll_in(
            net, source, attention, max_length=task.max_target_length,
            eos_id=tok.eos_token_id, pad_id=tok.pad_token_id, action_mask=actions,
            expert=expert, beta=beta, sample=sample, temperature=3.0,
            generator=torch.Generator().manual_seed(0),
        )  # fmt: skip
    _assert_no_syncs(counter)
    assert out.tokens.shape[1] >= 3


def test_generic_candidate_mask_makes_no_host_sync(monkeypatch) -> None:
    """A task without its own candidate rule (``Task._candidate_step_mask``, the dense rule
    gathered at the candidates) is sync-free too: here open descrambling given each
    source's tokens as candidates."""
    task, tok, net, source, _, _ = _task_setup(
        "descramble", max_target_length=12, bag_constrained=False
    )

    class SourceCandidates(TaskActions):
        def candidates(self, src: torch.Tensor) -> torch.Tensor:
            eos = torch.full_like(src[:, :1], tok.eos_token_id)
            return torch.cat([src, eos], dim=1)

    actions = SourceCandidates(task, tok, net.config.vocab_size)
    with host_syncs(monkeypatch, net) as counter:
        out = roll_in(
            net, source, (source != tok.pad_token_id).long(), max_length=12,
            eos_id=tok.eos_token_id, pad_id=tok.pad_token_id, action_mask=actions,
        )  # fmt: skip
    _assert_no_syncs(counter)
    candidates = actions.candidates(source)
    assert (out.tokens[:, :, None] == candidates[:, None, :]).any(-1).all()


def test_pure_expert_roll_in_makes_no_host_sync(monkeypatch, model, batch) -> None:
    """β = 1 skips the decoder; the expert's queries mark the steps instead."""
    source, mask, refs, lengths = batch
    expert = OracleExpert(get_oracle("kendall_tau", eos_id=EOS), refs, lengths, EOS)
    marker = torch.nn.Identity()
    query = expert.next_actions

    def marked(prefix: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        marker(prefix)  # fires the counter's step hooks
        return query(prefix, lengths)

    expert.next_actions = marked  # type: ignore[method-assign]
    with host_syncs(monkeypatch, marker) as counter:
        out = roll_in(
            model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD, expert=expert, beta=1.0
        )
    _assert_no_syncs(counter)
    assert out.from_expert[out.tokens != PAD].all()


# ---------------------------------------------------------------------- on an accelerator


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("task_name", ["ner", "descramble"])
def test_dagger_round_and_evaluation_on_cuda(tmp_path: Path, task_name: str) -> None:
    from seqil.algorithms.collect import collect
    from seqil.algorithms.config import ImitationConfig, parse_config
    from seqil.algorithms.setup import prepare
    from seqil.evaluation.evaluate import evaluate_exposure
    from seqil.evaluation.policies import ModelPolicy

    args = ["--task", task_name, "--output-dir", str(tmp_path), "--seed", "0"]
    args += ["--max-train-examples", "24", "--max-eval-examples", "12"]
    args += ["--per-device-eval-batch-size", "8", "--disable-tqdm", "true"]
    prepared = prepare(parse_config(ImitationConfig, args))
    greedy_cpu = collect(prepared, prepared.train, beta=0.0, seed=0)
    prepared.model.to("cuda")
    assert next(prepared.model.parameters()).is_cuda
    greedy_cuda = collect(prepared, prepared.train, beta=0.0, seed=0)
    # The same policy decodes the same trajectories (and labels) on either device.
    assert greedy_cuda.to_dict() == greedy_cpu.to_dict()
    for with_costs in (False, True):
        round_ = collect(prepared, prepared.train, beta=0.5, seed=1, with_costs=with_costs)
        assert len(round_) == len(prepared.train)
        rows = round_.to_dict()
        for decoder_inputs, labels in zip(rows["decoder_input_ids"], rows["labels"], strict=True):
            assert len(decoder_inputs) == len(labels) >= 1
        assert with_costs == ("cost_eos" in rows)
    result = evaluate_exposure(
        ModelPolicy(prepared.model, prepared.pad_id), prepared.task, prepared.tokenizer,
        prepared.eval, prepared.eval_raw, batch_size=8,
        vocab_size=prepared.model.config.vocab_size, progress=False,
    )  # fmt: skip
    assert len(result.outputs) == len(prepared.eval)
    assert result.fr_valid.any() and result.tf_valid.any()
