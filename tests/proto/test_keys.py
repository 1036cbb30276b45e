"""Key-expression matching, as the in-memory bus does it (the forms our keys use)."""

from __future__ import annotations

import pytest

from proto.keys import key_matches


@pytest.mark.parametrize(
    ("expr", "key", "expected"),
    [
        ("vilta/edit/**", "vilta/edit/3", True),
        ("vilta/edit/**", "vilta/edit/a/b", True),
        ("vilta/edit/**", "vilta/edit", True),
        ("vilta/transitions/*", "vilta/transitions/7", True),
        ("vilta/transitions/*", "vilta/transitions/7/x", False),
        ("vilta/policy", "vilta/policy", True),
        ("vilta/policy", "vilta/policyx", False),
        ("vilta/*/x", "vilta/a/y", False),
    ],
)
def test_key_matches(expr: str, key: str, expected: bool) -> None:
    assert key_matches(expr, key) is expected
