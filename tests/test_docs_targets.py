"""Every make target and every variable ``make train`` passes on is findable from the README: its
table "Every make target" names each ``.PHONY`` target as ``make <target>``, and its settings table
each ``TRAIN_VARS`` variable."""

from __future__ import annotations

import re

from tests.test_docs_links import PAGES, ROOT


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


def unlisted_train_vars(makefile: str, readme: str) -> list[str]:
    """``TRAIN_VARS`` (what ``make train`` passes on) that no row of the README's tables names."""
    line = re.search(r"^TRAIN_VARS :=(.*)$", makefile, re.MULTILINE)
    assert line, "the Makefile lost its TRAIN_VARS line"
    cells = re.findall(r"^\|([^|]*)\|", readme, re.MULTILINE)
    named = {name for cell in cells for name in re.findall(r"`([A-Z][A-Z0-9_]*)`", cell)}
    return [v for v in line.group(1).split() if v not in named]


def test_the_readme_table_names_every_variable_make_train_passes() -> None:
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert unlisted_train_vars(makefile, readme) == []


def test_a_variable_without_a_row_is_found() -> None:
    readme = "| variable | meaning |\n|---|---|\n| `RATIO` / `STEPS` | two |\n\n`SEED` in prose only\n"
    assert unlisted_train_vars("TRAIN_VARS := RATIO STEPS SEED\n", readme) == ["SEED"]


MAKE_COMMAND = re.compile(r"\bmake ([a-z][\w-]*)((?: +(?:--[\w-]+|[A-Z][A-Z0-9_]*=[^\s`|]*))*)")
"""``make <target>`` and the flags and ``VAR=value`` words that follow it."""


def flags_after_a_target(makefile: str, pages: dict[str, str]) -> list[str]:
    """``make <target> --flag`` in the pages: make takes the flag as its own option and stops (the
    targets take their options as variables, ``make bench ONLY=learner QUICK=1``). Variables are not
    checked: make hands every ``VAR=`` of its command line to the program's environment, which its
    settings read."""
    phony = set(phony_targets(makefile))
    return [
        f"{page}: make {target} {token}"
        for page, text in pages.items()
        for target, rest in MAKE_COMMAND.findall(text)
        if target in phony
        for token in rest.split()
        if token.startswith("--")
    ]


def test_no_documented_make_command_passes_a_flag() -> None:
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    pages = {p.relative_to(ROOT).as_posix(): p.read_text(encoding="utf-8") for p in PAGES}
    assert flags_after_a_target(makefile, pages) == []


def test_a_flag_after_a_target_is_found() -> None:
    makefile = ".PHONY: bench\nbench:\n\tpython -m benchmarks $(if $(QUICK),--quick)\n"
    page = "`make bench --only learner`, `make bench QUICK=1 --quick`, `make bench`, `make nope --x`"
    expected = ["p.md: make bench --only", "p.md: make bench --quick"]
    assert flags_after_a_target(makefile, {"p.md": page}) == expected
