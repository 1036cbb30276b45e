"""The Zenoh key expressions every room uses, and key-expression matching.

docs/architecture.md, "The Zenoh keys"::

    actor   --get-->     vilta/edit/{actor_id}          EditRequest JSON -> EditResponse JSON, or an error
    actor   --put-->     vilta/transitions/{actor_id}   binary chunk (proto.chunks)
    learner --put-->     vilta/policy                   binary weights (proto.policy)
    actor   --get-->     vilta/schedule                 next EpisodeSpec JSON
    any     --declare--> vilta/alive/{role}/{id}        liveliness token
    any     --put-->     vilta/stats/{role}/{id}        small JSON, best effort
    services --put-->    vilta/control                  ControlMessage JSON (stop / drain / received / ratio)
    actor   --put-->     vilta/drained/{actor_id}       the actor's end-of-run ControlMessage ``drained``
    actor   --put-->     vilta/outcomes/{actor_id}      an ended episode's EpisodeOutcome (proto.threats)

Edits travel as *queries*, not as put/put pairs with correlation ids: zero replies means no editor is
alive (known at once), an error reply means a bad request, a timeout means a slow editor. Pure
strings: this module imports no transport.
"""

from __future__ import annotations

from typing import Literal

ROOT = "vilta"
EDIT = f"{ROOT}/edit"
EDIT_ALL = f"{EDIT}/**"
TRANSITIONS = f"{ROOT}/transitions"
TRANSITIONS_ALL = f"{TRANSITIONS}/*"
POLICY = f"{ROOT}/policy"
SCHEDULE = f"{ROOT}/schedule"
ALIVE = f"{ROOT}/alive"
STATS = f"{ROOT}/stats"
CONTROL = f"{ROOT}/control"
DRAINED = f"{ROOT}/drained"
"""``vilta/drained/{actor_id}``: an actor's end-of-run report (a ``ControlMessage`` ``drained``) on a
key of its own, so the production ACL lets actors put there and nowhere on ``vilta/control``."""
DRAINED_ALL = f"{DRAINED}/*"
OUTCOMES = f"{ROOT}/outcomes"
"""``vilta/outcomes/{actor_id}``: an ended episode's outcome for the scheduler's learned threat
selection and adaptive ratio (``proto.threats.EpisodeOutcome``), put only where the spec asks."""
OUTCOMES_ALL = f"{OUTCOMES}/*"

Role = Literal["router", "editor", "actor", "learner", "scheduler", "client"]
"""The roles of ``vilta/alive/{role}/{id}`` and ``vilta/stats/{role}/{id}``."""


def edit_key(actor_id: str | int) -> str:
    """Where an actor asks for its edits: ``vilta/edit/{actor_id}``."""
    return f"{EDIT}/{actor_id}"


def transitions_key(actor_id: str | int) -> str:
    """Where an actor puts its chunks: ``vilta/transitions/{actor_id}``."""
    return f"{TRANSITIONS}/{actor_id}"


def drained_key(actor_id: str | int) -> str:
    """Where an actor puts its ``drained`` report: ``vilta/drained/{actor_id}``."""
    return f"{DRAINED}/{actor_id}"


def outcomes_key(actor_id: str | int) -> str:
    """Where an actor reports its ended episodes to the scheduler: ``vilta/outcomes/{actor_id}``."""
    return f"{OUTCOMES}/{actor_id}"


def alive_key(role: Role, ident: str | int) -> str:
    """A process's liveliness token: ``vilta/alive/{role}/{id}``."""
    return f"{ALIVE}/{role}/{ident}"


def stats_key(role: Role, ident: str | int) -> str:
    """A process's best-effort stats: ``vilta/stats/{role}/{id}``."""
    return f"{STATS}/{role}/{ident}"


def key_matches(key_expr: str, key: str) -> bool:
    """Zenoh key-expression matching for the forms we use: literal chunks, ``*`` (one chunk), ``**``."""

    def match(pattern: list[str], parts: list[str]) -> bool:
        if not pattern:
            return not parts
        head, rest = pattern[0], pattern[1:]
        if head == "**":
            return any(match(rest, parts[i:]) for i in range(len(parts) + 1))
        if not parts:
            return False
        return (head == "*" or head == parts[0]) and match(rest, parts[1:])

    return match(key_expr.split("/"), key.split("/"))
