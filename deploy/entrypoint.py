"""The image's entrypoint: run the service's command as the user who owns the stack's files.

Compose bind-mounts the host's ``./runs`` at ``/app/runs``; the learner's checkpoints, the edit log
and ``summary.json`` land there and must be the invoking user's files, with no chown by hand. Compose
also mounts the project's own ``docker-compose.yml`` read-only at ``/app/deploy/project-owner``, for
its owner only: the user who cloned the project, known even when ``./runs`` does not exist yet::

    started as root (the image default)
        target  = VILTA_UID:VILTA_GID (compose passes the host's ${UID}:${GID} when exported or in .env;
                  a uid alone runs with gid = uid)
                  else the owner of /app/runs when that is not root (the host folder existed)
                  else the owner of the project (/app/deploy/project-owner), root included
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
PROJECT_OWNER = Path("/app/deploy/project-owner")
"""A file of the host's project (compose mounts its docker-compose.yml there): its owner, the cloner."""
DEFAULT_ID = 1000
"""The uid and gid when nothing names the invoking user."""


def _id_from_env(name: str) -> int | None:
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    if not text.isdigit():
        raise SystemExit(f"entrypoint: {name}={text!r}: a numeric id is needed (e.g. $(id -u)), or unset it")
    return int(text)


def _owner(runs: Path, project: Path) -> tuple[int, int] | None:
    """Whose files these are: a non-root owner of ``runs``, else the owner of ``project``, else None."""
    # A root-owned runs folder says nothing: Docker (as root) creates a missing bind-mount source.
    if runs.exists() and runs.stat().st_uid != 0:
        return runs.stat().st_uid, runs.stat().st_gid
    if project.exists():
        return project.stat().st_uid, project.stat().st_gid
    return None


def target_ids(runs: Path, project: Path = PROJECT_OWNER) -> tuple[int, int]:
    """The (uid, gid) to run as: the environment, else the owner of the files, else 1000."""
    uid = _id_from_env("VILTA_UID")
    gid = _id_from_env("VILTA_GID")
    if uid is None:
        owner = _owner(runs, project)
        uid, owner_gid = owner if owner is not None else (DEFAULT_ID, DEFAULT_ID)
        return uid, owner_gid if gid is None else gid
    # A uid given without a gid: that user's own group id, as on most Linux hosts.
    return uid, uid if gid is None else gid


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
