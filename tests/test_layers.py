"""The package's layers (docs/design.md §8.1), enforced on every import statement.

Lowest first: errors → paths → the pure layer (oracles, metrics, models, runs) → tasks →
mdp (the policy run through the MDP) → algorithms beside evaluation → callbacks and cli.
A module may import its own layer and the ones below it, never above; the learners and the
evaluation are siblings and never import each other. Every ``import`` in a module counts,
including the lazy ones inside functions: a lazy import still ties the layers together.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "seqil"

#: Layer of each top-level part of the package (its first dotted name under ``seqil``).
LAYERS = {
    "errors": 0,
    "paths": 1,
    "oracles": 2,
    "metrics": 2,
    "models": 2,
    "runs": 2,
    "tasks": 3,
    "mdp": 4,
    "algorithms": 5,
    "evaluation": 5,
    "callbacks": 6,
    "cli": 6,
    "study": 6,
    "__init__": 4,  # the package itself: errors and the environments' registration
}

#: Same-layer parts that must not import each other.
SIBLINGS = {("algorithms", "evaluation"), ("evaluation", "algorithms")}

#: The pure layer imports nothing of seqil but errors (and itself).
PURE = {"oracles", "metrics"}

#: The learner families under ``seqil/algorithms/`` (docs/design.md §8.1) and the modules
#: of each that other families may import (their shared machinery); a family's learners
#: are its own. The machinery at ``seqil/algorithms/*.py`` imports no family at all.
FAMILIES = {
    # The multitask learners run BC or DAgger over a task family (and will run them as
    # the inner loop of meta-learning): those two are imitation's shared modules.
    "imitation": {"bc", "dagger"},
    "rl": {"common", "rewards"},
    "reward_learning": {"token_rl"},
    "irl": set(),
    "lazy": set(),
    "multitask": set(),
}


def _part(module: str) -> str:
    """``seqil.algorithms.imitation.dagger`` -> ``algorithms``; ``seqil`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _module_name(path: Path) -> str:
    relative = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(relative.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a file, lazy ones included."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = _module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if not node.level:
                found.append((node.lineno, node.module or ""))
                continue
            # Relative: resolve against the file's package; ``from .. import x`` imports x.
            base = package[: len(package) - node.level + 1]
            if node.module:
                found.append((node.lineno, ".".join([*base, node.module])))
            else:
                found += [(node.lineno, ".".join([*base, a.name])) for a in node.names]
    return found


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def violations(path: Path) -> list[str]:
    """The imports of ``path`` that break the layering, as readable lines."""
    own = _part(_module_name(path))
    if own not in LAYERS:
        return [f"{path}: part {own!r} has no layer in tests/test_layers.py::LAYERS"]
    out = []
    for line, name in _imports(path):
        where = f"{path.relative_to(PACKAGE.parent)}:{line} imports {name}"
        top = name.split(".")[0]
        if top == "tasks" or name.startswith("seqil.finetune"):
            out.append(f"{where}: the library never imports the tasks/ recipes")
            continue
        if top != "seqil":
            continue
        target = _part(name)
        if target not in LAYERS:
            out.append(f"{where}: unknown part {target!r}")
        elif own in PURE and target not in {"errors", own}:
            out.append(f"{where}: {own} imports nothing of seqil but errors")
        elif (own, target) in SIBLINGS:
            out.append(f"{where}: {own} and {target} are siblings")
        elif LAYERS[target] > LAYERS[own]:
            out.append(f"{where}: {own} (layer {LAYERS[own]}) is below {target}")
        elif own == target == "algorithms":
            problem = _family_problem(_module_name(path), name)
            if problem:
                out.append(f"{where}: {problem}")
    return out


def _family(module: str) -> tuple[str | None, str | None]:
    """(family, module within it) of a ``seqil.algorithms`` module; (None, None) for the
    machinery at the top (and the registry)."""
    parts = module.split(".")
    if len(parts) >= 3 and parts[2] in FAMILIES:
        return parts[2], (parts[3] if len(parts) > 3 else None)
    return None, None


def _family_problem(importer: str, imported: str) -> str | None:
    mine, _ = _family(importer)
    theirs, leaf = _family(imported)
    if theirs is None or theirs == mine:
        return None
    if mine is None and importer != "seqil.algorithms":
        return f"the shared machinery imports no learner family ({theirs})"
    if mine is not None and leaf not in FAMILIES[theirs]:
        shared = ", ".join(sorted(FAMILIES[theirs])) or "nothing"
        return f"{theirs} shares only {shared} with other families, not {leaf}"
    return None


def test_every_import_respects_the_layers() -> None:
    broken = [line for path in _modules() for line in violations(path)]
    assert not broken, "\n".join(broken)


@pytest.mark.parametrize(
    ("part", "source", "complaint"),
    [
        ("oracles", "from seqil.tasks import get_task\n", "nothing of seqil but errors"),
        ("metrics", "from seqil.models import load_model\n", "nothing of seqil but errors"),
        ("tasks", "from seqil.algorithms.imitation.dagger import train\n", "is below algorithms"),
        ("evaluation", "def f():\n    from seqil.algorithms import setup\n", "siblings"),
        ("mdp", "import seqil.evaluation.report\n", "is below evaluation"),
        ("algorithms", "from seqil.callbacks import DAggerCallback\n", "is below callbacks"),
        ("models", "from .. import tasks\n", "is below tasks"),
        (
            "algorithms/irl",
            "from seqil.algorithms.reward_learning.gail import train\n",
            "shares only token_rl",
        ),
        ("algorithms", "from seqil.algorithms.rl.common import sample\n", "no learner family"),
        ("cli", "import tasks.finetune\n", "never imports the tasks/ recipes"),
    ],
)
def test_the_checker_catches_each_kind_of_violation(
    tmp_path: Path, monkeypatch, part: str, source: str, complaint: str
) -> None:
    """The check on made-up modules: each rule fires (so a clean run means something)."""
    fake = tmp_path / "seqil"
    (fake / part).mkdir(parents=True)
    path = fake / part / "module.py"
    path.write_text(source, encoding="utf-8")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    found = violations(path)
    assert len(found) == 1 and complaint in found[0], found


def test_the_checker_accepts_allowed_imports(tmp_path: Path, monkeypatch) -> None:
    fake = tmp_path / "seqil"
    (fake / "evaluation").mkdir(parents=True)
    path = fake / "evaluation" / "module.py"
    path.write_text(
        "import torch\nfrom seqil.mdp.rollin import roll_in\nfrom seqil.tasks import get_task\n"
        "from seqil.errors import SeqilError\nfrom . import report\n",
        encoding="utf-8",
    )
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    assert violations(path) == []


def test_help_imports_neither_torch_nor_transformers() -> None:
    """``seqil --help`` (and importing the package) stays instant: no torch, no transformers."""
    code = (
        "import sys\n"
        "from seqil.cli.main import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = sorted(m for m in ('torch', 'transformers', 'datasets', 'evaluate') "
        "if m in sys.modules)\n"
        "print('HEAVY=' + ','.join(heavy))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert result.stdout.strip().splitlines()[-1] == "HEAVY=", result.stdout


def test_the_package_names_no_path_outside_the_repository() -> None:
    """Two docstrings cited ../shared/DESIGN.md, which a user does not have: the package
    cites docs/design.md, and names no file above the repository."""
    import re

    root = Path(__file__).resolve().parents[1]
    outside = re.compile(r"\.\./(shared|\.\.)|shared/DESIGN\.md|/work/")
    hits = [
        f"{path.relative_to(root)}:{number}"
        for path in sorted((root / "seqil").rglob("*.py"))
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if outside.search(line)
    ]
    assert not hits, hits
