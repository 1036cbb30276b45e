"""The one logging setup of a process: format, level from LOG_LEVEL, a clear error for a bad level."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PROBE = "from proto.logs import setup_logging; import logging; setup_logging(); " + (
    "logging.getLogger('actors.runner').info('shown'); logging.getLogger('x').debug('hidden')"
)


def run(env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """A fresh process (the setup replaces the root logger's handlers, which pytest uses)."""
    return subprocess.run(
        [sys.executable, "-c", PROBE],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_records_go_to_stderr_one_line_each_at_info() -> None:
    result = run({"PYTHONPATH": "."})
    assert result.returncode == 0, result.stderr
    assert result.stdout == ""
    [line] = result.stderr.splitlines()
    assert line.endswith(" INFO actors.runner: shown"), line


def test_log_level_comes_from_the_environment() -> None:
    result = run({"PYTHONPATH": ".", "LOG_LEVEL": "debug"})
    assert "DEBUG x: hidden" in result.stderr
    assert run({"PYTHONPATH": ".", "LOG_LEVEL": "WARNING"}).stderr == ""


def test_a_bad_level_names_the_valid_ones() -> None:
    from proto.logs import setup_logging

    with pytest.raises(ValueError, match=r"LOG_LEVEL='loud' is not a logging level.*INFO"):
        setup_logging("loud")
