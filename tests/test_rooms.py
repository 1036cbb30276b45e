"""The rooms talk to each other only through ``proto/`` (docs/architecture.md, "The rooms").

A room imports ``proto`` and itself, nothing else of ours; ``services/`` wires rooms together and
may import them all, but no room imports it; ``proto`` imports nothing of ours.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OURS = {"actors", "learner", "editor_service", "proto", "services", "benchmarks", "tests", "deploy"}
ALLOWED = {
    "proto": {"proto"},
    "actors": {"actors", "proto"},
    "learner": {"learner", "proto"},
    "editor_service": {"editor_service", "proto"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names & OURS


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_a_room_imports_only_proto_and_itself(room: str) -> None:
    offending = {
        str(path.relative_to(ROOT)): sorted(imported_packages(path) - ALLOWED[room])
        for path in sorted((ROOT / room).rglob("*.py"))
    }
    offending = {k: v for k, v in offending.items() if v}
    assert not offending, f"{room}/ may import only {sorted(ALLOWED[room])}: {offending}"
