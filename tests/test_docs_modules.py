"""Every module of the rooms has one line in docs/architecture.md's room tables ("Every module,
room by room"): one row whose first cell is the module's path (a package's ``__init__.py`` is its
folder, ``actors/town/``), and every row names a module there is."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = ROOT / "docs" / "architecture.md"
ROOMS = ("proto", "actors", "editor_service", "learner", "services", "benchmarks")
SECTION = "\n### Every module, room by room\n"
ROW = re.compile(r"^\|\s*`([^`]+)`\s*\|", re.MULTILINE)


def module_names(root: Path) -> list[str]:
    """The name each module of the rooms goes by in the tables: its path, or its folder's for an
    ``__init__.py``."""
    names = []
    for room in ROOMS:
        for path in sorted((root / room).rglob("*.py")):
            relative = path.relative_to(root)
            if "__pycache__" in relative.parts:
                continue
            names.append(
                f"{relative.parent.as_posix()}/" if path.name == "__init__.py" else relative.as_posix()
            )
    return names


def first_cells(page: str) -> list[str]:
    """The first cells of the table rows under "Every module, room by room" (to the next ``## ``)."""
    start = page.index(SECTION)
    end = page.find("\n## ", start + 1)
    return ROW.findall(page[start : end if end != -1 else None])


def rows_of(page: str) -> set[str]:
    return set(first_cells(page))


def repeated_rows(page: str) -> list[str]:
    """Modules with more than one row (each has one line)."""
    cells = first_cells(page)
    return sorted({cell for cell in cells if cells.count(cell) > 1})


def unnamed_modules(root: Path, page: str) -> list[str]:
    return [name for name in module_names(root) if name not in rows_of(page)]


def test_every_module_of_the_rooms_has_its_line() -> None:
    missing = unnamed_modules(ROOT, ARCHITECTURE.read_text(encoding="utf-8"))
    assert missing == [], f"docs/architecture.md, 'Every module, room by room', lacks a row for: {missing}"


def test_every_module_has_one_line_only() -> None:
    assert repeated_rows(ARCHITECTURE.read_text(encoding="utf-8")) == []


def stale_rows(root: Path, page: str) -> list[str]:
    """Rows that name no module there is (moved or removed: the line goes with it)."""
    names = set(module_names(root))
    return [cell for cell in first_cells(page) if cell not in names]


def test_every_line_names_a_module_there_is() -> None:
    assert stale_rows(ROOT, ARCHITECTURE.read_text(encoding="utf-8")) == []


def test_a_line_for_a_removed_module_is_found(tmp_path: Path) -> None:
    (tmp_path / "proto").mkdir()
    (tmp_path / "proto" / "kept.py").write_text("")
    page = f"## The rooms\n{SECTION}\n| `proto/kept.py` | kept |\n| `proto/gone.py` | removed |\n"
    assert stale_rows(tmp_path, page) == ["proto/gone.py"]


def test_a_module_with_two_rows_is_found() -> None:
    page = f"## The rooms\n{SECTION}\n| `proto/a.py` | one |\n| `proto/b.py` | b |\n| `proto/a.py` | two |\n"
    assert repeated_rows(page) == ["proto/a.py"]


def test_a_new_module_without_a_line_is_found(tmp_path: Path) -> None:
    (tmp_path / "proto" / "sub").mkdir(parents=True)
    for name in ("__init__.py", "named.py", "sub/__init__.py", "sub/new.py"):
        (tmp_path / "proto" / name).write_text("")
    page = (
        f"# Architecture\n\n## The rooms\n{SECTION}\n| module | what |\n|---|---|\n"
        "| `proto/` | contracts |\n| `proto/named.py` | named |\n| `proto/sub/` | a package |\n\n"
        "## Next\n\n| `proto/sub/new.py` | named outside the rooms' section: does not count |\n"
    )
    assert unnamed_modules(tmp_path, page) == ["proto/sub/new.py"]
