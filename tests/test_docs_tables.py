"""Every Markdown table in README.md, docs/*.md and the committed reports has as many cells in each
row as in its header. GitHub pads a short row with empty cells and drops a long row's extra ones,
so a row that lost a cell (or gained a ``|``) renders without an error, under the wrong headings."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.test_docs_links import FENCE, PAGES, ROOT

DELIMITER = re.compile(r"^\|?\s*:?-+:?\s*(\|\s*:?-+:?\s*)*\|?\s*$")
UNESCAPED_PIPE = re.compile(r"(?<!\\)\|")


def cells(row: str) -> int:
    """The cells of a table row as GitHub splits it: at every ``|`` not escaped as ``\\|`` (inside
    code spans too), the row's leading and trailing ``|`` not counted."""
    row = row.strip()
    row = row.removeprefix("|")
    if row.endswith("|") and not row.endswith("\\|"):
        row = row[:-1]
    return len(UNESCAPED_PIPE.split(row))


def misshapen_rows(text: str) -> list[str]:
    """Each body row of each table in ``text`` whose cell count is not its header's, with its line
    number, both counts and the row's start."""
    lines = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text).split("\n")
    found = []
    for i in range(1, len(lines)):
        if not (DELIMITER.match(lines[i]) and "|" in lines[i] and "|" in lines[i - 1]):
            continue
        width = cells(lines[i - 1])
        if cells(lines[i]) != width:
            found.append(f"line {i + 1}: the delimiter row has {cells(lines[i])} cells, the header {width}")
        j = i + 1
        while j < len(lines) and lines[j].strip().startswith("|"):
            if cells(lines[j]) != width:
                found.append(f"line {j + 1}: {cells(lines[j])} cells, the header {width}: {lines[j][:60]}")
            j += 1
    return found


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_table_row_has_its_headers_cells(page: Path) -> None:
    assert misshapen_rows(page.read_text(encoding="utf-8")) == []


def test_a_short_row_a_long_row_and_a_bad_delimiter_are_found() -> None:
    text = (
        "| a | b | c |\n|---|:-:|--:|\n| 1 | 2 | 3 |\n| 1 | 2 |\n| `x \\| y` | 2 | 3 |\n\n"
        "| a | b |\n|---|---|---|\n| 1 | 2 | 3 |\n\n"
        "```\n| a | b |\n|---|---|\n| 1 |\n```\n"
        "no table | here\n"
    )
    found = misshapen_rows(text)
    assert len(found) == 3, found
    assert found[0].startswith("line 4: 2 cells, the header 3")
    assert found[1].startswith("line 8: the delimiter row has 3 cells, the header 2")
    assert found[2].startswith("line 9: 3 cells, the header 2")
