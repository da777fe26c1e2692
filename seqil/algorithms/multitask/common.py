"""What every family learner's config does: point the task options at the family file."""

from __future__ import annotations

import json
from typing import Any

from seqil.errors import SeqilError
from seqil.tasks.family import FAMILY_TASK


def set_family_task(config: Any, example: str, task: str = FAMILY_TASK) -> None:
    """Set ``config.task`` to ``task`` (the multitask task, or the pooled one) and
    ``config.task_options`` (a JSON string) to hold ``family`` — from ``config.family``, or
    already there (a saved run's config read back). ``example`` names a family file for
    the error message."""
    if config.data or config.dataset:
        raise SeqilError(
            f"{config.algo} trains on the data its family file names: give --family, not "
            "--data / --dataset"
        )
    options = config.parsed_task_options()
    if config.family is not None:
        options["family"] = config.family
    if options.get("family") is None:
        raise SeqilError(f"{config.algo} needs --family: a family file such as {example}")
    config.task = task
    config.task_options = json.dumps(options)
