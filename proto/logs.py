"""The one logging setup of a process: every room's ``__main__`` calls :func:`setup_logging` first.

Modules log through ``logging.getLogger(__name__)``; only this sets up handlers, so a record looks
the same in every process (and in every service's log under ``services.up`` or ``docker compose``)::

    2026-01-02 10:00:00,123 INFO actors.runner: actor host-1: first edit: host-1/ep-3/enc-0 edited

User-facing output stays where it is: results, tables and progress bars of command-line tools go to
the terminal as they are (``print``, tqdm). ``LOG_LEVEL`` (``DEBUG``, ``INFO``, ``WARNING``, ...;
default ``INFO``) sets how much is logged.
"""

from __future__ import annotations

import logging
import os
import sys

FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
LEVEL_VARIABLE = "LOG_LEVEL"


def setup_logging(level: str | int | None = None) -> None:
    """Log records of this process to stderr, one line each, at ``level`` (default ``$LOG_LEVEL`` or
    ``INFO``). Replaces whatever handlers the root logger had, so it holds also after an import that
    configured logging on its own; a bad level is a ``ValueError`` naming the valid ones."""
    level = level if level is not None else os.environ.get(LEVEL_VARIABLE) or "INFO"
    if isinstance(level, str):
        name = level.strip().upper()
        if name not in logging.getLevelNamesMapping():
            valid = ", ".join(
                n for n in logging.getLevelNamesMapping() if n not in ("WARN", "FATAL", "NOTSET")
            )
            raise ValueError(f"{LEVEL_VARIABLE}={level!r} is not a logging level (one of {valid})")
        level = name
    logging.basicConfig(level=level, format=FORMAT, stream=sys.stderr, force=True)
