"""Loading from the hub or a folder: errors say what to do, without a network too."""

from __future__ import annotations

from pathlib import Path

import pytest

from seqil.errors import SeqilError
from seqil.models import load_model, load_tokenizer


def _unreachable(*args, **kwargs):
    raise OSError("We couldn't connect to 'https://huggingface.co'")


@pytest.mark.parametrize("loader", [load_model, load_tokenizer])
def test_an_unreachable_hub_suggests_offline_mode(loader, monkeypatch) -> None:
    """`--model t5-small` without a network spent 25-50 s on retries with no word on why."""
    import transformers

    for cls in ("AutoModelForSeq2SeqLM", "AutoTokenizer"):
        monkeypatch.setattr(getattr(transformers, cls), "from_pretrained", _unreachable)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    with pytest.raises(SeqilError, match="t5-small.*couldn't connect.*set HF_HUB_OFFLINE=1"):
        loader("t5-small")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # already offline: nothing to suggest
    with pytest.raises(SeqilError) as info:
        loader("t5-small")
    assert "HF_HUB_OFFLINE" not in str(info.value)


def test_a_missing_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(SeqilError, match="no such model directory"):
        load_model(tmp_path / "nope")
