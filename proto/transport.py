"""The one Zenoh helper every room uses: a session from the environment, key expressions, asyncio bridge.

Key expressions (docs/architecture.md "The Zenoh keys")::

    actor   --get-->     vilta/edit/{actor_id}          EditRequest JSON -> EditResponse JSON, or an error
    actor   --put-->     vilta/transitions/{actor_id}   binary chunk (proto.chunks)
    learner --put-->     vilta/policy                   binary weights (proto.policy)
    actor   --get-->     vilta/schedule                 next EpisodeSpec JSON
    any     --declare--> vilta/alive/{role}/{id}        liveliness token
    any     --put-->     vilta/stats/{role}/{id}        small JSON, best effort
    services --put-->    vilta/control                  ControlMessage JSON (stop / drain / ratio)

Edits travel as *queries*, not as put/put pairs with correlation ids: zero replies means no editor is
alive (known at once), an error reply means a bad request, a timeout means a slow editor. The editor's
queryable declares itself complete and queriers target one best-matching replier, so two editors
never both call the VLM for one scene.

A typical process::

    with open_session() as session:                   # ZENOH_MODE / ZENOH_CONNECT / ZENOH_LISTEN
        token = session.liveliness().declare_token(alive_key("actor", "3"))
        ...

Always leave the ``with`` (or call ``session.close()``): a process that never closes can hang at exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Protocol

import zenoh
from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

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

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"

Role = Literal["router", "editor", "actor", "learner", "scheduler", "client"]


def edit_key(actor_id: str | int) -> str:
    return f"{EDIT}/{actor_id}"


def transitions_key(actor_id: str | int) -> str:
    return f"{TRANSITIONS}/{actor_id}"


def drained_key(actor_id: str | int) -> str:
    return f"{DRAINED}/{actor_id}"


def alive_key(role: Role, ident: str | int) -> str:
    return f"{ALIVE}/{role}/{ident}"


def stats_key(role: Role, ident: str | int) -> str:
    return f"{STATS}/{role}/{ident}"


class ZenohSettings(BaseSettings):
    """Where a process finds the Zenoh network. Names fixed; compose and the launcher set them."""

    model_config = SettingsConfigDict(extra="ignore", populate_by_name=True, env_ignore_empty=True)

    mode: Literal["client", "peer", "router"] = Field("client", validation_alias="ZENOH_MODE")
    """``client`` for every service (they all meet at the router); ``router`` for services.router."""
    connect: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: [DEFAULT_ROUTER], validation_alias="ZENOH_CONNECT"
    )
    """Comma-separated endpoints, e.g. ``tcp/router:7447`` (actors on other machines: the router's)."""
    listen: Annotated[list[str], NoDecode] = Field(default_factory=list, validation_alias="ZENOH_LISTEN")
    """Comma-separated endpoints to listen on (the router: ``tcp/0.0.0.0:7447``)."""
    retry_init_ms: int = Field(200, ge=10, validation_alias="ZENOH_RETRY_INIT_MS")
    """First reconnect delay; the default Zenoh backoff takes ~4 s to come back after a router restart."""
    retry_max_ms: int = Field(500, ge=10, validation_alias="ZENOH_RETRY_MAX_MS")
    user: str | None = Field(None, validation_alias="ZENOH_USER")
    """Production profile: user/password authentication against the router (see README)."""
    password: SecretStr | None = Field(None, validation_alias="ZENOH_PASSWORD")

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if "/" not in endpoint:
                raise ValueError(f"Zenoh endpoint {endpoint!r} needs a protocol, e.g. tcp/127.0.0.1:7447")
        return value


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A Zenoh config: explicit endpoints, multicast scouting off, fast reconnect."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    endpoints = settings.connect
    if settings.mode == "router" and endpoints == [DEFAULT_ROUTER]:
        endpoints = []  # a router connects to nothing unless told (it would dial itself)
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    retry = {
        "period_init_ms": settings.retry_init_ms,
        "period_max_ms": settings.retry_max_ms,
        "period_increase_factor": 1.5,
    }
    config.insert_json5("connect/retry", json.dumps(retry))
    # A client's open waits for a router at most OPEN_ATTEMPT_MS; open_session retries in Python, so a
    # signal can end a process that waits for its router (a wait inside zenoh.open cannot be interrupted).
    config.insert_json5(
        "connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": OPEN_ATTEMPT_MS})
    )
    config.insert_json5(
        "connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": True})
    )
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(settings.listen))
    if settings.user and settings.password:
        auth = {"user": settings.user, "password": settings.password.get_secret_value()}
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return config


OPEN_ATTEMPT_MS = 1000
"""How long one attempt of a client's open waits for a router."""


def open_session(
    settings: ZenohSettings | None = None, *, wait_s: float | None = None, **overrides: object
) -> zenoh.Session:
    """Open a session from the environment (``ZENOH_*``), with keyword overrides for tests.

    ``open_session(mode="router", listen=["tcp/127.0.0.1:7447"])`` is a router, so local runs and
    CI need no ``zenohd``. A client waits for its router (``wait_s`` at most; None = as long as it
    takes), saying once on stderr what it waits for; after that, reconnection is Zenoh's own.
    """
    settings = settings or ZenohSettings()
    if overrides:
        settings = settings.model_copy(update=overrides)
    config = zenoh_config(settings)
    deadline = None if wait_s is None else time.monotonic() + wait_s
    warned = False
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError as error:
            if settings.mode != "client" or "Unable to connect" not in str(error):
                raise
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(
                    f"no Zenoh router at {', '.join(settings.connect)} after {wait_s} s"
                ) from error
            if not warned:
                print(
                    f"zenoh: waiting for a router at {', '.join(settings.connect)}",
                    file=sys.stderr,
                    flush=True,
                )
                warned = True
            time.sleep(0.2)


def query_options(timeout_s: float) -> dict[str, object]:
    """Options for ``session.get`` on a complete queryable: one best-matching replier, no consolidation."""
    return {
        "target": zenoh.QueryTarget.BEST_MATCHING,
        "consolidation": zenoh.ConsolidationMode.NONE,
        "timeout": timeout_s,
    }


QueryHandler = Callable[[str, bytes], Awaitable[bytes]]
"""``async handler(key, payload) -> reply payload``; raise ``ValueError`` for a bad payload."""


class AsyncQueryable:
    """A queryable whose queries are answered by an ``async`` handler on an asyncio loop.

    The Zenoh callback runs on a Zenoh thread and only schedules work on the loop
    (``call_soon_threadsafe``); each query is replied to (or error-replied) and then dropped, so the
    reply is always sent, also when the handler fails::

        queryable = AsyncQueryable(session, EDIT_ALL, handle, loop=asyncio.get_running_loop())
        ...
        queryable.close()
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        handler: QueryHandler,
        *,
        loop: asyncio.AbstractEventLoop,
        complete: bool = True,
    ) -> None:
        self._handler, self._loop = handler, loop
        self._tasks: set[asyncio.Task] = set()
        self._closed = threading.Event()
        self._queryable = session.declare_queryable(key_expr, self._on_query, complete=complete)

    def _on_query(self, query: zenoh.Query) -> None:
        if self._closed.is_set() or self._loop.is_closed():
            self._error(query, "the service is shutting down")
            return
        try:
            self._loop.call_soon_threadsafe(self._spawn, query)
        except RuntimeError:  # the loop closed between the check and the call
            self._error(query, "the service is shutting down")

    def _spawn(self, query: zenoh.Query) -> None:
        task = self._loop.create_task(self._answer(query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            reply = await self._handler(key, payload)
        except ValueError as error:
            self._error(query, str(error))
        except Exception as error:  # an error reply, never silence
            self._error(query, f"internal error: {type(error).__name__}: {error}")
        else:
            try:
                query.reply(key, reply)
            finally:
                query.drop()

    @staticmethod
    def _error(query: zenoh.Query, message: str) -> None:
        try:
            query.reply_err(json.dumps({"detail": message}))
        finally:
            query.drop()

    @property
    def in_flight(self) -> int:
        return len(self._tasks)

    def close(self) -> None:
        self._closed.set()
        self._queryable.undeclare()


# -- a transport-neutral bus: the same process code over Zenoh or in memory (serial mode) -----------


class Closeable(Protocol):
    def close(self) -> None: ...


@dataclass(frozen=True)
class Reply:
    """One reply to a query: ``ok`` with the replier's payload, or an error with its message bytes."""

    ok: bool
    payload: bytes


class Bus(Protocol):
    """What every process needs from the network; callbacks run on a transport thread: keep them quick.

    A learner, for example::

        bus = open_bus()                                        # or MemoryBus() in serial mode
        token = bus.declare_alive("learner", run_id)
        sub = bus.subscribe(TRANSITIONS_ALL, lambda key, payload: inbox.put(payload))
        bus.put(POLICY, weights)
        replies = bus.query(SCHEDULE, b"{}", timeout_s=5.0)     # [] = nobody serves it
        ...
        sub.close(); token.close(); bus.close()
    """

    def put(self, key: str, payload: bytes, *, best_effort: bool = False) -> None:
        """Reliable and blocking on congestion; ``best_effort`` (stats) drops instead of waiting."""
        ...

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Closeable: ...

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[Reply]: ...

    def serve(self, key_expr: str, handler: Callable[[str, bytes], bytes]) -> Closeable: ...

    def declare_alive(self, role: str, ident: str) -> Closeable: ...

    def alive(self, role: str) -> set[str]: ...

    def close(self) -> None: ...


class _Undeclare:
    def __init__(self, entity: Any) -> None:
        self._entity = entity

    def close(self) -> None:
        with contextlib.suppress(Exception):  # already gone with its session
            self._entity.undeclare()


class ZenohBus:
    """A :class:`Bus` over one Zenoh session. Puts are reliable and block on congestion (transitions
    must not be dropped); liveliness is tracked by a subscriber with history, so ``alive`` is local."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._alive: dict[str, set[str]] = {}
        self._alive_lock = threading.Lock()
        self._liveliness = session.liveliness().declare_subscriber(
            f"{ALIVE}/**", self._on_alive, history=True
        )

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 4:
            return
        role, ident = parts[2], "/".join(parts[3:])
        with self._alive_lock:
            members = self._alive.setdefault(role, set())
            if sample.kind == zenoh.SampleKind.PUT:
                members.add(ident)
            else:
                members.discard(ident)

    def put(self, key: str, payload: bytes, *, best_effort: bool = False) -> None:
        congestion = zenoh.CongestionControl.DROP if best_effort else zenoh.CongestionControl.BLOCK
        self.session.put(key, payload, congestion_control=congestion)

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Closeable:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        return _Undeclare(self.session.declare_subscriber(key_expr, on_sample))

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[Reply]:
        replies = []
        for reply in self.session.get(key, payload=payload, **query_options(timeout_s)):
            if reply.ok is not None:
                replies.append(Reply(True, reply.ok.payload.to_bytes()))
            else:
                replies.append(Reply(False, reply.err.payload.to_bytes()))
        return replies

    def serve(self, key_expr: str, handler: Callable[[str, bytes], bytes]) -> Closeable:
        def on_query(query: zenoh.Query) -> None:
            key = str(query.key_expr)
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                answer = handler(key, payload)
            except ValueError as error:
                query.reply_err(json.dumps({"detail": str(error)}))
            except Exception as error:  # an error reply, never silence
                query.reply_err(json.dumps({"detail": f"internal error: {type(error).__name__}: {error}"}))
            else:
                query.reply(key, answer)
            finally:
                query.drop()

        return _Undeclare(self.session.declare_queryable(key_expr, on_query, complete=True))

    def declare_alive(self, role: str, ident: str) -> Closeable:
        return _Undeclare(self.session.liveliness().declare_token(alive_key(role, ident)))  # type: ignore[arg-type]

    def alive(self, role: str) -> set[str]:
        with self._alive_lock:
            return set(self._alive.get(role, ()))

    def close(self) -> None:
        _Undeclare(self._liveliness).close()
        self.session.close()


def open_bus(settings: ZenohSettings | None = None, **overrides: object) -> ZenohBus:
    """A :class:`ZenohBus` on a session from the environment (see :func:`open_session`)."""
    return ZenohBus(open_session(settings, **overrides))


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


class MemoryBus:
    """A :class:`Bus` inside one process (serial mode and tests): callbacks run on the caller's thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[tuple[str, Callable[[str, bytes], None]]] = []
        self._servers: list[tuple[str, Callable[[str, bytes], bytes]]] = []
        self._alive: dict[str, set[str]] = {}

    def _remover(self, entries: list, entry: object) -> Closeable:
        bus = self

        class _Remove:
            def close(self) -> None:
                with bus._lock, contextlib.suppress(ValueError):
                    entries.remove(entry)

        return _Remove()

    def put(self, key: str, payload: bytes, *, best_effort: bool = False) -> None:
        with self._lock:
            targets = [cb for expr, cb in self._subscribers if key_matches(expr, key)]
        for callback in targets:
            callback(key, bytes(payload))

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Closeable:
        entry = (key_expr, callback)
        with self._lock:
            self._subscribers.append(entry)
        return self._remover(self._subscribers, entry)

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[Reply]:
        with self._lock:
            handlers = [h for expr, h in self._servers if key_matches(expr, key)]
        for handler in handlers[:1]:  # one best-matching replier, as over Zenoh
            try:
                return [Reply(True, handler(key, bytes(payload)))]
            except ValueError as error:
                return [Reply(False, json.dumps({"detail": str(error)}).encode())]
        return []

    def serve(self, key_expr: str, handler: Callable[[str, bytes], bytes]) -> Closeable:
        entry = (key_expr, handler)
        with self._lock:
            self._servers.append(entry)
        return self._remover(self._servers, entry)

    def declare_alive(self, role: str, ident: str) -> Closeable:
        with self._lock:
            self._alive.setdefault(role, set()).add(ident)
        bus = self

        class _Token:
            def close(self) -> None:
                with bus._lock:
                    bus._alive.get(role, set()).discard(ident)

        return _Token()

    def alive(self, role: str) -> set[str]:
        with self._lock:
            return set(self._alive.get(role, ()))

    def close(self) -> None:
        with self._lock:
            self._subscribers.clear()
            self._servers.clear()
