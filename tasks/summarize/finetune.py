"""Fine-tune any seq2seq model on `summarize` with seqil's callbacks: a launcher for the shared
recipe `tasks/finetune.py` with the task fixed (= `python tasks/finetune.py --task summarize ...`).

python tasks/summarize/finetune.py --model t5-small --data PATH --method dagger --epochs 3
python tasks/summarize/finetune.py --help
"""

import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path

TASK = "summarize"
RECIPE = Path(__file__).resolve().parents[1] / "finetune.py"

# tasks/ is not a package: load the recipe by its path, so this works from any directory.
_spec = importlib.util.spec_from_file_location("seqil_finetune_recipe", RECIPE)
recipe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recipe)


def main(argv: Sequence[str] | None = None) -> int:
    """The recipe's `main` on `summarize` (`argv` defaults to `sys.argv[1:]`)."""
    return recipe.main(argv, task=TASK)


if __name__ == "__main__":
    sys.exit(main())
