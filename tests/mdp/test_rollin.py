"""Roll-ins: greedy equals ``generate``, β mixes as documented, masks and forcing hold."""

from __future__ import annotations

import pytest
import torch

from seqil.errors import SeqilError
from seqil.mdp.rollin import OracleExpert, roll_in
from seqil.models import build_default_model
from seqil.oracles import get_oracle

PAD, EOS, V = 0, 1, 24  # the toy vocabulary of conftest.py's model and batch


def test_greedy_equals_generate(model, batch) -> None:
    source, mask, _, _ = batch
    ours = roll_in(model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD)
    theirs = model.generate(
        input_ids=source, attention_mask=mask, max_new_tokens=9, do_sample=False
    )[:, 1:]
    for row in range(source.shape[0]):
        n = int(ours.lengths[row])
        assert ours.tokens[row, :n].tolist() == theirs[row, :n].tolist()


def test_beta_one_is_the_expert(model, batch) -> None:
    source, mask, refs, lengths = batch
    expert = OracleExpert(get_oracle("hamming", eos_id=EOS), refs, lengths, EOS)
    out = roll_in(
        model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD, expert=expert, beta=1.0
    )
    for row in range(source.shape[0]):
        m = int(lengths[row])
        assert out.tokens[row, : m + 1].tolist() == refs[row, :m].tolist() + [EOS]
    assert out.from_expert[out.tokens != PAD].all()


def _binomial_ok(successes: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    """|k/n − p| within ``sigmas`` binomial standard deviations."""
    return abs(successes / n - p) <= sigmas * (p * (1 - p) / n) ** 0.5


def _check_actions(model, source, mask, refs, lengths, out) -> None:
    """Expert-flagged tokens are the Hamming expert's action (the reference token, EOS past
    its end); learner tokens are the model's greedy action on the rolled-in prefix."""
    start = torch.full((source.shape[0], 1), PAD, dtype=torch.long)
    with torch.no_grad():
        logits = model(
            input_ids=source, attention_mask=mask,
            decoder_input_ids=torch.cat([start, out.tokens[:, :-1]], dim=1),
        ).logits  # fmt: skip
    for row in range(source.shape[0]):
        m = int(lengths[row])
        for t in range(int(out.lengths[row])):
            token = int(out.tokens[row, t])
            if out.from_expert[row, t]:
                assert token == (int(refs[row, t]) if t < m else EOS), (row, t)
            else:  # the cached decode's argmax; allow float noise between the two passes
                scores = logits[row, t]
                assert float(scores.max() - scores[token]) < 1e-4, (row, t)


def test_mixing_per_state_and_per_roll(model) -> None:
    g = torch.Generator().manual_seed(11)
    rows = 200
    source = torch.randint(3, V, (rows, 7), generator=g)
    mask = torch.ones_like(source)
    refs = torch.randint(3, V, (rows, 5), generator=g)
    lengths = torch.randint(1, 6, (rows,), generator=g)
    oracle = get_oracle("hamming", eos_id=EOS)
    beta = 0.3
    kwargs = dict(max_length=9, eos_id=EOS, pad_id=PAD, beta=beta)
    state = roll_in(
        model, source, mask, expert=OracleExpert(oracle, refs, lengths, EOS),
        generator=torch.Generator().manual_seed(3), **kwargs,
    )  # fmt: skip
    _check_actions(model, source, mask, refs, lengths, state)
    live = torch.arange(state.tokens.shape[1])[None, :] < state.lengths[:, None]
    flags = state.from_expert[live]
    # Per token: each live action is the expert's with probability β.
    assert flags.numel() > 500 and _binomial_ok(int(flags.sum()), flags.numel(), beta)
    assert not state.from_expert[~live].any()
    roll = roll_in(
        model, source, mask, expert=OracleExpert(oracle, refs, lengths, EOS),
        generator=torch.Generator().manual_seed(3), mixing="roll", **kwargs,
    )  # fmt: skip
    _check_actions(model, source, mask, refs, lengths, roll)
    expert_rows = 0
    for row in range(rows):
        n = int(roll.lengths[row])
        flags = roll.from_expert[row, :n]
        assert flags.all() or not flags.any()  # one policy per sequence
        expert_rows += int(flags.all())
    # Per roll: each sequence is the expert's with probability β.
    assert _binomial_ok(expert_rows, rows, beta)


def test_mask_and_forced_prefix(model, batch) -> None:
    source, mask, _, _ = batch
    allowed_ids = torch.tensor([EOS, 5, 7])

    def only_some(src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        allowed = torch.zeros(src.shape[0], V, dtype=torch.bool)
        allowed[:, allowed_ids] = True
        return allowed

    forced = torch.full((source.shape[0], 2), 9)
    out = roll_in(
        model, source, mask, max_length=6, eos_id=EOS, pad_id=PAD, action_mask=only_some,
        forced=forced, forced_lengths=torch.full((source.shape[0],), 2),
    )  # fmt: skip
    assert (out.tokens[:, :2] == 9).all()
    rest = out.tokens[:, 2:]
    assert torch.isin(rest[rest != PAD], allowed_ids).all()


class _Bag:
    """A mask with a fixed candidate set per source (the ``CandidateActions`` form): each
    row's bag of 4 ids and EOS, EOS allowed from the third action on."""

    def __init__(self, bag: torch.Tensor) -> None:
        self.bag = bag

    def __call__(self, src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        allowed = torch.zeros(src.shape[0], V, dtype=torch.bool)
        allowed.scatter_(1, self.bag, True)
        allowed[:, EOS] = prefix.shape[1] >= 2
        return allowed

    def candidates(self, src: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.bag, torch.full_like(self.bag[:, :1], EOS)], dim=1)

    def candidate_mask(
        self, src: torch.Tensor, prefix: torch.Tensor, candidates: torch.Tensor
    ) -> torch.Tensor:
        return self(src, prefix).gather(1, candidates)


def test_candidate_head_equals_full_projection(model, batch) -> None:
    """With a fixed candidate set the roll-in scores only those; the choice must not change
    (against the same mask as a plain function, and with the head disabled)."""
    from seqil.mdp.actions import CandidateActions

    source, mask, _, _ = batch
    g = torch.Generator().manual_seed(5)
    bag = _Bag(torch.randint(3, V, (source.shape[0], 4), generator=g))
    assert isinstance(bag, CandidateActions)
    head = model.lm_head
    calls = []
    handle = head.register_forward_hook(lambda *_: calls.append(1))  # the full projection
    try:
        fast = roll_in(model, source, mask, max_length=5, eos_id=EOS, pad_id=PAD, action_mask=bag)
        assert not calls  # the candidate head replaced the full projection
        plain = roll_in(
            model, source, mask, max_length=5, eos_id=EOS, pad_id=PAD,
            action_mask=lambda src, prefix: bag(src, prefix),
        )  # fmt: skip
        assert calls  # a plain function is applied to the full projection
        model.final_logits_bias = torch.zeros(1, V)  # disables the candidate head
        slow = roll_in(model, source, mask, max_length=5, eos_id=EOS, pad_id=PAD, action_mask=bag)
    finally:
        handle.remove()
        del model.final_logits_bias
    assert model.lm_head is head
    assert torch.equal(fast.tokens, slow.tokens) and torch.equal(fast.tokens, plain.tokens)
    ids = torch.cat([bag.bag, torch.tensor([[EOS, PAD]]).expand(source.shape[0], -1)], dim=1)
    assert (fast.tokens[:, :, None] == ids[:, None, :]).any(-1).all()  # each row in its bag


def test_bad_arguments(model, batch) -> None:
    source, mask, _, _ = batch
    with pytest.raises(SeqilError, match="beta"):
        roll_in(model, source, mask, max_length=3, eos_id=EOS, pad_id=PAD, beta=1.5)
    with pytest.raises(SeqilError, match="needs an expert"):
        roll_in(model, source, mask, max_length=3, eos_id=EOS, pad_id=PAD, beta=0.5)
    with pytest.raises(SeqilError, match="mixing"):
        roll_in(model, source, mask, max_length=3, eos_id=EOS, pad_id=PAD, mixing="token")


@pytest.mark.parametrize("task_name", ["descramble", "ner"])
def test_task_candidates_give_the_same_roll_in(task_name) -> None:
    """A task's fixed candidate set (TaskActions) decodes exactly as its full [B, V] mask
    (greedy, the expert mixed in); sampled roll-ins stay inside the mask."""
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.batching import pad_batch
    from seqil.tasks import get_task

    task = get_task(task_name, max_source_length=12, max_target_length=12)
    train = task.load(split="train").select(range(16))
    tok = task.build_tokenizer(train)
    encoded = task.encode(train, tok)
    torch.manual_seed(0)
    net = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id).eval()
    source = pad_batch(encoded["input_ids"], tok.pad_token_id)
    refs = pad_batch([r[:-1] for r in encoded["labels"]], tok.pad_token_id)
    ref_lengths = torch.tensor([len(r) - 1 for r in encoded["labels"]])
    actions = TaskActions(task, tok, net.config.vocab_size)
    assert actions.candidates(source) is not None

    def full_mask(src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        return actions(src, prefix)  # a plain function: no candidate form

    def run(mask, sample: bool):
        return roll_in(
            net, source, (source != tok.pad_token_id).long(), max_length=12,
            eos_id=tok.eos_token_id, pad_id=tok.pad_token_id, action_mask=mask,
            expert=OracleExpert(task.oracle(tok), refs, ref_lengths, tok.eos_token_id),
            beta=0.3, sample=sample, generator=torch.Generator().manual_seed(7),
        )  # fmt: skip

    fast, slow = run(actions, False), run(full_mask, False)
    assert torch.equal(fast.tokens, slow.tokens)
    assert torch.equal(fast.from_expert, slow.from_expert)
    sampled = run(actions, True)
    for row in range(source.shape[0]):
        for t in range(int(sampled.lengths[row])):
            allowed = actions(source[row : row + 1], sampled.tokens[row : row + 1, :t])[0]
            assert allowed[sampled.tokens[row, t]], (row, t)


def test_per_row_sampling(model, batch) -> None:
    """sample=[B] bool: greedy rows equal the greedy roll-in, sampled rows differ from it."""
    source, mask, _, _ = batch
    both_source, both_mask = source.repeat(2, 1), mask.repeat(2, 1)
    rows = torch.arange(2 * source.shape[0]) < source.shape[0]
    mixed = roll_in(
        model, both_source, both_mask, max_length=9, eos_id=EOS, pad_id=PAD, sample=rows,
        generator=torch.Generator().manual_seed(0), temperature=5.0,
    )  # fmt: skip
    greedy = roll_in(model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD)
    n = source.shape[0]
    for row in range(n):
        length = int(greedy.lengths[row])
        assert mixed.tokens[n + row, :length].tolist() == greedy.tokens[row, :length].tolist()
    assert any(
        mixed.tokens[row, : int(greedy.lengths[row])].tolist()
        != greedy.tokens[row, : int(greedy.lengths[row])].tolist()
        for row in range(n)
    )


def test_given_encoder_states_replace_the_encoder_pass(model, batch, monkeypatch) -> None:
    """encoder_hidden: the decode reads the caller's states (detached), runs no encoder of
    its own, and draws what it draws from its own pass; a wrong shape is a clear error."""
    source, mask, _, _ = batch
    options = dict(max_length=9, eos_id=EOS, pad_id=PAD, sample=True, temperature=5.0)
    own = roll_in(model, source, mask, generator=torch.Generator().manual_seed(0), **options)
    with torch.no_grad():
        states = model.get_encoder()(input_ids=source, attention_mask=mask).last_hidden_state
    states = states.clone().requires_grad_()  # as an RL step's: the decode must not need it
    encoder = model.get_encoder()
    monkeypatch.setattr(encoder, "forward", lambda *a, **k: pytest.fail("encoder ran"))
    given = roll_in(
        model, source, mask, generator=torch.Generator().manual_seed(0),
        encoder_hidden=states, **options,
    )  # fmt: skip
    assert torch.equal(given.tokens, own.tokens) and torch.equal(given.lengths, own.lengths)
    with pytest.raises(SeqilError, match="encoder_hidden"):
        roll_in(model, source, mask, encoder_hidden=states[:, :3], **options)


def test_sample_categorical_matches_the_distribution() -> None:
    from seqil.mdp.rollin import sample_categorical

    probs = torch.tensor([[0.0, 0.5, 0.0, 0.3, 0.2], [1.0, 0.0, 0.0, 0.0, 0.0]])
    g = torch.Generator().manual_seed(0)
    draws = torch.stack([sample_categorical(probs, g) for _ in range(20000)])
    freq = torch.bincount(draws[:, 0], minlength=5).float() / 20000
    assert torch.allclose(freq, probs[0], atol=0.015)  # zero-probability ids never drawn
    assert (draws[:, 1] == 0).all()


@pytest.mark.parametrize(
    "options",
    [{}, {"beta": 0.5}, {"beta": 0.5, "mixing": "roll"}, {"beta": 1.0}, {"sample": True}],
    ids=["greedy", "mixed", "mixed-roll", "expert", "sampled"],
)
def test_stopping_late_changes_nothing(monkeypatch, model, batch, options) -> None:
    """On CUDA the loop learns that every row ended a few steps late (the flag is read
    asynchronously); the surplus steps of finished rows are trimmed: same roll-in."""
    from seqil.mdp import rollin

    source, mask, refs, lengths = batch
    stop = torch.tensor([3, 5, 2, 6, 4, 1])

    def stopping(src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        # Any token but padding before row b's stop, only EOS from there on.
        allowed = torch.ones(src.shape[0], V, dtype=torch.bool)
        allowed[:, PAD] = False
        allowed[prefix.shape[1] >= stop] = False
        allowed[:, EOS] = True
        return allowed

    def run():
        expert = OracleExpert(get_oracle("hamming", eos_id=EOS), refs, lengths, EOS)
        return roll_in(
            model, source, mask, max_length=12, eos_id=EOS, pad_id=PAD, expert=expert,
            action_mask=stopping, generator=torch.Generator().manual_seed(2), **options,
        )  # fmt: skip

    prompt = run()
    assert int(prompt.lengths.max()) < 12  # every row ends before max_length
    monkeypatch.setattr(rollin._EndWatch, "HOST_LAG", 3)  # noqa: SLF001
    late = run()
    for field in ("tokens", "lengths", "from_expert", "finished"):
        assert torch.equal(getattr(prompt, field), getattr(late, field)), field
    assert prompt.tokens.shape[1] == int(prompt.lengths.max())


# ---------------------------------------------------------------------- direct checks
def test_pure_expert_flags_only_the_actions_taken(model, batch) -> None:
    """from_expert is exactly the positions a row acted at (padding is no expert action)."""
    source, mask, refs, lengths = batch
    expert = OracleExpert(get_oracle("hamming", eos_id=EOS), refs, lengths, EOS)
    out = roll_in(
        model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD, expert=expert, beta=1.0
    )
    taken = torch.arange(out.tokens.shape[1])[None, :] < out.lengths[:, None]
    assert torch.equal(out.from_expert, taken)


def test_one_decoder_call_per_step(model, batch) -> None:
    """The roll-in stops at the step where the last row ends: as many decoder calls as the
    longest row's actions, not one more."""
    source, mask, _, _ = batch
    calls = []
    handle = model.get_decoder().register_forward_hook(lambda *args: calls.append(1))
    try:
        out = roll_in(model, source, mask, max_length=9, eos_id=EOS, pad_id=PAD)
    finally:
        handle.remove()
    assert len(calls) == int(out.lengths.max())


def test_sampling_divides_the_logits_by_the_temperature(model, batch, monkeypatch) -> None:
    """The first step's sampling distribution is softmax(z / τ) of the model's logits, for
    sample=True and for per-row sampling alike."""
    import seqil.mdp.rollin as rollin_module

    source, mask, _, _ = batch
    start = torch.full((source.shape[0], 1), PAD, dtype=torch.long)
    with torch.no_grad():
        logits = model(input_ids=source, attention_mask=mask, decoder_input_ids=start).logits
    want = torch.softmax(logits[:, 0] / 3.0, dim=-1)
    for sample in (True, torch.ones(source.shape[0], dtype=torch.bool)):
        seen: list[torch.Tensor] = []
        original = rollin_module.sample_categorical

        def spy(probs, generator, _original=original, _seen=seen):
            _seen.append(probs.detach().clone())
            return _original(probs, generator)

        monkeypatch.setattr(rollin_module, "sample_categorical", spy)
        roll_in(
            model, source, mask, max_length=3, eos_id=EOS, pad_id=PAD, sample=sample,
            temperature=3.0, generator=torch.Generator().manual_seed(0),
        )  # fmt: skip
        monkeypatch.setattr(rollin_module, "sample_categorical", original)
        assert torch.allclose(seen[0].reshape(want.shape), want, atol=1e-5)


def test_forced_prefixes_of_different_lengths_end_where_they_say(model, batch) -> None:
    """Row b's first forced_lengths[b] actions are forced, and not one more: the forced
    token (9) is outside the mask, so the policy never picks it itself."""
    source, mask, _, _ = batch
    n = source.shape[0]

    def not_nine(src: torch.Tensor, prefix: torch.Tensor) -> torch.Tensor:
        allowed = torch.ones(src.shape[0], V, dtype=torch.bool)
        allowed[:, [PAD, 9]] = False
        return allowed

    forced_lengths = torch.tensor([0, 1, 2, 3, 1, 0])[:n]
    out = roll_in(
        model, source, mask, max_length=6, eos_id=EOS, pad_id=PAD, action_mask=not_nine,
        forced=torch.full((n, 3), 9), forced_lengths=forced_lengths,
    )  # fmt: skip
    for row in range(n):
        k = int(forced_lengths[row])
        assert out.tokens[row, :k].tolist() == [9] * k
        assert 9 not in out.tokens[row, k : int(out.lengths[row])].tolist(), row


def test_state_masks_read_each_state_at_its_own_step(batch) -> None:
    """state_masks(...)[:, t] is the mask of the state prefix[:, :t], for a candidate-set
    mask whose EOS depends on the step (allowed from the third action on)."""
    from seqil.mdp.actions import state_masks

    source, _, refs, _ = batch
    bag = _Bag(refs[:, :4])
    masks = state_masks(bag, source, refs, refs.shape[1], V)
    for t in range(refs.shape[1]):
        assert torch.equal(masks[:, t], bag(source, refs[:, :t])), t
