"""ExposureBiasCallback inside a plain Seq2SeqTrainer."""

from __future__ import annotations

import numpy as np
import pytest
from transformers import Seq2SeqTrainer, Seq2SeqTrainingArguments, TrainerCallback

from seqil.algorithms.data import Collator
from seqil.callbacks import PREFIX, ExposureBiasCallback
from seqil.errors import SeqilError
from seqil.models import build_default_model
from seqil.tasks import get_task


class Recorder(TrainerCallback):
    """Stands in for a report_to integration: keeps whatever reaches on_log."""

    def __init__(self) -> None:
        self.logs: list[dict] = []

    def on_log(self, args, state, control, logs=None, **kwargs):
        self.logs.append(dict(logs or {}))


def test_exposure_figures_reach_the_logs(tmp_path) -> None:
    task = get_task("ner")
    train_raw = task.load(split="train").select(range(64))
    dev_raw = task.load(split="validation")
    tok = task.build_tokenizer(train_raw)
    model = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id)
    args = Seq2SeqTrainingArguments(
        output_dir=str(tmp_path), max_steps=6, eval_strategy="steps", eval_steps=3,
        per_device_train_batch_size=16, learning_rate=3e-3, report_to=[], save_strategy="no",
        disable_tqdm=True, seed=0, use_cpu=True,
    )  # fmt: skip
    callback = ExposureBiasCallback(task, tok, dev_raw, max_examples=24)
    recorder = Recorder()
    trainer = Seq2SeqTrainer(
        model=model, args=args,
        train_dataset=task.encode(train_raw, tok).select_columns(["input_ids", "labels"]),
        eval_dataset=task.encode(dev_raw.select(range(24)), tok).select_columns(
            ["input_ids", "labels"]
        ),
        data_collator=Collator(tok.pad_token_id), callbacks=[recorder],
    )  # fmt: skip
    callback.attach(trainer)
    trainer.train()
    logged = [log for log in recorder.logs if any(k.startswith(PREFIX) for k in log)]
    assert len(logged) == 2  # steps 3 and 6
    for key in ("tf_error", "fr_error", "error_gap", "tf_nll", "regret", "greedy_span_f1"):
        assert PREFIX + key in logged[-1], key
    assert [h["step"] for h in callback.history] == [3.0, 6.0]
    # The last logged figures are those of the final model.
    trainer.model.train()
    again = callback.figures(trainer.model)
    assert trainer.model.training  # the training mode is restored
    for key, value in again.items():
        assert logged[-1][PREFIX + key] == pytest.approx(value), key
    metrics = trainer.evaluate()
    assert metrics[PREFIX + "fr_error"] == pytest.approx(again["fr_error"])


def test_needs_the_loaded_split() -> None:
    task = get_task("ner")
    raw = task.load(split="validation")
    tok = task.build_tokenizer(raw)
    with pytest.raises(SeqilError, match="references"):
        ExposureBiasCallback(task, tok, task.encode(raw, tok).remove_columns(["references"]))
    with pytest.raises(SeqilError, match="max_examples"):
        ExposureBiasCallback(task, tok, raw, max_examples=0)


# ---------------------------------------------------------------------- training callbacks
def _readme_block(marker: str) -> str:
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    return next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if marker in b)


def test_the_readme_script_runs_dagger_and_logs_exposure(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(_readme_block("DAggerCallback(task, tokenizer, dataset"), namespace)
    dagger, exposure, dataset = namespace["dagger"], namespace["exposure"], namespace["dataset"]
    references = len(dataset.references)
    # 3 epochs: rounds after epochs 1 and 2; epoch 3's would train nothing, so it is skipped.
    assert dataset.rounds == 2 and [e["beta"] for e in dagger.log] == [0.5, 0.25]
    assert dagger.skipped == [namespace["trainer"].state.max_steps]
    assert len(dataset) > references  # one trajectory per input per round
    assert len(exposure.history) == 3
    history = namespace["trainer"].state.log_history
    assert any("eval_exposure/fr_error" in h for h in history)
    assert any("dagger/round" in h for h in history)
    # The aggregated labels are the oracle's actions on the roll-in's prefixes.
    task, tokenizer = namespace["task"], namespace["tokenizer"]
    row = next(r for r in dataset.rows if r["round"] == 1)
    oracle = task.oracle(tokenizer)
    reference = next(
        r["labels"][:-1] for r in dataset.references if list(r["input_ids"]) == row["input_ids"]
    )
    prefix = row["decoder_input_ids"][1:]
    for t, label in enumerate(row["labels"]):
        if label >= 0:
            assert label in oracle.optimal_actions(prefix[:t], reference), t
    # compute_metrics_for's figures are the masked greedy decode's (seqil evaluate's), not
    # the unmasked teacher-forced logits' (token τ ≈ −0.99 there, every epoch).
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.batching import strip_reference
    from seqil.mdp.rollin import decode_dataset

    trainer = namespace["trainer"]
    model, eos, pad = trainer.model, tokenizer.eos_token_id, tokenizer.pad_token_id
    encoded = trainer.eval_dataset
    outputs = decode_dataset(
        model, TaskActions(task, tokenizer, model.config.vocab_size), encoded,
        max_length=task.max_target_length, eos_id=eos, pad_id=pad, batch_size=64, progress=False,
    )  # fmt: skip
    references = [strip_reference(x, eos, pad) for x in encoded["labels"]]
    tau = float(np.mean(task.token_scores(outputs, references)["token_kendall_tau"]))
    logged = [h["eval_token_kendall_tau"] for h in history if "eval_token_kendall_tau" in h]
    assert len(logged) == 3 and logged[-1] == pytest.approx(tau, abs=1e-9)
    assert tau > -0.5


def test_the_readme_exposure_snippet_runs_as_written(tmp_path, monkeypatch) -> None:
    """It used to hand the Trainer the raw splits (texts), which it cannot batch."""
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(_readme_block("callback = ExposureBiasCallback(task, tokenizer, dev"), namespace)
    history = namespace["trainer"].state.log_history
    logged = [h for h in history if "eval_exposure/fr_error" in h]
    assert len(logged) == 2 and 0 <= logged[-1]["eval_exposure/fr_error"] <= 1


class SpyCollator:
    """The engine's collator, remembering which rounds each batch drew from."""

    def __init__(self, pad_id: int) -> None:
        self.inner = Collator(pad_id)
        self.rounds: list[list[int]] = []

    def __call__(self, features):
        self.rounds.append([f["round"] for f in features])
        return self.inner(features)


def _tiny(task_name: str, tmp_path, **args):
    task = get_task(task_name)
    train = task.load(split="train").select(range(96))
    tok = task.build_tokenizer(train)
    model = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id)
    options = dict(
        output_dir=str(tmp_path), per_device_train_batch_size=16, learning_rate=1e-2,
        report_to=[], save_strategy="no", disable_tqdm=True, seed=0, logging_steps=2,
        use_cpu=True,
    )  # fmt: skip
    options.update(args)
    return task, train, tok, model, Seq2SeqTrainingArguments(**options)


def test_dagger_rows_are_trained_on_from_the_next_epoch(tmp_path) -> None:
    from seqil.callbacks import AggregatedDataset, DAggerCallback, SeqilSeq2SeqTrainer

    # remove_unused_columns=False keeps the rows' "round" key for the spy collator.
    task, train, tok, model, args = _tiny(
        "descramble", tmp_path, num_train_epochs=3, remove_unused_columns=False
    )
    dataset = AggregatedDataset(task.encode(train, tok), start_id=tok.pad_token_id)
    spy = SpyCollator(tok.pad_token_id)
    trainer = SeqilSeq2SeqTrainer(model=model, args=args, train_dataset=dataset, data_collator=spy)
    DAggerCallback(task, tok, dataset, every_steps=6, examples_per_round=32, beta=0.0).attach(
        trainer
    )
    trainer.train()
    steps_per_epoch = 96 // 16
    # Steps 6 and 12 collect; step 18 is the last, so its round is skipped.
    assert dataset.rounds == 2 and len(dataset) == 96 + 2 * 32
    first_epoch = [r for batch in spy.rounds[:steps_per_epoch] for r in batch]
    later = [r for batch in spy.rounds[steps_per_epoch:] for r in batch]
    assert set(first_epoch) == {0}  # nothing collected yet when epoch 1 was drawn
    assert any(r > 0 for r in later)  # DAgger rows are part of training afterwards


def test_scheduled_sampling_callback_rewrites_batches(tmp_path) -> None:
    import math
    from collections import Counter

    from seqil.callbacks import ScheduledSamplingCallback, SeqilSeq2SeqTrainer

    task, train, tok, model, args = _tiny("descramble", tmp_path, max_steps=8)
    encoded = task.encode(train, tok).select_columns(["input_ids", "labels"])
    trainer = SeqilSeq2SeqTrainer(
        model=model, args=args, train_dataset=encoded, data_collator=Collator(tok.pad_token_id)
    )
    epsilon = 0.5
    callback = ScheduledSamplingCallback(task, tok, start=epsilon, end=epsilon).attach(trainer)
    assert callback.options.labels_from == "oracle"  # the default: consistent targets
    counts = {"model": 0, "gold": 0}
    eos, pad = tok.eos_token_id, tok.pad_token_id

    references = []

    def before(trainer, model, inputs):
        references.append(inputs["labels"].clone())
        return inputs

    def spy(trainer, model, inputs):
        # The hook replaced the labels by the oracle's: the gold inputs are the reference's.
        labels, decoder = references[-1], inputs["decoder_input_ids"]
        gold = model.prepare_decoder_input_ids_from_labels(labels=labels)
        from_model = callback.hook.last_from_model
        content = ((labels != -100) & (labels != eos)).sum(1)
        for b in range(labels.shape[0]):
            m = int(content[b])
            # A reachable descrambling prefix: source-bag words, no count exceeded.
            bag = Counter(t for t in inputs["input_ids"][b].tolist() if t not in (pad, eos))
            used = Counter(decoder[b, 1 : m + 1].tolist())
            assert not used - bag and sum(used.values()) == m, b
            # A gold position holds y_t unless the mixed prefix has already used it up.
            reference, row = gold[b, 1 : m + 1].tolist(), decoder[b, 1 : m + 1].tolist()
            for t in range(m):
                if not from_model[b, t]:
                    left = Counter(reference)[reference[t]] - Counter(row[:t])[reference[t]]
                    assert row[t] == reference[t] or left == 0, (b, t)
            counts["model"] += int(from_model[b, :m].sum())
            counts["gold"] += m - int(from_model[b, :m].sum())
            assert not from_model[b, m:].any()
        return inputs

    trainer.seqil_input_hooks.insert(0, before)
    trainer.seqil_input_hooks.append(spy)  # runs after the scheduled-sampling hook
    trainer.train()
    n = counts["model"] + counts["gold"]
    share = counts["gold"] / n  # ≈ 8 batches × 16 rows × ~10 words
    assert n > 500 and abs(share - epsilon) <= 4 * math.sqrt(epsilon * (1 - epsilon) / n)
    logged = [h["scheduled_sampling/epsilon"] for h in trainer.state.log_history if "loss" in h]
    assert logged and all(e == epsilon for e in logged)
    assert callback.hook.last_epsilon == epsilon


def test_rl_loss_callback_in_a_plain_script(tmp_path, monkeypatch) -> None:
    import sys
    import textwrap

    from seqil.callbacks import RLLossCallback, SeqilSeq2SeqTrainer

    (tmp_path / "cb_rewards.py").write_text(
        textwrap.dedent(
            """
            def person(prompts, completions, completion_ids, **columns):
                return [sum(t == "B-person" for t in c.split()) / max(len(c.split()), 1)
                        for c in completions]
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("cb_rewards", None)
    task, train, tok, model, args = _tiny("ner", tmp_path, max_steps=30)
    encoded = task.encode(train, tok).select_columns(["input_ids", "labels"])
    trainer = SeqilSeq2SeqTrainer(
        model=model, args=args, train_dataset=encoded, data_collator=Collator(tok.pad_token_id)
    )
    RLLossCallback(task, tok, gamma=1.0, reward="cb_rewards:person", baseline="batch_mean").attach(
        trainer
    )
    trainer.train()
    rewards = [h["rl/reward"] for h in trainer.state.log_history if "rl/reward" in h]
    assert rewards[-1] > 0.8 > rewards[0], rewards  # the policy learnt to emit the tag
    with pytest.raises(SeqilError, match="SeqilTrainerMixin"):
        RLLossCallback(task, tok).attach(Seq2SeqTrainer(model=model, args=args))
    with pytest.raises(SeqilError, match="unknown RL option"):
        RLLossCallback(task, tok, rewardz="rougeL")


def test_rl_callback_refuses_an_unknown_reward_when_built() -> None:
    """It used to construct and fail only at ``.attach()``, as its docstring said it would not."""
    from seqil.callbacks import RLLossCallback
    from seqil.tasks import get_task

    task = get_task("ner")
    with pytest.raises(SeqilError, match="unknown reward 'nosuch'; expected one of: .*rougeL"):
        RLLossCallback(task, None, reward="nosuch")
    with pytest.raises(SeqilError, match="unknown reward 'nosuch'"):
        RLLossCallback(task, None, reward="rougeL:0.5,nosuch:0.5")
    assert RLLossCallback(task, None, reward="rougeL:0.5,cb_rewards:person:0.5").options


def test_dagger_callback_rounds_never_share_a_seed_stream(monkeypatch) -> None:
    """Round i of seed s and round j of seed s' draw different streams whenever (s, i) ≠
    (s', j) — with seed + i, round 2 of seed 0 replayed round 1 of seed 1."""
    import seqil.algorithms.imitation.dagger as dagger_module
    from seqil.callbacks import AggregatedDataset, DAggerCallback

    task = get_task("ner")
    train = task.load(split="train").select(range(16))
    tok = task.build_tokenizer(train)
    model = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id)
    args = Seq2SeqTrainingArguments(output_dir="unused", report_to=[], use_cpu=True)
    seeds: dict[tuple[int, int], int] = {}
    subsets: dict[tuple[int, int], tuple] = {}

    def fake_collect(prepared, inputs, *, seed, **kwargs):
        calls.append((seed, tuple(tuple(x) for x in inputs["input_ids"])))
        return inputs.select(range(0))  # an empty round: nothing to train here

    # The callback runs the learner's own round (dagger.collect_round -> collect).
    monkeypatch.setattr(dagger_module, "collect", fake_collect)
    for seed in (0, 1, 2):
        dataset = AggregatedDataset(task.encode(train, tok), start_id=tok.pad_token_id)
        callback = DAggerCallback(task, tok, dataset, examples_per_round=8, seed=seed)
        for _ in range(3):
            calls: list[tuple[int, tuple]] = []
            round_index = callback.collect_round(model, args)
            seeds[seed, round_index], subsets[seed, round_index] = calls[0]
    assert len(set(seeds.values())) == len(seeds) == 9
    assert len(set(subsets.values())) == len(subsets)


# ---------------------------------------------------------------------- the usual HF way
def test_callbacks_passed_to_the_trainer_log_to_report_to(tmp_path) -> None:
    """`Trainer(callbacks=[ExposureBiasCallback(...), DAggerCallback(...)])` used to log
    nothing: only `.attach(trainer)` gave them a trainer to log through."""
    from seqil.callbacks import AggregatedDataset, DAggerCallback

    task, train, tok, model, args = _tiny(
        "descramble", tmp_path, max_steps=4, eval_strategy="steps", eval_steps=2
    )
    dataset = AggregatedDataset(task.encode(train, tok), start_id=tok.pad_token_id)
    dev = task.load(split="validation")
    exposure = ExposureBiasCallback(task, tok, dev, max_examples=8)
    dagger = DAggerCallback(task, tok, dataset, every_steps=2, examples_per_round=8)
    recorder = Recorder()
    trainer = Seq2SeqTrainer(
        model=model, args=args, train_dataset=dataset, data_collator=Collator(tok.pad_token_id),
        eval_dataset=task.encode(dev.select(range(8)), tok).select_columns(["input_ids", "labels"]),
        callbacks=[recorder, exposure, dagger],
    )  # fmt: skip
    assert exposure.trainer is trainer and dagger.trainer is trainer
    trainer.train()
    assert any(PREFIX + "fr_error" in log for log in recorder.logs)
    assert any("dagger/round" in log for log in recorder.logs)
    # Step 2 collects; step 4 is the last, so its round would train nothing: skipped.
    assert dataset.rounds == 1 and dagger.skipped == [4]


def test_an_aggregated_dataset_needs_seqils_collator(tmp_path) -> None:
    from transformers import DataCollatorForSeq2Seq

    from seqil.callbacks import AggregatedDataset, DAggerCallback

    task, train, tok, model, args = _tiny("descramble", tmp_path, max_steps=2)
    dataset = AggregatedDataset(task.encode(train, tok), start_id=tok.pad_token_id)
    with pytest.raises(SeqilError, match=r"needs seqil's collator.*Collator\(tokenizer"):
        Seq2SeqTrainer(
            model=model, args=args, train_dataset=dataset,
            data_collator=DataCollatorForSeq2Seq(tok, model=model),
            callbacks=[DAggerCallback(task, tok, dataset)],
        )  # fmt: skip


def test_callback_options_are_checked_when_built() -> None:
    from seqil.callbacks import AggregatedDataset, DAggerCallback

    task = get_task("descramble")
    train = task.load(split="train").select(range(4))
    tok = task.build_tokenizer(train)
    dataset = AggregatedDataset(task.encode(train, tok), start_id=tok.pad_token_id)
    for beta in (1.5, -0.1, lambda i: 2.0):
        with pytest.raises(SeqilError, match=r"outside \[0, 1\]"):
            DAggerCallback(task, tok, dataset, beta=beta)
    with pytest.raises(SeqilError, match="beta must be a number"):
        DAggerCallback(task, tok, dataset, beta="high")
    with pytest.raises(SeqilError, match="mixing"):
        DAggerCallback(task, tok, dataset, mixing="per-token")
    # A split of another task: NER rows are no descrambling examples, and the reverse.
    ner = get_task("ner")
    ner_dev = ner.load(split="validation")
    with pytest.raises(SeqilError, match="not a descramble example"):
        ExposureBiasCallback(task, tok, ner_dev)
    with pytest.raises(SeqilError, match="not a ner example"):
        ExposureBiasCallback(ner, ner.build_tokenizer(ner_dev), task.load(split="validation"))
