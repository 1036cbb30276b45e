"""Actors yield the CPU to the learner across sessions (Linux autogroups), not only inside their own."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from actors.__main__ import AUTOGROUP


@pytest.mark.skipif(not AUTOGROUP.exists(), reason="needs Linux autogroup scheduling")
def test_the_actor_nice_reaches_its_sessions_autogroup() -> None:
    code = "from actors.__main__ import yield_cpu; yield_cpu(7); print(open('/proc/self/autogroup').read())"
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        check=True,
        start_new_session=True,  # as the launcher starts each service
    ).stdout
    assert out.strip().endswith("nice 7"), out
