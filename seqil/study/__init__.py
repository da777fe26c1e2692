"""Studies: tasks × learners × seeds (× shares of the demonstrations) as one command.

``seqil study --config study.yaml`` (docs/design.md §11.1):

- :mod:`seqil.study.config`: the YAML file, validated into a frozen ``StudyConfig``;
- :mod:`seqil.study.runner`: the cells — one ``seqil train`` run and its test evaluation
  each, resumable (a cell with ``score.json`` is skipped), ``jobs`` processes at a time;
- :mod:`seqil.study.baselines`: the normalisation anchors (random allowed-action policy = 0,
  oracle = 1) and each task's trivial policy, measured once and cached;
- :mod:`seqil.study.export`: the report and the cells' records without weights (what a
  repository commits; itself an output folder a report or a resumed run reads);
- :mod:`seqil.study.report`: per-task and aggregate statistics with stratified-bootstrap
  intervals, performance profiles and probabilities of improvement (rliable), as
  ``report.md``, ``report.json`` and PNG figures.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from seqil.study.config import StudyConfig, load_study, parse_study

__all__ = ["StudyConfig", "load_study", "parse_study", "run_study"]


def run_study(
    config: StudyConfig,
    *,
    dry_run: bool = False,
    report_only: bool = False,
    progress: bool = True,
    export: str | None = None,
    log: Callable[[str], None] = print,
) -> int:
    """Run the study's unfinished cells, then write its report; the exit status (0: every
    cell finished, 1: some failed or did not run — the report covers the finished ones).
    ``export``: also copy the report and every finished cell's records, without weights,
    into that folder (:mod:`seqil.study.export`)."""
    from seqil.errors import SeqilError
    from seqil.study.runner import plan, run_cells

    cells = plan(config, check=not report_only)
    if dry_run:
        _print_plan(config, cells, log)
        return 0
    if not report_only:
        pending = [c for c in cells if not c.finished]
        log(f"study {config.name}: {len(cells)} cells, {len(cells) - len(pending)} finished, "
            f"{len(pending)} to run ({config.jobs} at a time, {config.threads} thread(s) each) "
            f"in {config.output_dir}")  # fmt: skip
        run_cells(
            cells, jobs=config.jobs, threads=config.threads, split=config.test_split,
            max_test_examples=config.max_test_examples, progress=progress, log=log,
        )  # fmt: skip
    if not any(c.finished for c in cells):
        raise SeqilError(f"{config.output_dir}: no finished cell to report on")
    from seqil.study.report import write_study_report

    report = write_study_report(config, cells, log=log)
    counts = report["cells"]
    log(
        f"report: {config.output_dir}/report.md (and report.json, *.png); "
        f"{counts['finished']} of {counts['total']} cells finished, {counts['failed']} failed"
    )
    if export:
        from seqil.study.export import export_records

        manifest = export_records(config, cells, export)
        log(f"records of {counts['finished']} cells and the report: {manifest.parent} "
            f"(manifest {manifest.name}; no weights)")  # fmt: skip
    return 0 if counts["finished"] == counts["total"] else 1


def _print_plan(config: StudyConfig, cells: list[Any], log: Callable[[str], None]) -> None:
    from collections import Counter

    statuses = [c.status() for c in cells]
    log(
        f"study {config.name}: {len(cells)} cells in {config.output_dir} "
        f"({', '.join(f'{n} {s}' for s, n in sorted(Counter(statuses).items()))})"
    )
    for cell, status in zip(cells, statuses, strict=True):
        log(f"  {status:<8} {cell.name}: {cell.command()}")
