"""Every relative link in README.md, docs/*.md and the committed reports (reports/experiments/,
reports/learning/) resolves: the file exists and, for ``#anchor``, a heading of that file has that
anchor by GitHub's rules."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [
    ROOT / "README.md",
    *sorted((ROOT / "docs").glob("*.md")),
    *sorted((ROOT / "reports" / "experiments").rglob("*.md")),
    *sorted((ROOT / "reports" / "learning").rglob("*.md")),
]

FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.MULTILINE)
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.IGNORECASE)  # http:, https:, mailto:, ...


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: its rendered text lower-cased, punctuation (all but ``-``
    and ``_``) dropped, each space a hyphen."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link renders as its text
    text = text.replace("`", "").replace("*", "")
    text = re.sub(r"<[^>]+>", "", text)
    text = re.sub(r"[^\w\- ]", "", text.lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of a Markdown page; a repeated one gets ``-1``, ``-2``, ... as on GitHub."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    for match in HEADING.finditer(FENCE.sub("", page.read_text(encoding="utf-8"))):
        base = github_anchor(match.group(1))
        count = seen.get(base, 0)
        seen[base] = count + 1
        found.add(base if count == 0 else f"{base}-{count}")
    return found


def broken_links(page: Path) -> list[str]:
    """The relative links of ``page`` that do not resolve, each with the reason."""
    text = CODE_SPAN.sub("", FENCE.sub("", page.read_text(encoding="utf-8")))
    broken = []
    for target in LINK.findall(text):
        if EXTERNAL.match(target):
            continue
        path_part, _, anchor = target.partition("#")
        destination = (page.parent / path_part).resolve() if path_part else page
        if not destination.exists():
            broken.append(f"{target}: no file {destination}")
        elif anchor and destination.suffix == ".md" and anchor not in anchors(destination):
            broken.append(f"{target}: {destination.name} has no heading with the anchor #{anchor}")
    return broken


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    assert broken_links(page) == []


def test_a_missing_file_and_a_missing_anchor_are_both_found(tmp_path: Path) -> None:
    (tmp_path / "other.md").write_text("# Other page\n\n## The `POST /edit` call: what it does\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n## Same\n\n## Same\n\n"
        "[ok](other.md#the-post-edit-call-what-it-does) [ok](#same-1) [ok](other.md) "
        "[web](https://example.com/x#y) `[in code](nowhere.md)`\n\n"
        "[gone](missing.md) [bad anchor](other.md#no-such-heading) [bad local](#same-2)\n"
        "```\n[in a block](nowhere-either.md)\n```\n"
    )
    broken = broken_links(page)
    assert len(broken) == 3, broken
    assert broken[0].startswith("missing.md: no file")
    assert broken[1].startswith("other.md#no-such-heading: other.md has no heading")
    assert broken[2].startswith("#same-2: page.md has no heading")


@pytest.mark.parametrize(
    ("heading", "anchor"),
    [
        ("1. Train: `make train RATIO=8`", "1-train-make-train-ratio8"),
        (
            "The precision check: the rule, written before its runs",
            "the-precision-check-the-rule-written-before-its-runs",
        ),
        ("The world: `vilta/Town-v0`", "the-world-viltatown-v0"),
        ("VILTA — a VLM-in-the-loop adversary", "vilta--a-vlm-in-the-loop-adversary"),
        ("R_follow without a leader", "r_follow-without-a-leader"),
    ],
)
def test_anchors_follow_githubs_rules(heading: str, anchor: str) -> None:
    assert github_anchor(heading) == anchor
