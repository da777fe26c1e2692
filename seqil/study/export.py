"""A finished study's records without its weights: what a repository commits so readers see
the result without rerunning it (``seqil study --config S --export DIR``).

``DIR`` gets the report (``report.md``, ``report.json``, the PNGs), the cached anchors, the
study file, and per finished cell its records — ``score.json`` (the resume mark),
``metrics.json``, ``config.seqil.json`` (the run's full config), ``cell.json`` and the
model card ``README.md`` — in the cell's own folder. No weights, tokenizers, predictions
or logs. ``records.json`` is the versioned manifest (format, version, the study's name,
every file copied).

``DIR`` is itself a study output folder: ``seqil study --config S --output-dir DIR
--report-only`` rebuilds the same report from the records (the anchors come from the
cached ``anchors.json``; a cell without its tokenizer is identified by the digest its
``score.json`` recorded), and a run with ``--output-dir DIR`` skips every exported cell.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from seqil.errors import SeqilError
from seqil.study.config import StudyConfig

RECORDS_FILE = "records.json"
RECORDS_FORMAT = "seqil.study_records"
RECORDS_VERSION = 1

#: A cell's files that are records (small, no weights), in the order they are copied.
CELL_RECORDS = ("score.json", "metrics.json", "config.seqil.json", "cell.json", "README.md")
#: The study folder's own files that are copied when present.
STUDY_RECORDS = ("report.md", "report.json", "anchors.json")


def export_records(config: StudyConfig, cells: Sequence[Any], target: str | Path) -> Path:
    """Copy the report and every finished cell's records into ``target``; returns the
    manifest's path. Refuses a target inside a cell folder or equal to the output folder."""
    from seqil.runs import write_json_atomic

    source = Path(config.output_dir).resolve()
    target = Path(target)
    if target.resolve() == source:
        raise SeqilError(f"--export {target}: that is the study's own output folder")
    if not (source / "report.json").is_file():
        raise SeqilError(f"{source}: no report.json to export (run the study or --report-only)")
    target.mkdir(parents=True, exist_ok=True)
    copied: list[str] = []

    def copy(path: Path, relative: Path) -> None:
        destination = target / relative
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, destination)
        copied.append(relative.as_posix())

    for name in STUDY_RECORDS:
        if (source / name).is_file():
            copy(source / name, Path(name))
    for figure in sorted(source.glob("*.png")):
        copy(figure, Path(figure.name))
    if config.path and Path(config.path).is_file():
        copy(Path(config.path), Path("study.yaml"))
    finished = [c for c in cells if c.finished]
    for cell in finished:
        for name in CELL_RECORDS:
            if (cell.directory / name).is_file():
                copy(cell.directory / name, Path(cell.name) / name)
    manifest = target / RECORDS_FILE
    write_json_atomic(
        manifest,
        {
            "format": RECORDS_FORMAT,
            "version": RECORDS_VERSION,
            "study": config.name,
            "cells": [c.name for c in finished],
            "files": copied,
        },
    )
    return manifest
