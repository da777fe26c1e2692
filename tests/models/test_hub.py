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

    import seqil.models.hub as hub

    for cls in ("AutoModelForSeq2SeqLM", "AutoTokenizer"):
        monkeypatch.setattr(getattr(transformers, cls), "from_pretrained", _unreachable)
    monkeypatch.setattr(hub, "_hub_reachable", lambda timeout=3.0: True)  # answers, then fails
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    with pytest.raises(SeqilError, match="t5-small.*couldn't connect.*set HF_HUB_OFFLINE=1"):
        loader("t5-small")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # already offline: nothing to suggest
    with pytest.raises(SeqilError) as info:
        loader("t5-small")
    assert "HF_HUB_OFFLINE" not in str(info.value)


@pytest.mark.parametrize("loader", [load_model, load_tokenizer])
def test_an_unreachable_hub_fails_fast_from_the_cache(loader, monkeypatch) -> None:
    """Where the hub's host does not answer, the cache alone is read (no 25-50 s of
    retries), and a name it does not hold is one clear line."""
    import transformers

    import seqil.models.hub as hub

    seen: list[dict] = []

    def from_cache_only(*args, **kwargs):
        seen.append(kwargs)
        raise OSError("not in the cache")

    for cls in ("AutoModelForSeq2SeqLM", "AutoTokenizer"):
        monkeypatch.setattr(getattr(transformers, cls), "from_pretrained", from_cache_only)
    monkeypatch.setattr(hub, "_hub_reachable", lambda timeout=3.0: False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    with pytest.raises(SeqilError, match="'t5-small': the hub is unreachable from here"):
        loader("t5-small")
    assert seen and all(kwargs.get("local_files_only") is True for kwargs in seen)


def test_reachability_is_a_short_tcp_probe(monkeypatch) -> None:
    import socket
    import time

    from seqil.models.hub import _hub_reachable

    with socket.socket() as server:  # a port on this machine that nobody answers
        server.bind(("127.0.0.1", 0))
        port = server.getsockname()[1]
    monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
    started = time.perf_counter()
    assert _hub_reachable(timeout=2.0) is False
    assert time.perf_counter() - started < 2.5
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{server.getsockname()[1]}")
        assert _hub_reachable(timeout=2.0) is True


def test_a_missing_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(SeqilError, match="no such model directory"):
        load_model(tmp_path / "nope")
