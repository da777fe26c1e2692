"""Run folders: what a finished run leaves on disk, written so that a crash loses nothing.

A run folder holds the model (``save_pretrained``), the tokenizer (in ``tokenizer/`` and at
the top level, so ``AutoTokenizer.from_pretrained(run)`` works), the final config
(``config.seqil.json``), per-example predictions, a model card (``README.md``) and
``metrics.json`` — written last: its presence marks a finished run. Every file goes through a
temporary name and a rename. Used by every learner, the fine-tuning recipe and the
evaluation's report writer.

See docs/design.md §7.1.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from seqil.errors import SeqilError

TOKENIZER_DIR = "tokenizer"

MIXTURE_FILE = "mixture.json"
"""A mixture run's record (``em_mixture``): its cluster folders, priors and routing rule."""
LIFELONG_FILE = "lifelong.json"
"""A lifelong run's record (``elirl``): the task order, results matrix, BWT and FWT."""
CONFIG_FILE = "config.seqil.json"
#: A reward-learning run's reward model (safetensors; the lattice policy's too).
REWARD_MODEL_FILE = "reward_model.safetensors"


def read_run_config(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The config saved with a seqil run (``config.seqil.json``), or {} when there is none."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise SeqilError(f"{path}: not valid JSON ({error.msg}, line {error.lineno})") from None


def save_run(
    prepared: Any,
    output_dir: str | os.PathLike[str],
    metrics: dict[str, Any],
    records: Sequence[dict[str, Any]] = (),
) -> Path:
    """Write model, tokenizer, final config, metrics and per-example predictions."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    prepared.model.save_pretrained(out)
    prepared.tokenizer.save_pretrained(out / TOKENIZER_DIR)
    # The tokenizer at the top level too, so AutoTokenizer.from_pretrained(run) works.
    prepared.tokenizer.save_pretrained(out)
    write_json_atomic(out / CONFIG_FILE, json.loads(prepared.config.to_json_string()))
    if records:
        tmp = out / "predictions.jsonl.tmp"
        with tmp.open("w", encoding="utf-8") as handle:
            for record in records:
                handle.write(json.dumps(record, ensure_ascii=False) + "\n")
        os.replace(tmp, out / "predictions.jsonl")
    from seqil.models.card import model_card

    card = out / "README.md.tmp"
    card.write_text(
        model_card(json.loads(prepared.config.to_json_string()), metrics), encoding="utf-8"
    )
    os.replace(card, out / "README.md")
    # metrics.json last: its presence marks a finished run.
    write_json_atomic(out / "metrics.json", metrics)
    return out


def write_json_atomic(path: str | os.PathLike[str], payload: Any) -> None:
    """Write JSON through a temporary file and a rename, so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


# What an unfinished run leaves behind, each continued by ``--resume``: DAgger-style rounds
# (``rounds/``), DRIL's ensemble (``ensemble/``) and Trainer checkpoints (``checkpoint-N``).
PARTIAL_RUN_MARKS = ("rounds", "ensemble", "checkpoint-*", "em", "elirl")


def partial_run_state(out: Path) -> list[str]:
    """The saved state of an unfinished run in ``out`` (names from ``PARTIAL_RUN_MARKS``)."""
    if not out.is_dir():
        return []
    return sorted(p.name for mark in PARTIAL_RUN_MARKS for p in out.glob(mark))


def check_not_clobbering(config: Any) -> None:
    """Refuse to throw away a run's work: a finished run or a partial one (its rounds,
    ensemble or checkpoints) is replaced only with ``--overwrite-output-dir`` and continued
    only with ``--resume``; the two together are contradictory and refused."""
    out = Path(config.output_dir or "")
    if config.resume and config.overwrite_output_dir:
        raise SeqilError(
            "give --resume (continue the run in --output-dir) or --overwrite-output-dir "
            "(replace it), not both"
        )
    if config.resume or config.overwrite_output_dir:
        return
    if (out / "metrics.json").exists():
        raise SeqilError(
            f"{out} already holds a finished run; pass --resume to continue it, "
            "--overwrite-output-dir to replace it, or another --output-dir"
        )
    state = partial_run_state(out)
    if state:
        raise SeqilError(
            f"{out} holds an unfinished run ({', '.join(state)}); pass --resume to continue "
            "it, --overwrite-output-dir to discard it, or another --output-dir"
        )


def push_run(config: Any, folder: Path) -> str:
    """Upload a finished run folder (model, tokenizer, card, metrics) to the hub, with the
    Trainer's own arguments: ``hub_model_id`` (default: the folder's name),
    ``hub_token``, ``hub_private_repo``. Returns the repository id."""
    from huggingface_hub import HfApi

    repo_id = config.hub_model_id or Path(folder).name
    api = HfApi(token=getattr(config, "hub_token", None))
    try:
        api.create_repo(repo_id, private=bool(config.hub_private_repo), exist_ok=True)
        api.upload_folder(
            repo_id=repo_id,
            folder_path=str(folder),
            commit_message=f"seqil: {config.algo} on {config.task}",
            ignore_patterns=["rounds/*", "*.tmp"],
        )
    except Exception as error:  # noqa: BLE001 — any hub failure becomes one clear line
        raise SeqilError(f"push to the hub as {repo_id!r} failed: {error}") from error
    return repo_id
