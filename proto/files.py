"""Files written whole or not at all, so that a reader (a restarted runner deciding what is done, a
resumed learner, a status poller) never finds half of one::

    write_atomic(run_dir / "summary.json", json.dumps(summary) + "\\n")
    write_atomic(run_dir / "policy.bin", weights)

The data goes to a temp file beside the target (same folder, so the same filesystem), which then
replaces the target in one ``os.replace``; a write that fails leaves the old file as it was.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path


def write_atomic(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")  # one per writer
    try:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
