"""The scripts' ``--help`` descriptions are whole sentences."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    path
    for folder in ("benchmarks", "scripts", "fuzz", "protos")
    for path in (REPO / folder).rglob("*.py")
    if "__doc__.splitlines()[0]" in path.read_text(encoding="utf-8")
)


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda path: path.relative_to(REPO).as_posix())
def test_a_description_from_the_docstrings_first_line_is_its_whole_first_paragraph(script: Path) -> None:
    """``description=__doc__.splitlines()[0]`` of a first sentence that wraps printed half of it
    (train_paper_gpu.py's ended "(issue: the")."""
    doc = ast.get_docstring(ast.parse(script.read_text(encoding="utf-8")), clean=False)
    assert doc is not None
    assert doc.split("\n\n")[0].strip() == doc.splitlines()[0].strip(), (
        f"{script.name}: its docstring's first paragraph is longer than its first line; describe it "
        'with " ".join(__doc__.split("\\n\\n")[0].split())'
    )


def test_there_are_scripts_to_check() -> None:
    assert len(SCRIPTS) >= 10
