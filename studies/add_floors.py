"""Add the strongest floors (``seqil.study.baselines.strongest_floor``) to an exported
study, whose cells kept no tokenizer: each task's tokenizer is rebuilt by a one-step run
of its BC seed-0 cell's own ``seqil train`` command (the tokenizer depends on the data and
the options, not on training), checked against the digest the export recorded, and the
floor measured on the study's test rows is written into the export's ``anchors.json``.
Then ``seqil study --report-only`` rebuilds the report with the floors as BC's gate.

    python studies/add_floors.py studies/results/talk
    seqil study --config studies/talk.yaml --output-dir studies/results/talk --report-only
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def one_step_run(train_argv: list[str], what: str) -> Iterator[Path]:
    """A scratch run folder trained for one step with ``train_argv`` (``seqil train``'s
    options, ``--output-dir`` left out): the tokenizer a study's cells trained, rebuilt
    (it depends on the data and the options, not on training), for the floors."""
    from seqil.cli.main import main as seqil

    with tempfile.TemporaryDirectory() as scratch:
        run = Path(scratch) / "run"
        argv = ["train", *train_argv, "--output-dir", str(run), "--max-steps", "1",
                "--max-eval-examples", "1", "--disable-tqdm", "true"]  # fmt: skip
        if seqil(argv) != 0:
            raise SystemExit(f"{what}: the one-step run failed")
        yield run


def main(argv: list[str] | None = None) -> int:
    from seqil.runs import write_json_atomic
    from seqil.study.baselines import ANCHORS_FILE, measure_floors
    from seqil.study.runner import tokenizer_digest

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("export", help="an exported study folder (anchors.json, cells)")
    args = parser.parse_args(argv)
    export = Path(args.export)
    payload = json.loads((export / ANCHORS_FILE).read_text(encoding="utf-8"))
    for key, anchor in payload["anchors"].items():
        cell_file = export / key / "bc" / "seed-0" / "cell.json"
        if not cell_file.is_file():  # an anchor the cache keeps for a task not in this study
            print(f"{key}: no BC seed-0 cell here; left as it is", flush=True)
            continue
        cell = json.loads(cell_file.read_text(encoding="utf-8"))
        argv_ = [a for a in cell["train_argv"] if a != "--resume"]
        at = argv_.index("--output-dir")
        argv_ = argv_[:at] + argv_[at + 2 :]
        with one_step_run(argv_, key) as run:
            digest = tokenizer_digest(run)
            if digest != anchor["signature"]["tokenizer_digest"]:
                raise SystemExit(f"{key}: the rebuilt tokenizer differs from the study's")
            floors = measure_floors(run, split=anchor["signature"]["split"],
                                    max_examples=anchor["signature"]["max_examples"])  # fmt: skip
        anchor["strongest"] = floors["strongest"]
        name, metrics = floors["strongest"]["name"], floors["strongest"]["metrics"]
        print(f"{key}: {name}: {json.dumps(metrics)}", flush=True)
    write_json_atomic(export / ANCHORS_FILE, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
