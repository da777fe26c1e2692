"""The Hugging Face doors: every metric as a local ``evaluate`` module, and a Trainer's
``compute_metrics`` for a task.

``evaluate`` is imported and every module loaded once for the whole file (a module-scoped
fixture): the import alone takes seconds.
"""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from seqil.errors import SeqilError, UnknownNameError
from seqil.metrics import (
    compute_metrics_for,
    evaluate_module,
    evaluate_module_path,
    get_metric,
    list_metrics,
)
from seqil.metrics.ordering import kendall_tau
from seqil.tasks import get_task

REPO_ROOT = Path(__file__).resolve().parents[2]
TAG_METRICS = ("span_f1", "span_margin")

# Tag inputs in every form span_f1 / span_margin take: tag strings, tag lists, one or
# several references (several: a list of tag strings or of tag lists).
TAG_PREDICTIONS = [
    "B-PER I-PER O O B-LOC",
    "O O B-ORG I-ORG O",
    "B-MISC O O O",
    "O O O",
    "B-LOC I-LOC I-LOC O B-PER",
    "O B-PER O B-PER",
]
TAG_REFERENCES = [
    "B-PER I-PER O O B-LOC",
    "O O B-ORG O O",
    "O O O O",
    "O B-LOC O",
    "B-LOC I-LOC O O B-PER",
    "O B-PER I-PER B-PER",
]
TAG_MULTI = [
    [TAG_REFERENCES[0], "B-PER O O O B-LOC"],
    [TAG_REFERENCES[1]],
    [TAG_REFERENCES[2], "B-MISC O O O", "O O O O"],
    [TAG_REFERENCES[3], "O O O"],
    [TAG_REFERENCES[4]],
    [TAG_REFERENCES[5], "O B-PER O B-PER"],
]
# Descrambling: predicted word orders against the sentence (and a second valid order).
ORDER_REFERENCES = [
    "the cat sat on the mat",
    "we propose a new method",
    "prices rose by 3.5 % in March",
    "a b c d e",
    "the model is trained with reinforcement learning",
]
ORDER_PREDICTIONS = [
    "the cat sat on the mat",
    "we propose method a new",
    "in March prices rose by 3.5 %",
    "e d c b a",
    "the model is trained with learning reinforcement",
]
ORDER_MULTI = [
    [ORDER_REFERENCES[0]],
    [ORDER_REFERENCES[1], "a new method we propose"],
    [ORDER_REFERENCES[2], "in March prices rose by 3.5 %"],
    [ORDER_REFERENCES[3], "b a c d e"],
    [ORDER_REFERENCES[4]],
]


def _cases(name: str, pairs: list[tuple[str, list[str]]]) -> list[tuple[list, list]]:
    """(predictions, references) inputs for metric ``name``: one and several references."""
    if name in TAG_METRICS:
        return [
            (TAG_PREDICTIONS, TAG_REFERENCES),
            (TAG_PREDICTIONS, TAG_MULTI),
            ([p.split() for p in TAG_PREDICTIONS], [r.split() for r in TAG_REFERENCES]),
            ([p.split() for p in TAG_PREDICTIONS], [[r.split() for r in m] for m in TAG_MULTI]),
        ]
    if name == "token_accuracy":  # its natural input is tag strings, but any text works
        text = [p for p, _ in pairs], [r for _, r in pairs]
        return [(TAG_PREDICTIONS, TAG_REFERENCES), (TAG_PREDICTIONS, TAG_MULTI), text]
    predictions = [p for p, _ in pairs]
    text = [(predictions, [r[0] for _, r in pairs]), (predictions, [r for _, r in pairs])]
    order = [(ORDER_PREDICTIONS, ORDER_REFERENCES), (ORDER_PREDICTIONS, ORDER_MULTI)]
    if name == "kendall_tau":
        return order
    if name == "exact_match":
        return order + text
    return text


# ---------------------------------------------------------------------- evaluate modules
@pytest.fixture(scope="module")
def modules(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Every metric's evaluate module, loaded with the network refused.

    Any connection attempt during ``import evaluate`` / ``evaluate.load`` is recorded (and
    fails at once instead of waiting on the unreachable hub).
    """
    attempts: list[tuple] = []

    def refuse(self, address, *args, **kwargs):  # noqa: ANN001 — socket's own signature
        attempts.append(address)
        raise OSError(f"test: network refused ({address})")

    cache = tmp_path_factory.mktemp("evaluate-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(socket.socket, "connect", refuse)
        patch.setattr(socket.socket, "connect_ex", refuse)
        loaded = {name: evaluate_module(name, cache_dir=str(cache)) for name in list_metrics()}
    assert attempts == [], f"loading local evaluate modules tried the network: {attempts}"
    return loaded


def test_every_metric_has_a_module_folder_with_its_script() -> None:
    hf = Path(evaluate_module_path("bleu")).parent
    folders = sorted(p.name for p in hf.iterdir() if p.is_dir() and p.name != "__pycache__")
    assert folders == list_metrics()
    for name in list_metrics():
        folder = Path(evaluate_module_path(name))
        assert folder.is_absolute()  # a relative "bleu" would be a hub name to evaluate
        assert (folder / f"{name}.py").is_file()


def test_the_module_scripts_ship_in_the_package() -> None:
    # setuptools' find (pyproject: packages.find include seqil*) ships .py files of
    # packages only; every module folder must be one, or wheels would lack its script.
    from setuptools import find_packages

    packages = set(find_packages(str(REPO_ROOT), include=["seqil*"]))
    assert {f"seqil.metrics.hf.{name}" for name in list_metrics()} <= packages


@pytest.mark.parametrize("name", list_metrics())
def test_module_equals_get_metric(modules: dict, pairs, name: str) -> None:
    module = modules[name]
    assert module.name == name
    for predictions, references in _cases(name, pairs):
        expected = get_metric(name).compute(predictions, references)
        got = module.compute(predictions=predictions, references=references)
        assert got == expected
        assert all(isinstance(v, float) for v in got.values())
    # Inputs on which the metric is neither 0 nor perfect: the equality is not vacuous.
    scores = get_metric(name).compute(*_cases(name, pairs)[0])
    if name == "span_margin":  # TP − ½(FP + FN): unbounded; some of each
        assert scores["span_tp"] > 0 and scores["span_fp"] + scores["span_fn"] > 0
    else:
        assert 0 < scores[name] < (100 if name in ("bleu", "chrf") else 1)


def test_module_add_batch_then_compute(modules: dict, pairs) -> None:
    predictions, references = [p for p, _ in pairs], [r for _, r in pairs]
    module = modules["rougeL"]
    for start in range(0, len(predictions), 7):
        module.add_batch(
            predictions=predictions[start : start + 7], references=references[start : start + 7]
        )
    assert module.compute() == get_metric("rougeL").compute(predictions, references)


def test_metric_options_at_load_and_at_compute(modules: dict, pairs, tmp_path) -> None:
    predictions, references = [p for p, _ in pairs], [r for _, r in pairs]
    chars = evaluate_module("bleu", tokenize="char", cache_dir=str(tmp_path))
    expected = get_metric("bleu", tokenize="char").compute(predictions, references)
    assert expected != get_metric("bleu").compute(predictions, references)
    assert chars.compute(predictions=predictions, references=references) == expected
    # An option given to compute applies to that call only.
    plain = modules["bleu"]
    assert plain.compute(predictions=predictions, references=references, tokenize="char") == (
        expected
    )
    assert plain.compute(predictions=predictions, references=references) == get_metric(
        "bleu"
    ).compute(predictions, references)
    unstemmed = get_metric("rouge1", use_stemmer=False).compute(predictions, references)
    assert (
        evaluate_module("rouge1", use_stemmer=False, cache_dir=str(tmp_path)).compute(
            predictions=predictions, references=references
        )
        == unstemmed
    )


def test_bad_names_and_options_are_seqil_errors(modules: dict) -> None:
    with pytest.raises(UnknownNameError, match="unknown metric 'bleurt'"):
        evaluate_module_path("bleurt")
    with pytest.raises(UnknownNameError, match="unknown metric 'rouge'"):
        evaluate_module("rouge")
    with pytest.raises(SeqilError, match="has no option 'max_length'"):
        evaluate_module("gleu", max_length=3)
    # The seqil metric's own input checks still speak through the module.
    with pytest.raises(SeqilError, match="empty list of references"):
        modules["exact_match"].compute(predictions=["a b"], references=[[]])


def test_import_is_cheap_and_loading_works_offline(tmp_path) -> None:
    # import seqil.metrics never imports evaluate; with every offline switch set, a local
    # module still loads (and does not wait on the network: the timeout would fail it).
    code = (
        "import sys\n"
        "import seqil.metrics as m\n"
        "assert 'evaluate' not in sys.modules and 'datasets' not in sys.modules\n"
        "module = m.evaluate_module('exact_match', cache_dir=sys.argv[1])\n"
        "print(module.compute(predictions=['a b', 'c'], references=[['x', 'a  b'], 'd']))\n"
    )
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_EVALUATE_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
    }
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "{'exact_match': 0.5}"


# ---------------------------------------------------------------------- compute_metrics_for
@pytest.fixture(scope="module")
def ner():
    task = get_task("ner")
    train = task.load(split="train").select(range(200))
    tokenizer = task.build_tokenizer(train)
    return task, tokenizer, train.select(range(24))


@pytest.fixture(scope="module")
def descramble():
    task = get_task("descramble")
    train = task.load(split="train").select(range(200))
    tokenizer = task.build_tokenizer(train)
    return task, tokenizer, train.select(range(24))


def _corrupt_tags(target: str, rng: random.Random, labels: list[str]) -> str:
    tags = target.split()
    for i in range(len(tags)):
        if rng.random() < 0.3:
            tags[i] = rng.choice(labels)
    return " ".join(tags)


def _swap_words(sentence: str, rng: random.Random) -> str:
    words = sentence.split()
    if len(words) > 2:
        i, j = rng.sample(range(len(words)), 2)
        words[i], words[j] = words[j], words[i]
    return " ".join(words)


def _ids(tokenizer, text: str) -> list[int]:
    """``text``'s encoded content tokens (the final EOS dropped)."""
    return tokenizer(text_target=text)["input_ids"][:-1]


def _labels(tokenizer, targets: list[str]) -> np.ndarray:
    """Encoded targets (ending in EOS) padded with -100, as the Trainer gathers them."""
    rows = tokenizer(text_target=targets)["input_ids"]
    width = max(len(r) for r in rows) + 3  # + the padding of a longer batch elsewhere
    out = np.full((len(rows), width), -100, dtype=np.int64)
    for i, row in enumerate(rows):
        out[i, : len(row)] = row
    return out


def _generated(tokenizer, texts: list[str], start: int, rng: random.Random) -> np.ndarray:
    """What ``predict_with_generate`` gathers: [start] + output + EOS, then junk a model may
    emit after EOS, pad within a batch and -100 between batches."""
    pad = tokenizer.pad_token_id
    rows = [[start, *tokenizer(text_target=t)["input_ids"]] for t in texts]
    vocab = len(tokenizer)
    rows = [r + [rng.randrange(3, vocab) for _ in range(rng.randrange(3))] for r in rows]
    width = max(len(r) for r in rows) + 2
    out = np.full((len(rows), width + 2), -100, dtype=np.int64)
    for i, row in enumerate(rows):
        batch_width = width if i < len(rows) // 2 else width + 2
        out[i, :batch_width] = pad
        out[i, : len(row)] = row
    return out


def _logits(tokenizer, texts: list[str], labels: np.ndarray, rng: random.Random) -> np.ndarray:
    """Teacher-forced logits whose argmax at the labelled positions spells ``texts`` (one
    token per label, EOS included), and noise beyond them: what a model predicts on the
    padding of a shorter row in its batch (argmax: any token, pad rarely)."""
    vocab = len(tokenizer)
    noise = np.random.default_rng(rng.randrange(2**32))
    logits = noise.normal(size=(*labels.shape, vocab)).astype(np.float32)
    for i, text in enumerate(texts):
        ids = tokenizer(text_target=text)["input_ids"]
        width = int((labels[i] != -100).sum())
        assert len(ids) == width
        logits[i, np.arange(width), ids] += 20.0
    return logits


def test_compute_metrics_for_generated_ids(ner) -> None:
    task, tokenizer, rows = ner
    rng = random.Random(0)
    targets = list(rows["target"])
    predictions = [_corrupt_tags(t, rng, task.label_names) for t in targets]
    expected = task.compute_metrics(predictions, [[t] for t in targets])
    assert 0 < expected["span_f1"] < 1 and 0 < expected["exact_match"] < 1
    compute = compute_metrics_for(task, tokenizer)
    from transformers import EvalPrediction

    generated = _generated(tokenizer, predictions, tokenizer.pad_token_id, rng)
    labels = _labels(tokenizer, targets)
    got = compute(EvalPrediction(predictions=generated, label_ids=labels))
    assert got == expected
    assert set(got) == {"span_f1", "span_precision", "span_recall", "token_accuracy"} | {
        "exact_match"
    }
    assert compute((generated, labels)) == expected  # a plain pair works too


@pytest.mark.parametrize("which", ["ner", "descramble"])
def test_compute_metrics_for_logits(request, which: str) -> None:
    task, tokenizer, rows = request.getfixturevalue(which)
    rng = random.Random(1)
    targets = list(rows["target"])
    if which == "ner":
        predictions = [_corrupt_tags(t, rng, task.label_names) for t in targets]
        extra = "B-person"
    else:
        predictions = [_swap_words(t, rng) if i % 2 else t for i, t in enumerate(targets)]
        extra = "the"
    labels = _labels(tokenizer, targets)
    logits = _logits(tokenizer, predictions, labels, rng)
    # Row 0 misses EOS (a token where the reference ends): the prediction is the tokens up
    # to the last labelled position, not the noise after it.
    end = int((labels[0] != -100).sum()) - 1
    logits[0, end, tokenizer.convert_tokens_to_ids(extra)] += 100.0
    predictions[0] += " " + extra
    expected = task.compute_metrics(predictions, [[t] for t in targets])
    compute = compute_metrics_for(task, tokenizer)
    from transformers import EvalPrediction

    got = compute(EvalPrediction(predictions=logits, label_ids=labels))
    assert {k: v for k, v in got.items() if k != "token_kendall_tau"} == expected
    # A model with several outputs: the Trainer passes a tuple, logits first.
    encoder_states = np.zeros((len(targets), 5, 8), dtype=np.float32)
    assert compute(EvalPrediction(predictions=(logits, encoder_states), label_ids=labels)) == got
    import torch

    assert compute((torch.from_numpy(logits), torch.from_numpy(labels))) == got


def test_compute_metrics_for_adds_token_scores(descramble) -> None:
    task, tokenizer, rows = descramble
    rng = random.Random(2)
    targets = list(rows["target"])
    predictions = [_swap_words(t, rng) if i % 2 else t for i, t in enumerate(targets)]
    expected = task.compute_metrics(predictions, [[t] for t in targets])
    taus = [
        kendall_tau(_ids(tokenizer, p), _ids(tokenizer, t))
        for p, t in zip(predictions, targets, strict=True)
    ]
    expected["token_kendall_tau"] = float(np.mean(taus))
    assert 0 < expected["exact_match"] < 1 and 0 < expected["token_kendall_tau"] < 1
    labels = _labels(tokenizer, targets)
    generated = _generated(tokenizer, predictions, tokenizer.pad_token_id, rng)
    got = compute_metrics_for(task, tokenizer)((generated, labels))
    assert got.keys() == expected.keys()
    assert got == pytest.approx(expected, abs=1e-12)


def test_a_decoder_start_other_than_pad_is_stripped(ner) -> None:
    task, tokenizer, rows = ner
    rng = random.Random(3)
    targets = list(rows["target"])
    eos = tokenizer.eos_token_id
    generated = _generated(tokenizer, targets, eos, rng)  # BART-style: decoding starts at EOS
    labels = _labels(tokenizer, targets)
    fixed = compute_metrics_for(task, tokenizer, decoder_start_token_id=eos)((generated, labels))
    assert fixed["exact_match"] == 1.0 and fixed["span_f1"] == 1.0
    unaware = compute_metrics_for(task, tokenizer)((generated, labels))
    assert unaware["exact_match"] == 0.0  # every output would read as empty


def test_compute_metrics_for_bad_input(ner) -> None:
    task, tokenizer, rows = ner
    with pytest.raises(SeqilError, match=r"seqil\.tasks\.get_task\('ner'\)"):
        compute_metrics_for("ner", tokenizer)
    with pytest.raises(SeqilError, match="needs a seqil task"):
        compute_metrics_for(object(), tokenizer)
    with pytest.raises(SeqilError, match="needs the tokenizer"):
        compute_metrics_for(get_task("ner"))
    compute = compute_metrics_for(task)  # task.tokenizer, set by build_tokenizer
    labels = _labels(tokenizer, list(rows["target"]))
    with pytest.raises(SeqilError, match="gave no label_ids"):
        compute((labels, None))
    with pytest.raises(SeqilError, match="3 predictions but 24 label rows"):
        compute((labels[:3], labels))
    with pytest.raises(SeqilError, match="got an array of 1 dimension"):
        compute((labels[:, 0], labels))


def test_compute_metrics_for_in_a_generating_trainer(ner, tmp_path) -> None:
    # The real EvalPrediction of Seq2SeqTrainer(predict_with_generate=True): the decoder
    # start token, pad within a batch, -100 between batches of different lengths.
    from transformers import DataCollatorForSeq2Seq, Seq2SeqTrainer, Seq2SeqTrainingArguments

    from seqil.models import build_default_model

    task, tokenizer, rows = ner
    model = build_default_model(
        len(tokenizer), pad_id=tokenizer.pad_token_id, eos_id=tokenizer.eos_token_id
    )
    seen = []
    compute = compute_metrics_for(task, tokenizer)

    def spy(eval_prediction):
        seen.append(eval_prediction)
        return compute(eval_prediction)

    args = Seq2SeqTrainingArguments(
        output_dir=str(tmp_path),
        per_device_eval_batch_size=5,
        predict_with_generate=True,
        generation_max_length=task.max_target_length,
        report_to=[],
        use_cpu=True,
        disable_tqdm=True,
    )
    trainer = Seq2SeqTrainer(
        model=model,
        args=args,
        eval_dataset=task.encode(rows, tokenizer).select_columns(["input_ids", "labels"]),
        data_collator=DataCollatorForSeq2Seq(tokenizer, model=model),
        compute_metrics=spy,
    )
    metrics = trainer.evaluate()
    (prediction,) = seen
    outputs = [
        task.decode([i for i in row if i != -100], tokenizer) for row in prediction.predictions
    ]
    expected = task.compute_metrics(outputs, [[t] for t in rows["target"]])
    for key, value in expected.items():
        assert metrics[f"eval_{key}"] == pytest.approx(value)
