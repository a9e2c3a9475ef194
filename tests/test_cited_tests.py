"""The tests RELIABILITY.md and the model card cite as evidence exist: a renamed test left a row pointing
at nothing (``test_client.py::test_grpc_core_s_refusal_at_the_servers_call_limit_...``)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ("RELIABILITY.md", "models/README.md")
# `file.py::test_name`, or `::test_name` for another test of the file named before it
CITED = re.compile(r"`(?:([\w/]*test_\w+\.py))?::(test_\w+)")


def _cited(doc: str) -> list[tuple[str, str]]:
    pairs, file = [], None
    for match in CITED.finditer((ROOT / doc).read_text(encoding="utf-8")):
        file = match.group(1) or file
        assert file is not None, f"{doc}: {match.group(0)} follows no test file"
        pairs.append((file, match.group(2)))
    return pairs


def _test_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {node.name for node in ast.walk(tree) if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)}


@pytest.mark.parametrize("doc", DOCS)
def test_every_cited_test_exists(doc: str) -> None:
    pairs = _cited(doc)
    assert pairs, f"{doc} cites no tests: the pattern no longer matches how it cites them"
    missing = []
    for file, name in pairs:
        paths = [p for p in (ROOT / "tests").rglob(Path(file).name) if str(p).endswith(file)]
        if not paths or not any(name in _test_names(p) for p in paths):
            missing.append(f"{file}::{name}")
    assert not missing, f"{doc} cites tests that do not exist: {missing}"
