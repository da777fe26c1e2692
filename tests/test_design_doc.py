"""The design document stays honest: its module paths exist, its sections are numbered
consistently, and every "docs/design.md §N" citation in the code names one of its sections.

Docstrings cite the design by section number; a section renumbered or removed, or a module
moved without the document following, would leave citations and paths pointing nowhere.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"

# "## 3. Oracles" or "### 3.2 The compact cost table".
_HEADING = re.compile(r"^(#{2,6})\s+(\d+(?:\.\d+)*)\.?\s+\S", re.MULTILINE)
# "docs/design.md §4", "docs/design.md §1, §3", "docs/design.md §4.2 and §5" (also across a
# line break inside a docstring).
_CITATION = re.compile(r"docs/design\.md((?:[\s,]*(?:and\s+)?§\d+(?:\.\d+)*)+)")
_SECTION = re.compile(r"§(\d+(?:\.\d+)*)")
# A module path such as seqil/oracles/rouge.py or seqil/runs.py, not part of a longer path.
_MODULE = re.compile(r"(?<![\w./-])seqil/(?:[A-Za-z_][A-Za-z0-9_]*/)*[A-Za-z_][A-Za-z0-9_]*\.py")
# Where citations may appear: the package, its tests, the recipes and the benchmarks.
_CITING_TREES = ("seqil", "tests", "tasks", "benchmarks")


def section_numbers(text: str) -> list[str]:
    """The numbers of the document's numbered headings (level 2 and below), in order."""
    return [match.group(2) for match in _HEADING.finditer(text)]


def cited_sections(text: str) -> list[str]:
    """Every section number cited as "docs/design.md §N[.M]" in ``text``."""
    out: list[str] = []
    for citation in _CITATION.finditer(text):
        out.extend(_SECTION.findall(citation.group(1)))
    return out


def module_paths(text: str) -> list[str]:
    """Every ``seqil/...py`` module path named in ``text``, once each, in order."""
    return list(dict.fromkeys(_MODULE.findall(text)))


@pytest.fixture(scope="module")
def design_text() -> str:
    assert DESIGN.is_file(), f"{DESIGN.relative_to(ROOT)} is missing"
    return DESIGN.read_text(encoding="utf-8")


def test_design_document_exists_and_has_sections(design_text: str) -> None:
    numbers = section_numbers(design_text)
    assert numbers, "docs/design.md has no numbered sections (## 1. Title)"
    assert len(numbers) == len(set(numbers)), "a section number is used twice"


def test_sections_are_numbered_in_order(design_text: str) -> None:
    """Top-level sections count 1, 2, 3 …; each subsection N.M sits under section N, and
    its M counts 1, 2, 3 … there — so a citation's number says where to look."""
    current: list[int] = []
    for match in _HEADING.finditer(design_text):
        level = len(match.group(1)) - 2  # "##" is depth 0
        number = [int(part) for part in match.group(2).split(".")]
        assert len(number) == level + 1, (
            f"heading {match.group(0)!r}: a level-{level + 2} heading needs a number with "
            f"{level + 1} part(s)"
        )
        if level == 0:
            expected = [current[0] + 1] if current else [1]
        else:
            assert len(current) >= level, f"heading {match.group(0)!r} has no parent section"
            parent = current[:level]
            following = current[level] + 1 if len(current) > level else 1
            expected = [*parent, following]
        assert number == expected, (
            f"heading {match.group(0)!r} should be numbered {'.'.join(map(str, expected))}"
        )
        current = number


def test_every_named_module_exists(design_text: str) -> None:
    paths = module_paths(design_text)
    assert paths, "docs/design.md names no module paths"
    missing = [path for path in paths if not (ROOT / path).is_file()]
    assert not missing, f"docs/design.md names modules that do not exist: {missing}"


def test_every_citation_names_an_existing_section(design_text: str) -> None:
    sections = set(section_numbers(design_text))
    dangling: list[str] = []
    for tree in _CITING_TREES:
        for path in sorted((ROOT / tree).rglob("*.py")):
            if path == Path(__file__).resolve():
                continue
            text = path.read_text(encoding="utf-8")
            for number in cited_sections(text):
                if number not in sections:
                    dangling.append(f"{path.relative_to(ROOT)}: §{number}")
    assert not dangling, f"citations of sections docs/design.md does not have: {dangling}"


def test_the_parsers_read_what_the_code_writes() -> None:
    """The three patterns above on hand-written examples (else the checks pass vacuously)."""
    doc = "# Title\n\n## 1. MDP\n\n### 1.1 State\n\n## 2. Oracles\n\n### 2.10 Tests\n"
    assert section_numbers(doc) == ["1", "1.1", "2", "2.10"]
    code = (
        '"""Rewards (docs/design.md §2.4, §4.9).\n'
        "DAgger (Ross et al. 2011; docs/design.md §4.4 and §4.5). See docs/design.md\n"
        "    §5 for the figures; DESIGN.md §3 is the old reference; docs/design.md alone."
    )
    assert cited_sections(code) == ["2.4", "4.9", "4.4", "4.5", "5"]
    text = (
        "`seqil/oracles/rouge.py`, seqil/runs.py, `seqil/mdp/rollin.py` and again "
        "seqil/runs.py; not ../shared/seqil/x.py nor tasks/finetune.py"
    )
    assert module_paths(text) == ["seqil/oracles/rouge.py", "seqil/runs.py", "seqil/mdp/rollin.py"]
