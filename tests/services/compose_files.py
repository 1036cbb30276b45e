"""Small compose files in a test's directory, for the launcher's tests (tests/services/test_up*.py)."""

from __future__ import annotations

from pathlib import Path

import yaml


def write_compose(directory: Path, services: dict, **top: object) -> Path:
    path = directory / "docker-compose.yml"
    path.write_text(yaml.safe_dump({"services": services, **top}, sort_keys=False))
    return path


def started(*names: str) -> dict:
    """``depends_on`` waiting for ``names`` to be started."""
    return {name: {"condition": "service_started"} for name in names}
