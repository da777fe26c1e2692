"""The aligned-input T5: decoder step t's input carries the encoder state of source token t,
in the teacher-forced pass, every cached step and a saved run alike."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from seqil.models.aligned import AlignedT5ForConditionalGeneration, aligned_states


def test_aligned_states_by_hand() -> None:
    hidden = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]])
    mask = torch.tensor([[1, 1, 0]])
    # positions 1, 2, 3: source token 1, then past this source's end (2 real tokens): zeros.
    assert aligned_states(hidden, mask, 1, 3).tolist() == [[[3.0, 4.0], [0.0, 0.0], [0.0, 0.0]]]
    assert aligned_states(hidden, None, 0, 2).tolist() == [[[1.0, 2.0], [3.0, 4.0]]]


def _model(vocab: int = 40) -> AlignedT5ForConditionalGeneration:
    from seqil.models import build_default_model

    torch.manual_seed(0)
    return build_default_model(vocab, pad_id=0, eos_id=1, aligned=True).eval()


def test_the_teacher_forced_pass_equals_the_cached_steps() -> None:
    """The roll-ins decode one token at a time with a KV cache: the aligned position must
    come from the cache's length, or step t would add source token 0's state."""
    from transformers.cache_utils import DynamicCache, EncoderDecoderCache

    model = _model()
    source = torch.randint(2, 40, (3, 7))
    mask = torch.ones_like(source)
    mask[1, 5:] = 0
    mask[2, 3:] = 0
    labels = torch.randint(2, 40, (3, 6))
    with torch.no_grad():
        whole = model(input_ids=source, attention_mask=mask, labels=labels).logits
        encoded = model.get_encoder()(input_ids=source, attention_mask=mask)
        inputs = model._shift_right(labels)
        cache = EncoderDecoderCache(DynamicCache(), DynamicCache())
        steps = []
        for t in range(labels.shape[1]):
            out = model(encoder_outputs=encoded, attention_mask=mask, use_cache=True,
                        decoder_input_ids=inputs[:, t : t + 1], cache=cache)  # fmt: skip
            steps.append(out.logits[:, -1])
    assert torch.allclose(torch.stack(steps, dim=1), whole, atol=1e-5)
    # The alignment is there: the plain T5 with the same weights gives other logits.
    from transformers import T5ForConditionalGeneration

    plain = T5ForConditionalGeneration(model.config)
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        other = plain.eval()(input_ids=source, attention_mask=mask, labels=labels).logits
    assert not torch.allclose(other, whole, atol=1e-3)


def test_the_roll_in_decode_is_the_teacher_forced_argmax_of_its_own_prefix() -> None:
    """seqil's greedy roll-in (masked, cached) on the aligned model: re-scoring its own
    output teacher-forced gives back each chosen action as the argmax."""
    from seqil.mdp.rollin import roll_in

    model = _model()
    source = torch.randint(2, 40, (2, 6))
    mask = torch.ones_like(source)
    result = roll_in(model, source, mask, max_length=6, eos_id=1, pad_id=0)
    prefix = result.tokens
    with torch.no_grad():
        logits = model(input_ids=source, attention_mask=mask,
                       decoder_input_ids=model._shift_right(prefix)).logits  # fmt: skip
    chosen = logits.argmax(-1)
    for row in range(2):
        end = int(result.lengths[row])
        assert chosen[row, :end].tolist() == prefix[row, :end].tolist()


def test_a_saved_aligned_run_reloads_aligned_and_reproduces_its_scores(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from seqil.cli.main import main
    from seqil.models import load_model

    run = tmp_path / "run"
    assert main(["train", "--task", "ner", "--decoder-alignment", "source", "--max-steps", "4",
                 "--max-eval-examples", "12", "--disable-tqdm", "true", "--report-to", "none",
                 "--output-dir", str(run)]) == 0  # fmt: skip
    assert isinstance(load_model(run), AlignedT5ForConditionalGeneration)
    saved = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
    capsys.readouterr()
    report = tmp_path / "report"
    assert main(["evaluate", "--model", str(run), "--split", "validation", "--max-examples",
                 "12", "--output", str(report)]) == 0  # fmt: skip
    greedy = json.loads((report / "report.json").read_text(encoding="utf-8"))["metrics"]["greedy"]
    assert greedy["span_f1"] == pytest.approx(saved["span_f1"])
    assert greedy["token_accuracy"] == pytest.approx(saved["token_accuracy"])


def test_alignment_options_are_checked(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    from seqil.algorithms.config import parse_config
    from seqil.algorithms.imitation.bc import BCConfig
    from seqil.algorithms.setup import decoder_aligned
    from seqil.errors import SeqilError
    from seqil.tasks import get_task

    with pytest.raises(SeqilError, match="decoder_alignment must be one of none, source, auto"):
        parse_config(BCConfig, ["--decoder-alignment", "diagonal"])
    auto = parse_config(BCConfig, ["--decoder-alignment", "auto"])
    assert decoder_aligned(auto, get_task("ner")) and not decoder_aligned(
        auto, get_task("descramble")
    )
    from seqil.cli.main import main

    code = main(["train", "--task", "ner", "--decoder-alignment", "source", "--model", "t5-small",
                 "--output-dir", str(tmp_path / "x")])  # fmt: skip
    assert code == 2 and "builds the default tiny T5" in capsys.readouterr().err


def test_state_features_see_the_aligned_inputs() -> None:
    """The reward learners' φ(s) runs the decoder stack alone: it must get the aligned
    inputs too, and equal the full forward's last decoder hidden state."""
    from seqil.models.features import decoder_states

    model = _model()
    source = torch.randint(2, 40, (2, 5))
    mask = torch.ones_like(source)
    mask[1, 3:] = 0
    decoder = torch.randint(2, 40, (2, 4))
    decoder[:, 0] = 0
    states = decoder_states(model, source, mask, decoder)
    with torch.no_grad():
        out = model(input_ids=source, attention_mask=mask, decoder_input_ids=decoder,
                    output_hidden_states=True)  # fmt: skip
    assert torch.allclose(states, out.decoder_hidden_states[-1].float(), atol=1e-5)
