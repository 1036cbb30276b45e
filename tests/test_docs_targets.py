"""Every make target a user can run is findable from the README: its table "Every make target"
names each ``.PHONY`` target of the Makefile as ``make <target>``."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def phony_targets(makefile: str) -> list[str]:
    """The targets of every ``.PHONY:`` line, in order."""
    return [t for line in re.findall(r"^\.PHONY:(.*)$", makefile, re.MULTILINE) for t in line.split()]


def unnamed_targets(makefile: str, readme: str) -> list[str]:
    named = set(re.findall(r"`make ([\w-]+)", readme))
    return [t for t in phony_targets(makefile) if t not in named]


def test_the_readme_names_every_make_target() -> None:
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert unnamed_targets(makefile, readme) == []


def test_a_target_the_readme_does_not_name_is_found() -> None:
    makefile = ".PHONY: setup test\n.PHONY: new-one\nsetup:\n\ttrue\n"
    assert unnamed_targets(makefile, "`make setup` / `make test`, and `make test-all`") == ["new-one"]
