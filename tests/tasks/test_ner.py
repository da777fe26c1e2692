"""The ner task: CoNLL loading and tag schemes, hub layouts, the synthetic default, the
tokenizer (one id per tag), encoding and the action mask."""

from __future__ import annotations

from pathlib import Path

import datasets
import pytest
import torch

from seqil.errors import DataFormatError, SeqilError
from seqil.tasks import get_task
from seqil.tasks.builtin_data import WNUT_LABELS
from seqil.tasks.ner import detect_scheme, iob2_label, sort_labels, to_iob2

CONLL = "Peter B-PER\nBlackburn I-PER\nvisits O\nBonn B-LOC\n\nHi O\nthere O\n"


# ---------------------------------------------------------------------------- tag schemes
def test_iob1_to_iob2() -> None:
    iob1 = ["I-PER", "I-PER", "B-PER", "O", "I-LOC", "I-ORG", "I-ORG"]
    assert to_iob2(iob1, "iob1") == ["B-PER", "I-PER", "B-PER", "O", "B-LOC", "B-ORG", "I-ORG"]
    # Valid IOB2 is unchanged, and the same rule repairs a dangling I-.
    iob2 = ["B-PER", "I-PER", "B-PER", "O", "B-LOC"]
    assert to_iob2(iob2, "iob2") == iob2
    assert to_iob2(["O", "I-LOC"], "iob2") == ["O", "B-LOC"]


def test_bioes_to_iob2() -> None:
    bioes = ["S-PER", "O", "B-LOC", "I-LOC", "E-LOC", "S-LOC", "B-ORG", "E-ORG"]
    assert to_iob2(bioes, "bioes") == [
        "B-PER", "O", "B-LOC", "I-LOC", "I-LOC", "B-LOC", "B-ORG", "I-ORG",
    ]  # fmt: skip
    assert detect_scheme(bioes) == "bioes" and detect_scheme(["B-X", "I-X"]) == "iob2"
    assert iob2_label("E-PER", "bioes") == "I-PER" and iob2_label("I-PER", "iob2") == "I-PER"


def test_sort_labels() -> None:
    assert sort_labels(["I-b", "B-b", "O", "B-a"]) == ["O", "B-a", "B-b", "I-b"]


def test_bad_tags_name_file_and_line(write) -> None:
    path = write("bad.conll", "a O\nb X-foo\n")
    with pytest.raises(DataFormatError) as info:
        get_task("ner").load(path)
    assert f"{path}, line 2" in str(info.value) and "X-foo" in str(info.value)
    bioes = write("bioes.conll", "a O\nb S-PER\n")
    with pytest.raises(DataFormatError, match=r"line 2.*tag_scheme='bioes'"):
        get_task("ner").load(bioes)
    data = get_task("ner", tag_scheme="auto").load(bioes)
    assert data[0]["tags"] == ["O", "B-PER"]
    with pytest.raises(DataFormatError, match=r"one column"):
        get_task("ner").load(write("one.conll", "a O\nb\n"))


def test_tag_outside_the_given_label_set(write) -> None:
    path = write("t.conll", "a O\nb B-PER\n\nc B-LOC\n")
    task = get_task("ner", label_names=["O", "B-PER", "I-PER"])
    with pytest.raises(DataFormatError) as info:
        task.load(path)
    assert f"{path}, line 4" in str(info.value) and "'B-LOC' is not in the label set" in str(
        info.value
    )
    with pytest.raises(SeqilError, match="not an IOB2 tag"):
        get_task("ner", label_names=["O", "PER"])


# ---------------------------------------------------------------------------- loading
def test_load_file_layout_and_labels(write) -> None:
    task = get_task("ner")
    data = task.load(write("x.conll", CONLL))
    assert data.column_names == ["source", "target", "references", "words", "tags"]
    assert data[0]["source"] == "Peter Blackburn visits Bonn"
    assert data[0]["target"] == "B-PER I-PER O B-LOC"
    assert data[0]["references"] == ["B-PER I-PER O B-LOC"]
    assert data[1]["words"] == ["Hi", "there"]
    assert task.label_names == ["O", "B-LOC", "B-PER", "I-PER"]


def test_directory_of_split_files(write, tmp_path) -> None:
    write("d/train.conll", CONLL)
    write("d/dev.conll", "a O\n")
    write("d/test.conll", "b O\n\nc O\n")
    task = get_task("ner")
    assert len(task.load(tmp_path / "d", split="train")) == 2
    assert task.load(tmp_path / "d", split="validation")["source"] == ["a"]
    assert len(task.load(tmp_path / "d", split="test")) == 2
    write("e/train.conll", CONLL)
    with pytest.raises(SeqilError, match="no file for split 'test'"):
        task.load(tmp_path / "e", split="test")
    both = task.load([tmp_path / "d" / "dev.conll", tmp_path / "d" / "test.conll"])
    assert both["source"] == ["a", "b", "c"]
    with pytest.raises(DataFormatError, match="no sentences"):
        task.load(write("blank.conll", "\n\n"))


def test_conll2003_file_names(write, tmp_path) -> None:
    """CoNLL-2003's own layout: eng.train, eng.testa (= validation), eng.testb (= test),
    four columns (word, POS, chunk, NE) in IOB1, with -DOCSTART- lines."""
    header = "-DOCSTART- -X- -X- O\n\n"
    write("c/eng.train", header + "EU NNP I-NP I-ORG\nrejects VBZ I-VP O\n\nHi UH I-INTJ O\n")
    write("c/eng.testa", header + "Peter NNP I-NP I-PER\nBlackburn NNP I-NP I-PER\n")
    write("c/eng.testb", header + "Bonn NNP I-NP I-LOC\n\na DT I-NP O\n\nb DT I-NP O\n")
    write("c/README", "not data")
    task = get_task("ner")
    train = task.load(tmp_path / "c", split="train")
    assert train["source"] == ["EU rejects", "Hi"]
    assert train["target"] == ["B-ORG O", "O"]  # IOB1 → IOB2
    assert task.load(tmp_path / "c", split="validation")["target"] == ["B-PER I-PER"]
    assert task.load(tmp_path / "c", split="dev")["target"] == ["B-PER I-PER"]
    assert len(task.load(tmp_path / "c", split="test")) == 3
    # Upper case names (some copies) work too; two languages in one folder are ambiguous.
    write("u/ENG.TRAIN", CONLL)
    assert len(task.load(tmp_path / "u", split="train")) == 2
    write("two/eng.train", CONLL)
    write("two/deu.train", CONLL)
    with pytest.raises(SeqilError, match="several files for split 'train'.*deu.train.*eng.train"):
        task.load(tmp_path / "two", split="train")
    # A folder that has train.conll keeps using it.
    write("both/train.conll", "a O\n")
    write("both/eng.train", CONLL)
    assert task.load(tmp_path / "both", split="train")["source"] == ["a"]
    with pytest.raises(SeqilError, match=r"no file for split 'test'.*\*\.testb"):
        task.load(tmp_path / "u", split="test")


def _wnut_like() -> datasets.Dataset:
    features = datasets.Features(
        {
            "id": datasets.Value("string"),
            "tokens": datasets.Sequence(datasets.Value("string")),
            "ner_tags": datasets.Sequence(datasets.ClassLabel(names=list(WNUT_LABELS))),
        }
    )
    return datasets.Dataset.from_dict(
        {
            "id": ["0", "1"],
            "tokens": [["Empire", "State", "Building", "!"], ["hi"]],
            "ner_tags": [[7, 8, 8, 0], [0]],
        },
        features=features,
    )


def test_hub_wnut_layout() -> None:
    task = get_task("ner")
    data = task.convert_hub_dataset(_wnut_like(), "wnut_17")
    assert data[0]["target"] == "B-location I-location I-location O"
    assert data[1]["references"] == ["O"]
    # The ClassLabel's names are the label set, including types this split lacks.
    assert task.label_names == sort_labels(WNUT_LABELS)


def test_hub_conll2003_layout_through_load(monkeypatch: pytest.MonkeyPatch) -> None:
    names = ["O", "B-PER", "I-PER", "B-ORG", "I-ORG", "B-LOC", "I-LOC", "B-MISC", "I-MISC"]
    hub = datasets.Dataset.from_dict(
        {"tokens": [["EU", "rejects", "German", "call"]], "ner_tags": [[3, 0, 7, 0]]},
        features=datasets.Features(
            {
                "tokens": datasets.Sequence(datasets.Value("string")),
                "ner_tags": datasets.Sequence(datasets.ClassLabel(names=names)),
            }
        ),
    )
    calls = []

    def fake_load_dataset(path, name=None, split=None, **kwargs):
        calls.append((path, name, split))
        return hub

    monkeypatch.setattr(datasets, "load_dataset", fake_load_dataset)
    data = get_task("ner").load("conll2003", split="dev")
    assert calls == [("conll2003", None, "validation")]
    assert data[0]["target"] == "B-ORG O B-MISC O"


def test_hub_errors_are_seqil_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    def offline(*args, **kwargs):
        raise ConnectionError("no network")

    monkeypatch.setattr(datasets, "load_dataset", offline)
    with pytest.raises(SeqilError, match=r"hub data set 'wnut_17'.*no network"):
        get_task("ner").load("wnut_17")
    bad = datasets.Dataset.from_dict({"words": [["a"]], "labels": [["O"]]})
    with pytest.raises(SeqilError, match="words_field"):
        get_task("ner").convert_hub_dataset(bad)
    data = get_task("ner", words_field="words", tags_field="labels").convert_hub_dataset(bad)
    assert data[0]["target"] == "O"


def test_synthetic_default() -> None:
    task = get_task("ner")
    splits = {s: task.load(split=s) for s in ("train", "validation", "test")}
    assert {s: len(d) for s, d in splits.items()} == {"train": 400, "validation": 100, "test": 100}
    assert task.label_names == sort_labels(WNUT_LABELS)
    again = get_task("ner").load(split="validation")
    assert again["source"] == splits["validation"]["source"]  # deterministic
    assert get_task("ner", seed=1).load(split="validation")["source"] != again["source"]
    tags = {t for row in splits["train"]["tags"] for t in row}
    assert {t[2:] for t in tags if t != "O"} == {
        "person", "location", "group", "creative-work", "corporation", "product",
    }  # fmt: skip
    for row in splits["train"]:
        assert len(row["words"]) == len(row["tags"]) == len(row["source"].split())
    small = get_task("ner", synthetic_sizes=(5, 2, 3)).load(split="test")
    assert len(small) == 3


# ---------------------------------------------------------------------------- tokenizer & mask
@pytest.fixture(scope="module")
def trained():
    task = get_task("ner", max_source_length=8, max_target_length=8)
    train = task.load(split="train")
    return task, train, task.build_tokenizer(train)


def test_every_tag_is_one_token(trained) -> None:
    task, _, tok = trained
    ids = task.tag_ids(tok)
    assert len(set(ids)) == len(task.label_names) == 13
    for label, i in zip(task.label_names, ids, strict=True):
        assert tok(label, add_special_tokens=False)["input_ids"] == [i]
    with pytest.raises(SeqilError, match="word-level"):
        task.build_tokenizer(task.load(split="train"), kind="bpe")


def test_encode_keeps_one_tag_per_word(trained) -> None:
    task, train, tok = trained
    encoded = task.encode(train, tok)
    for row in encoded:
        assert len(row["input_ids"]) == len(row["labels"]) <= 8
        assert row["input_ids"][-1] == row["labels"][-1] == tok.eos_token_id
        words = min(len(row["words"]), 7)
        assert task.decode(row["labels"], tok) == " ".join(row["tags"][:words])


def test_action_mask(trained) -> None:
    task, train, tok = trained
    eos, pad = tok.eos_token_id, tok.pad_token_id
    tags = torch.tensor(task.tag_ids(tok))
    word = tok.convert_tokens_to_ids("lol")
    # Two sources of 3 and 1 words (padded), prefixes of 1 tag (with padding) each.
    sources = torch.tensor([[word, word, word, eos], [word, eos, pad, pad]])
    o = tags[0].item()
    prefix = torch.tensor([[o, pad], [o, pad]])
    mask = task.action_mask(sources, prefix, tok)
    assert mask.shape == (2, len(tok)) and mask.dtype == torch.bool
    assert set(mask[0].nonzero().flatten().tolist()) == set(tags.tolist())  # 1 of 3 tagged
    assert mask[1].nonzero().flatten().tolist() == [eos]  # 1 of 1 tagged: only EOS
    empty = task.action_mask(sources, torch.zeros(2, 0, dtype=torch.long), tok)
    assert not empty[:, eos].any() and empty[:, tags].all() and not empty[:, pad].any()
    done = task.action_mask(sources, torch.tensor([[o, eos], [o, eos]]), tok)
    assert (done.sum(1) == 1).all() and done[:, eos].all()
    wider = task.action_mask(sources, prefix, tok, vocab_size=len(tok) + 5)
    assert wider.shape[1] == len(tok) + 5 and not wider[:, len(tok) :].any()


def test_mask_allows_the_oracle_and_metrics_work(trained) -> None:
    task, train, tok = trained
    oracle = task.oracle(tok)
    encoded = task.encode(train.select(range(20)), tok)
    predictions = []
    for row in encoded:
        reference = row["labels"][:-1]
        prefix: list[int] = []
        while True:
            mask = task.action_mask(torch.tensor([row["input_ids"]]), torch.tensor([prefix]), tok)
            optimal = oracle.optimal_actions(prefix, reference)
            assert optimal and all(mask[0, a] for a in optimal)
            action = min(optimal)
            if action == tok.eos_token_id:
                break
            prefix.append(action)
        predictions.append(task.decode(prefix, tok))
    references = [[task.decode(r["labels"], tok)] for r in encoded]
    scores = task.compute_metrics(predictions, references)
    assert scores["span_f1"] == 1.0 and scores["token_accuracy"] == 1.0
    assert scores["exact_match"] == 1.0


# ---------------------------------------------------------------------------- span oracle, IOB2
def _valid_iob2(tags: list[str]) -> bool:
    previous = "O"
    for tag in tags:
        if tag.startswith("I-") and (previous == "O" or previous[2:] != tag[2:]):
            return False
        previous = tag
    return True


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"oracle": "f1"}, "oracle must be one of hamming, span"),
        ({"iob2_constraints": "yes"}, "iob2_constraints: expected true or false"),
    ],
)
def test_bad_oracle_options(options: dict, match: str) -> None:
    with pytest.raises(SeqilError, match=match):
        get_task("ner", **options)


def test_span_oracle_option(trained) -> None:
    """``oracle: span`` builds the span oracle over the task's tag ids; following its
    expert from any allowed prefix reaches the cost it promised, and from the empty prefix
    it reproduces the references."""
    from seqil.oracles import SpanOracle

    base, train, tok = trained
    task = get_task("ner", max_source_length=8, max_target_length=8, oracle="span")
    task.load(split="train")
    assert task.oracle_name == "span" and base.oracle_name == "hamming"
    oracle = task.oracle(tok)
    assert isinstance(oracle, SpanOracle)
    assert {tok.convert_ids_to_tokens(i) for i in oracle.tag_ids} == set(task.label_names)
    encoded = task.encode(train.select(range(30)), tok)
    generator = torch.Generator().manual_seed(0)
    tags = task.tag_ids(tok)
    for row in encoded:
        reference = row["labels"][:-1]
        start = torch.randint(0, len(tags), (len(reference) // 2,), generator=generator)
        for prefix in ([], [tags[i] for i in start.tolist()]):
            promised = oracle.state_costs(prefix, reference).min_cost()
            rolled = list(prefix)
            while True:
                labels = oracle.label(
                    torch.tensor([rolled], dtype=torch.long), torch.tensor([len(rolled)]),
                    torch.tensor([reference]), torch.tensor([len(reference)]),
                )  # fmt: skip
                action = int(labels.targets()[0, len(rolled)])
                assert action in oracle.optimal_actions(rolled, reference)
                if action == tok.eos_token_id:
                    break
                rolled.append(action)
            assert oracle.loss(rolled, reference) == promised
            if not prefix:
                assert rolled == reference


def test_iob2_constraints_mask(trained) -> None:
    _, train, tok = trained
    task = get_task("ner", max_source_length=8, max_target_length=8, iob2_constraints=True)
    task.load(split="train")
    plain = get_task("ner", max_source_length=8, max_target_length=8)
    plain.load(split="train")
    ids = dict(zip(task.label_names, task.tag_ids(tok), strict=True))
    word, eos, pad = tok.convert_tokens_to_ids("lol"), tok.eos_token_id, tok.pad_token_id
    sources = torch.tensor([[word] * 5 + [eos]] * 4)
    # Empty / after O / after B-person / after I-person, with padding leading or trailing.
    prefixes = torch.tensor(
        [
            [pad, pad, pad],
            [ids["B-person"], ids["O"], pad],
            [pad, ids["O"], ids["B-person"]],
            [ids["B-person"], ids["I-person"], pad],
        ]
    )
    mask = task.action_mask(sources, prefixes, tok)
    loose = plain.action_mask(sources, prefixes, tok)
    assert not (mask & ~loose).any()
    for row, expect in enumerate([None, None, "person", "person"]):
        for label, i in ids.items():
            allowed = not label.startswith("I-") or label[2:] == expect
            assert bool(mask[row, i]) == allowed, (row, label)
    candidates = task.action_candidates(sources, tok)
    assert torch.equal(
        task.candidate_mask(sources, prefixes, candidates, tok), mask.gather(1, candidates)
    )


@pytest.mark.parametrize("beams", [1, 3])
def test_iob2_constraints_hold_in_greedy_and_beam_decoding(beams: int) -> None:
    """A random tiny model emits invalid IOB2 without the option and never with it."""
    from seqil.evaluation.policies import ModelPolicy
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.batching import pad_batch
    from seqil.models import build_default_model

    invalid = {}
    for constrained in (False, True):
        task = get_task(
            "ner", max_source_length=12, max_target_length=12, iob2_constraints=constrained
        )
        train = task.load(split="train").select(range(60))
        tok = task.build_tokenizer(train)
        encoded = task.encode(train, tok)
        torch.manual_seed(0)
        model = build_default_model(len(tok), pad_id=tok.pad_token_id, eos_id=tok.eos_token_id)
        policy = ModelPolicy(model.eval(), tok.pad_token_id)
        sources = pad_batch(encoded["input_ids"], tok.pad_token_id)
        options = dict(
            actions=TaskActions(task, tok, len(tok)), max_length=12,
            eos_id=tok.eos_token_id, pad_id=tok.pad_token_id,
        )  # fmt: skip
        attention = (sources != tok.pad_token_id).long()
        if beams == 1:
            outputs = policy.greedy(sources, attention, **options)
        else:
            outputs = policy.beam(sources, attention, num_beams=beams, **options)
        decoded = [task.decode(out, tok).split() for out in outputs]
        assert all(len(d) == min(len(w), 11) for d, w in zip(decoded, train["words"], strict=True))
        invalid[constrained] = sum(not _valid_iob2(d) for d in decoded)
    assert invalid[False] > 0 and invalid[True] == 0


def test_script_data_sets_fall_back_to_the_parquet_export(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def fake(path, name=None, split=None, **kwargs):
        calls.append(kwargs.get("revision"))
        if "revision" not in kwargs:
            raise RuntimeError("Dataset scripts are no longer supported, but found wnut_17.py")
        return _wnut_like()

    monkeypatch.setattr(datasets, "load_dataset", fake)
    data = get_task("ner").load("wnut_17", split="test")
    assert calls == [None, "refs/convert/parquet"] and len(data) == 2


def test_word_shape_by_hand() -> None:
    from seqil.tasks.ner import word_shape

    expected = {"Paris": "<unk:Xx>", "NATO": "<unk:X>", "A": "<unk:Xx>", "mayor": "<unk:x>",
                "1990s": "<unk:d>", "F-16": "<unk:d>", "--": "<unk:p>", "McDonald": "<unk:Xx>",
                "iPhone": "<unk:x>", "É.U.": "<unk:X>"}  # fmt: skip
    assert {word: word_shape(word) for word in expected} == expected


def test_unknown_shapes_encode_an_unseen_word_by_its_shape() -> None:
    from seqil.tasks.ner import UNKNOWN_SHAPES

    rows = datasets.Dataset.from_dict({
        "source": ["Anna lives in Rome", "Bob visits NATO in 1990"],
        "target": ["B-PER O O B-LOC", "B-PER O B-ORG O O"],
    })  # fmt: skip
    unseen = datasets.Dataset.from_dict(
        {"source": ["Zorblax lives in UNICEF since 2001 --"], "target": ["B-PER O O B-ORG O O O"]}
    )
    shaped = get_task("ner", label_names=["O", "B-PER", "I-PER", "B-LOC",
                      "I-LOC", "B-ORG", "I-ORG"])  # fmt: skip
    tokenizer = shaped.build_tokenizer(rows)
    ids = shaped.encode(unseen, tokenizer)[0]["input_ids"]
    tokens = tokenizer.convert_ids_to_tokens(ids)
    assert tokens[:7] == ["<unk:Xx>", "lives", "in", "<unk:X>", "<unk:x>", "<unk:d>", "<unk:p>"]
    assert all(len(tokenizer.tokenize(shape)) == 1 for shape in UNKNOWN_SHAPES)
    assert len(ids) == len(shaped.encode(unseen, tokenizer)[0]["labels"])  # one tag per word
    # Off, the same words are <unk>, and the tokenizer has no shape tokens.
    plain = get_task("ner", unknown_shapes=False, label_names=shaped.label_names)
    plain_tokenizer = plain.build_tokenizer(rows)
    plain_ids = plain.encode(unseen, plain_tokenizer)[0]["input_ids"]
    assert plain_tokenizer.convert_ids_to_tokens(plain_ids)[0] == plain_tokenizer.unk_token
    assert "<unk:Xx>" not in plain_tokenizer.get_vocab()
    # A tokenizer with the shapes (a saved run's) maps words by shape whatever the option.
    assert plain.encode(unseen, tokenizer)[0]["input_ids"] == ids


def _conll2003_sentences(rng, count: int) -> str:
    """``count`` CoNLL-2003-style sentences (word POS chunk NE, IOB1, every type incl. MISC)
    under -DOCSTART- lines."""
    names = {"PER": ["Peter", "Anna"], "LOC": ["Bonn", "Paris"], "ORG": ["EU", "NATO"],
             "MISC": ["German", "Olympic"]}  # fmt: skip
    out = ["-DOCSTART- -X- -X- O", ""]
    for index in range(count):
        kind = ["PER", "LOC", "ORG", "MISC"][index % 4]
        first = names[kind][int(rng.integers(2))]
        out += [f"{first} NNP I-NP I-{kind}", "said VBD I-VP O", "today NN I-NP O", ""]
        if index % 5 == 4:
            out += ["-DOCSTART- -X- -X- O", ""]
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("layout", ["eng", "txt"])
def test_the_recipe_runs_unchanged_on_a_conll2003_folder(write, tmp_path, layout: str) -> None:
    """Issue 32 §3: ``tasks/ner/configs/bc.yaml`` on CoNLL-2003 files (four columns, IOB1,
    -DOCSTART-, MISC), either name set, with no WikiANN assumption."""
    import json

    import numpy as np

    from seqil.cli.main import main

    repo = Path(__file__).resolve().parents[2]

    rng = np.random.default_rng(0)
    names = {"eng": ("eng.train", "eng.testa", "eng.testb"),
             "txt": ("train.txt", "valid.txt", "test.txt")}[layout]  # fmt: skip
    for name, count in zip(names, (40, 8, 8), strict=True):
        write(f"c/{name}", _conll2003_sentences(rng, count))
    run = tmp_path / "run"
    argv = ["train", "--config", str(repo / "tasks/ner/configs/bc.yaml"),
            "--data", str(tmp_path / "c"), "--output-dir", str(run), "--max-steps", "3",
            "--d-model", "16", "--disable-tqdm", "true", "--report-to", "none"]  # fmt: skip
    assert main(argv) == 0
    metrics = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["train_steps"] == 3 and metrics["examples"] == 8
    saved = json.loads((run / "config.seqil.json").read_text(encoding="utf-8"))
    assert saved["learning_rate"] == 0.002  # the recipe's, not a default
    labels = get_task("ner").load(tmp_path / "c", split="train")["target"]
    assert {"B-MISC", "B-PER", "B-LOC", "B-ORG"} <= {t for row in labels for t in row.split()}
