"""The transport-neutral bus every process talks through, over Zenoh or in memory, and the one rule
for answering a query.

``ZenohBus`` (a distributed run) and ``MemoryBus`` (serial mode and tests) implement :class:`Bus`
with the same key matching and one replier per query; ``AsyncQueryable`` serves a key on an asyncio
loop (the editor). All three answer a query through :func:`answer_query`, so a handler that fails
gets the same reply on every path:

* it returns bytes: an ok reply with them;
* it raises ``ValueError`` (a bad request): an error reply ``{"detail": "<the message>"}``;
* it raises anything else, or returns something that is not bytes: an error reply
  ``{"detail": "internal error: <type>: <message>"}``. Never silence: the querier always hears back.

Callbacks run on a transport thread (the caller's, in memory): keep them quick.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from proto.keys import ALIVE, alive_key, key_matches
from proto.zenoh_session import ZenohSettings, open_session, query_options

Handler = Callable[[str, bytes], bytes]
"""``handler(key, payload) -> reply payload``; raise ``ValueError`` for a bad payload."""
QueryHandler = Callable[[str, bytes], Awaitable[bytes]]
"""``async handler(key, payload) -> reply payload``; raise ``ValueError`` for a bad payload."""


@dataclass(frozen=True)
class Reply:
    """One reply to a query: ``ok`` with the replier's payload, or an error with its message bytes."""

    ok: bool
    payload: bytes


def error_reply(message: str) -> Reply:
    """An error reply whose payload is ``{"detail": message}`` (JSON), as REST errors are."""
    return Reply(False, json.dumps({"detail": message}).encode())


def _failed(error: Exception) -> Reply:
    if isinstance(error, ValueError):  # a bad request: the message is for the client
        return error_reply(str(error))
    return error_reply(f"internal error: {type(error).__name__}: {error}")


def _returned(result: object) -> Reply:
    if isinstance(result, bytes | bytearray | memoryview):
        return Reply(True, bytes(result))
    return _failed(TypeError(f"the handler returned {type(result).__name__}, not bytes"))


def answer_query(handler: Handler, key: str, payload: bytes) -> Reply:
    """The reply to one query (the rule above); never raises for what the handler does."""
    try:
        result = handler(key, payload)
    except Exception as error:
        return _failed(error)
    return _returned(result)


async def answer_query_async(handler: QueryHandler, key: str, payload: bytes) -> Reply:
    """:func:`answer_query` for an ``async`` handler."""
    try:
        result = await handler(key, payload)
    except Exception as error:
        return _failed(error)
    return _returned(result)


def _query_payload(query: zenoh.Query) -> bytes:
    return query.payload.to_bytes() if query.payload is not None else b""


def _respond(query: zenoh.Query, reply: Reply) -> None:
    """Send ``reply`` to a Zenoh query and drop it (which finalises the query for its querier)."""
    try:
        if reply.ok:
            query.reply(str(query.key_expr), reply.payload)
        else:
            query.reply_err(reply.payload)
    finally:
        query.drop()


class Closeable(Protocol):
    """What ``subscribe``, ``serve`` and ``declare_alive`` return: ``close()`` undoes it."""

    def close(self) -> None: ...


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

    def serve(self, key_expr: str, handler: Handler) -> Closeable:
        """Answer queries on ``key_expr`` with ``handler``, by :func:`answer_query`'s rule."""
        ...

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

    def serve(self, key_expr: str, handler: Handler) -> Closeable:
        def on_query(query: zenoh.Query) -> None:
            _respond(query, answer_query(handler, str(query.key_expr), _query_payload(query)))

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
    """A :class:`ZenohBus` on a session from the environment (see ``proto.zenoh_session.open_session``)."""
    return ZenohBus(open_session(settings, **overrides))


TIMEOUT_REPLY = Reply(ok=False, payload=b"Timeout")
"""What a query gets when its replier is late: Zenoh's own error reply, which MemoryBus gives too."""


class MemoryBus:
    """A :class:`Bus` inside one process (serial mode and tests).

    Subscribers run on the publisher's thread; a query handler runs on a worker thread that the
    query waits on for at most its timeout."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[tuple[str, Callable[[str, bytes], None]]] = []
        self._servers: list[tuple[str, Handler]] = []
        self._alive: dict[str, set[str]] = {}
        # Queries wait on their replier with a timeout, as Zenoh's do; up to 8 run at once.
        self._queries = ThreadPoolExecutor(8, thread_name_prefix="memorybus-query")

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
        """The best-matching replier's answer, or :data:`TIMEOUT_REPLY` past ``timeout_s``.

        As over Zenoh, a late reply is dropped: the handler runs on a worker thread and finishes
        unseen, so a slow server in serial mode times out exactly as it would in the distributed one."""
        with self._lock:
            handlers = [h for expr, h in self._servers if key_matches(expr, key)]
        if not handlers:
            return []
        future = self._queries.submit(answer_query, handlers[0], key, bytes(payload))
        try:
            return [future.result(timeout=timeout_s)]
        except FutureTimeout:
            return [TIMEOUT_REPLY]

    def serve(self, key_expr: str, handler: Handler) -> Closeable:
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
        self._queries.shutdown(wait=False, cancel_futures=True)


class AsyncQueryable:
    """A Zenoh queryable whose queries are answered by an ``async`` handler on an asyncio loop.

    The Zenoh callback runs on a Zenoh thread and only schedules work on the loop
    (``call_soon_threadsafe``); each query is answered by :func:`answer_query_async` and then
    dropped, so the reply is always sent, also when the handler fails::

        queryable = AsyncQueryable(session, EDIT_ALL, handle, loop=asyncio.get_running_loop())
        ...
        queryable.close()
    """

    SHUTTING_DOWN = "the service is shutting down"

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
            _respond(query, error_reply(self.SHUTTING_DOWN))
            return
        try:
            self._loop.call_soon_threadsafe(self._spawn, query)
        except RuntimeError:  # the loop closed between the check and the call
            _respond(query, error_reply(self.SHUTTING_DOWN))

    def _spawn(self, query: zenoh.Query) -> None:
        task = self._loop.create_task(self._answer(query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, query: zenoh.Query) -> None:
        reply = await answer_query_async(self._handler, str(query.key_expr), _query_payload(query))
        _respond(query, reply)

    @property
    def in_flight(self) -> int:
        return len(self._tasks)

    def close(self) -> None:
        self._closed.set()
        self._queryable.undeclare()
