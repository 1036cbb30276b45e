"""The image's entrypoint: run the service's command as the user who owns the stack's files.

Compose bind-mounts the host's ``./runs`` at ``/app/runs``; the learner's checkpoints, the edit log
and ``summary.json`` land there and must be the invoking user's files, with no chown by hand::

    started as root (the image default)
        target  = VILTA_UID:VILTA_GID (compose passes the host's ${UID}:${GID} when exported or in .env)
                  else the owner of /app/runs when that is not root (the host folder existed)
                  else 1000:1000 (the first user on most Linux hosts)
        /app/runs owned by root (Docker created the missing host folder)?  hand it to the target
        drop to the target (no supplementary groups) and exec the command
    started as another user (compose ``user:``, Kubernetes runAsUser)
        exec the command as it is

Target uid 0 (a root invoker) runs as root. A runs folder the target cannot write is an error
before the service starts, naming the folder and the fix.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

RUNS = Path("/app/runs")
DEFAULT_ID = 1000
"""The uid and gid when nothing names the invoking user."""


def _id_from_env(name: str) -> int | None:
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    if not text.isdigit():
        raise SystemExit(f"entrypoint: {name}={text!r}: a numeric id is needed (e.g. $(id -u)), or unset it")
    return int(text)


def target_ids(runs: Path) -> tuple[int, int]:
    """The (uid, gid) to run as: the environment, else the runs folder's owner, else 1000."""
    owner = runs.stat() if runs.exists() else None
    uid = _id_from_env("VILTA_UID")
    gid = _id_from_env("VILTA_GID")
    if uid is None:
        uid = owner.st_uid if owner is not None and owner.st_uid != 0 else DEFAULT_ID
    if gid is None:
        gid = owner.st_gid if owner is not None and owner.st_uid != 0 else uid
    return uid, gid


def drop_to(uid: int, gid: int, runs: Path) -> None:
    """Hand a root-owned ``runs`` to ``uid:gid`` (top level only) and become that user."""
    if runs.exists() and runs.stat().st_uid == 0 and uid != 0:
        os.chown(runs, uid, gid)
    if uid == 0 and gid == 0:
        return
    os.setgroups([])
    os.setgid(gid)
    os.setuid(uid)


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit("entrypoint: no command given (compose services set `command:`)")
    if os.getuid() == 0:
        uid, gid = target_ids(RUNS)
        drop_to(uid, gid, RUNS)
    if RUNS.exists() and not os.access(RUNS, os.W_OK | os.X_OK):
        raise SystemExit(
            f"entrypoint: {RUNS} (the host's ./runs) is not writable by uid {os.getuid()}: "
            "set UID and GID (in .env or exported) to the owner of ./runs"
        )
    os.execvp(argv[0], argv)


if __name__ == "__main__":
    main(sys.argv[1:])
