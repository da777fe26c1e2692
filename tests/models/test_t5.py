"""The default tiny T5: configuration, overrides, save / load round trip, generation."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest
import torch

from seqil.errors import SeqilError
from seqil.models import DEFAULT_T5_CONFIG, build_default_model, count_parameters, load_model
from seqil.models.hub import load_tokenizer


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_default_model(500)


def test_config(model) -> None:
    config = model.config
    for key in ("d_model", "d_ff", "num_layers", "num_decoder_layers", "num_heads", "d_kv"):
        assert getattr(config, key) == DEFAULT_T5_CONFIG[key]
    assert config.dropout_rate == 0.1 and config.vocab_size == 500
    assert config.pad_token_id == 0 and config.eos_token_id == 1
    assert config.decoder_start_token_id == 0
    assert model.generation_config.decoder_start_token_id == 0
    assert model.lm_head.weight is model.shared.weight  # tied (transformers 5 always ties T5)


def test_parameter_count_is_about_a_million_for_a_large_word_vocabulary() -> None:
    small = count_parameters(build_default_model(5000))
    large = count_parameters(build_default_model(13000))
    # 64 per embedding row plus ~164 k in the layers.
    assert large - small == 64 * 8000
    assert 0.9e6 < large < 1.1e6


def test_overrides() -> None:
    m = build_default_model(100, d_model=32, num_heads=2, dropout_rate=0.0, num_layers=1)
    assert (m.config.d_model, m.config.num_heads, m.config.dropout_rate) == (32, 2, 0.0)
    assert m.config.num_decoder_layers == 1  # follows num_layers
    with pytest.raises(SeqilError, match="bogus"):
        build_default_model(100, bogus=1)
    with pytest.raises(SeqilError, match="d_model"):
        build_default_model(100, d_model="wide")
    with pytest.raises(SeqilError, match="vocab_size"):
        build_default_model(2)
    with pytest.raises(SeqilError, match="eos_id"):
        build_default_model(100, eos_id=100)


def test_save_and_load_give_the_same_logits(model, tmp_path: Path) -> None:
    model.eval()
    inputs = torch.tensor([[5, 6, 7, 1], [8, 9, 1, 0]])
    mask = (inputs != 0).long()
    labels = torch.tensor([[10, 11, 1], [12, 1, 0]])
    with torch.no_grad():
        before = model(input_ids=inputs, attention_mask=mask, labels=labels).logits
    model.save_pretrained(tmp_path)
    loaded = load_model(tmp_path).eval()
    with torch.no_grad():
        after = loaded(input_ids=inputs, attention_mask=mask, labels=labels).logits
    assert type(loaded).__name__ == "T5ForConditionalGeneration"
    torch.testing.assert_close(before, after, rtol=0, atol=0)


def test_generate_runs(model) -> None:
    model.eval()
    out = model.generate(torch.tensor([[5, 6, 7, 1]]), max_new_tokens=6, do_sample=False)
    assert out.shape[0] == 1 and 2 <= out.shape[1] <= 7
    assert out[0, 0].item() == 0  # the decoder start token is pad


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(SeqilError, match="no such model directory"):
        load_model(tmp_path / "missing")
    with pytest.raises(SeqilError, match="could not load"):
        load_model(tmp_path)  # exists but holds no model
    with pytest.raises(SeqilError, match="no such model directory"):
        load_tokenizer("./not/here")
    assert inspect.signature(load_model).parameters["trust_remote_code"].default is False
