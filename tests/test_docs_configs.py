"""Every named configuration (``configs/*.yaml``) has its row in docs/experiments.md's table
"Configurations", so ``make train CONFIG=<name>`` never takes a name a reader cannot look up."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def table_names(page: str) -> set[str]:
    """The names in the first cells of the table under ``## Configurations``."""
    start = page.index("\n## Configurations\n")
    end = page.find("\n## ", start + 1)
    cells = re.findall(r"^\|([^|]*)\|", page[start : end if end != -1 else None], re.MULTILINE)
    return {name for cell in cells for name in re.findall(r"`([\w-]+)`", cell)}


def unlisted_configs(configs: list[str], page: str) -> list[str]:
    return [name for name in configs if name not in table_names(page)]


def test_every_named_configuration_has_its_row() -> None:
    configs = sorted(path.stem for path in (ROOT / "configs").glob("*.yaml"))
    page = (ROOT / "docs" / "experiments.md").read_text(encoding="utf-8")
    assert unlisted_configs(configs, page) == []


def test_a_configuration_without_a_row_is_found() -> None:
    page = (
        "# E\n\n## Configurations\n\n| name | what |\n|---|---|\n| `a`, `b` | two |\n\n"
        "## Next\n\n| `c` | not here |\n"
    )
    assert unlisted_configs(["a", "b", "c"], page) == ["c"]
