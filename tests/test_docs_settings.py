"""Every setting of the editor service is in docs/editor.md's table, by its environment name."""

from __future__ import annotations

import re
from pathlib import Path

from pydantic import AliasChoices

from editor_service.settings import EditorSettings

ROOT = Path(__file__).resolve().parents[1]


def environment_names(settings: type[EditorSettings]) -> list[str]:
    """The variable each field is read from (the first of its alias choices)."""
    names = []
    for field in settings.model_fields.values():
        alias = field.validation_alias
        if isinstance(alias, AliasChoices):
            alias = alias.choices[0]
        if isinstance(alias, str):
            names.append(alias)
    return names


def undocumented(names: list[str], page: str) -> list[str]:
    """The names no table row of ``page`` starts with (``| `A` / `B` | ...`` documents both)."""
    cells = re.findall(r"^\|([^|]*)\|", page, re.MULTILINE)
    documented = {name for cell in cells for name in re.findall(r"`([A-Z][A-Z0-9_]*)`", cell)}
    return [name for name in names if name not in documented]


def test_every_editor_setting_is_documented() -> None:
    page = (ROOT / "docs" / "editor.md").read_text(encoding="utf-8")
    assert undocumented(environment_names(EditorSettings), page) == []


def test_a_setting_without_a_row_is_found() -> None:
    page = "| variable | meaning |\n|---|---|\n| `A_ONE` / `A_TWO` | two |\n\nText naming `A_THREE`.\n"
    assert undocumented(["A_ONE", "A_TWO", "A_THREE"], page) == ["A_THREE"]
