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

#: Files that mark a run folder (or a saved model) and no report folder: an evaluation
#: report never goes where one of them is (it would replace the run's predictions.jsonl).
RUN_FILES = ("metrics.json", CONFIG_FILE, "config.json", "model.safetensors", "pytorch_model.bin")

#: Config fields that say how a run is watched or where it is, not what it trains: a
#: ``--resume`` may change them. Any other field that differs from the saved run's is refused.
RESUME_FREE_FIELDS = frozenset({
    "resume", "overwrite_output_dir", "command", "output_dir", "logging_dir", "run_name",
    "disable_tqdm", "report_to", "logging_steps", "logging_strategy", "logging_first_step",
    "dataloader_num_workers", "push_to_hub", "hub_model_id", "hub_token", "hub_private_repo",
    "hub_strategy", "hub_always_push",
})  # fmt: skip


class RunFinished(SeqilError):
    """``--resume`` on a finished run with its own options: there is nothing left to train.
    ``seqil.algorithms.get_algorithm``'s learners return ``metrics`` (the saved record,
    untouched) instead of training again."""

    def __init__(self, out: Path, metrics: dict[str, Any]) -> None:
        super().__init__(
            f"{out} is a finished run: nothing to resume (its record is left as it is; "
            "pass --overwrite-output-dir to train it again)"
        )
        self.metrics = metrics


def partial_run_state(out: Path) -> list[str]:
    """The saved state of an unfinished run in ``out`` (names from ``PARTIAL_RUN_MARKS``)."""
    if not out.is_dir():
        return []
    return sorted(p.name for mark in PARTIAL_RUN_MARKS for p in out.glob(mark))


def has_run_state(out: str | os.PathLike[str]) -> bool:
    """Whether ``--resume`` has anything to continue in ``out``: a finished run
    (``metrics.json``) or an unfinished one's saved state (``PARTIAL_RUN_MARKS``)."""
    out = Path(out)
    return (out / "metrics.json").is_file() or bool(partial_run_state(out))


def changed_options(saved: dict[str, Any], config: Any) -> list[str]:
    """``field: saved → now`` for every config field (outside ``RESUME_FREE_FIELDS``) whose
    value differs from the saved run's config, compared as the JSON both are saved as. A
    field only one side has (added to seqil after the run was saved) is not compared."""
    now = json.loads(config.to_json_string())
    changed = []
    for key in sorted(set(saved) & set(now)):
        if key in RESUME_FREE_FIELDS or saved[key] == now[key]:
            continue
        changed.append(f"{key}: {saved[key]!r} → {now[key]!r}")
    return changed


def check_not_clobbering(config: Any) -> None:
    """The one guard of every command that writes a run folder (each learner, ``seqil
    adapt``, the fine-tuning recipe). Refuse to throw away a run's work: a finished run or a
    partial one (its rounds, ensemble or checkpoints) is replaced only with
    ``--overwrite-output-dir`` and continued only with ``--resume``; the two together are
    contradictory. ``--resume`` needs something to continue, and the options the run was
    trained with: a changed option is refused, and a finished run raises
    :class:`RunFinished` (its record is never rewritten)."""
    out = Path(config.output_dir or "")
    resume = bool(getattr(config, "resume", False))
    overwrite = bool(getattr(config, "overwrite_output_dir", False))
    if out.exists() and not out.is_dir():
        raise SeqilError(f"--output-dir {out}: a file, not a folder; give a folder for the run")
    if resume and overwrite:
        raise SeqilError(
            "give --resume (continue the run in --output-dir) or --overwrite-output-dir "
            "(replace it), not both"
        )
    if overwrite:
        return
    if resume:
        if not has_run_state(out):
            raise SeqilError(
                f"--resume: {out} holds no run to continue (no metrics.json, no saved "
                f"{', '.join(PARTIAL_RUN_MARKS)}); drop --resume to start it"
            )
        # A finished run's saved config is what trained it. An unfinished one saved none of
        # its own (config.seqil.json comes at the end); its rounds / ensemble / EM state
        # carry the checks that matter there (DAgger refuses other --rounds).
        finished = (out / "metrics.json").is_file()
        saved = read_run_config(out) if finished else {}
        changed = changed_options(saved, config) if saved else []
        if changed:
            raise SeqilError(
                f"--resume: {out} was trained with other options ({'; '.join(changed)}); "
                "resume with the run's own options, or pass --overwrite-output-dir to train "
                "it again"
            )
        if finished:
            metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
            raise RunFinished(out, metrics)
        return
    hint = "pass --resume to continue it, " if hasattr(config, "resume") else ""
    if (out / "metrics.json").exists():
        raise SeqilError(
            f"{out} already holds a finished run; {hint}pass --overwrite-output-dir to "
            "replace it, or give another --output-dir"
        )
    state = partial_run_state(out)
    if state:
        raise SeqilError(
            f"{out} holds an unfinished run ({', '.join(state)}); {hint}pass "
            "--overwrite-output-dir to discard it, or give another --output-dir"
        )


def check_report_folder(output: str | os.PathLike[str]) -> None:
    """An evaluation report's folder: never a file, and never a run folder, whose
    ``predictions.jsonl`` and README the report would overwrite."""
    out = Path(output)
    if out.exists() and not out.is_dir():
        raise SeqilError(f"--output {out}: a file, not a folder; give a folder for the report")
    held = [name for name in RUN_FILES if (out / name).is_file()]
    if held:
        raise SeqilError(
            f"--output {out} is a run folder (it holds {', '.join(held)}): an evaluation "
            f"never writes into a run's files; give another folder, such as {out / 'eval'}"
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
