"""The editor's Zenoh side: a session, the ``vilta/edit/**`` queryable and the liveliness token.

Why a background thread: in client mode ``zenoh.open`` blocks until a router answers (the transport
helper retries forever, so that start-up order does not matter). The service must serve REST and say
"not ready" meanwhile, so the session is opened on its own daemon thread; once it is open, the
queryable (declared complete: queriers pick one best-matching editor) and the token
``vilta/alive/editor/{id}`` are declared on the event loop, where the queries are answered::

    link = ZenohLink(ZenohSettings(), handler, editor_id="editor-1", loop=asyncio.get_running_loop())
    link.start()
    link.status()          # ZenohStatus(ready=False, state="connecting", reason="...")
    ...
    await link.close(drain_s=10)   # no new queries; in-flight ones get their replies; session closed

With ``on_stop`` it also listens on ``vilta/control`` and calls it (on the loop) when a ``stop``
comes: the learner's word that the run has finished. With ``on_run`` it watches the learner's
liveliness token (``proto.runs``, with history) and calls ``on_run(run_id)`` (on the loop) for
each learner that appears: the run the edit log belongs to.

``handler(key, payload) -> bytes`` raises ``ValueError`` for a bad payload, which becomes an error
reply with its message (``proto.bus.AsyncQueryable``).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import zenoh

from proto.bus import AsyncQueryable, QueryHandler
from proto.chunks import ControlMessage
from proto.keys import CONTROL, EDIT_ALL, alive_key
from proto.runs import LEARNER_ALIVE, run_id_of
from proto.zenoh_session import ZenohSettings, open_session

log = logging.getLogger(__name__)

LinkState = Literal["disabled", "connecting", "up", "down", "closed"]


@dataclass(frozen=True)
class ZenohStatus:
    """What ``/readyz`` shows: ``ready`` and, when not, the reason in words."""

    ready: bool
    state: LinkState
    reason: str | None = None


class ZenohLink:
    """Opens the session in the background and serves ``handler`` on ``vilta/edit/**`` once it is open.

    ``retry_s`` is the wait after an open that *failed* (a bad endpoint, a port in use); an open that
    waits for a router is Zenoh's own retry and needs none.
    """

    def __init__(
        self,
        settings: ZenohSettings,
        handler: QueryHandler,
        *,
        editor_id: str,
        loop: asyncio.AbstractEventLoop,
        retry_s: float = 2.0,
        on_stop: Callable[[], None] | None = None,
        on_run: Callable[[str], None] | None = None,
    ) -> None:
        self.settings, self.handler, self.editor_id, self.retry_s = settings, handler, editor_id, retry_s
        self.on_stop, self.on_run = on_stop, on_run
        self._control: zenoh.Subscriber | None = None
        self._learners: zenoh.Subscriber | None = None
        self._loop = loop
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._queryable: AsyncQueryable | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._error: str | None = None
        self._thread = threading.Thread(target=self._open, name="zenoh-open", daemon=True)

    @property
    def endpoints(self) -> str:
        return ", ".join(self.settings.connect + self.settings.listen) or "(none)"

    def start(self) -> None:
        self._thread.start()

    def _open(self) -> None:
        """On the thread: open (retrying failures) and hand the session to the loop."""
        while not self._stop.is_set():
            try:
                session = open_session(self.settings)
            except Exception as err:  # an invalid config or a port in use: say so, retry later
                with self._lock:
                    self._error = f"the Zenoh session did not open: {type(err).__name__}: {err}"
                log.warning("%s; retrying in %.1f s", self._error, self.retry_s)
                if self._stop.wait(self.retry_s):
                    return
                continue
            try:
                self._loop.call_soon_threadsafe(self._attach, session)
            except RuntimeError:  # the loop is gone: the service stopped while we waited
                session.close()
            return

    def _attach(self, session: zenoh.Session) -> None:
        """On the loop: declare the queryable and the token (or close a session that came too late)."""
        if self._stop.is_set():
            threading.Thread(target=session.close, daemon=True).start()
            return
        try:
            queryable = AsyncQueryable(session, EDIT_ALL, self.handler, loop=self._loop, complete=True)
            token = session.liveliness().declare_token(alive_key("editor", self.editor_id))
            if self.on_stop is not None:
                self._control = session.declare_subscriber(CONTROL, self._on_control)
            if self.on_run is not None:
                self._learners = session.liveliness().declare_subscriber(
                    LEARNER_ALIVE, self._on_learner, history=True
                )
        except Exception as err:
            with self._lock:
                self._error = f"declaring the queryable failed: {type(err).__name__}: {err}"
            log.error("%s", self._error)
            threading.Thread(target=session.close, daemon=True).start()
            return
        with self._lock:
            self._session, self._queryable, self._token, self._error = session, queryable, token, None
        log.info("serving %s over Zenoh (%s) as editor %s", EDIT_ALL, self.endpoints, self.editor_id)

    def _on_control(self, sample: zenoh.Sample) -> None:
        """On Zenoh's thread: a ``stop`` hands over to ``on_stop`` on the loop."""
        message = ControlMessage.parse(sample.payload.to_bytes())
        if message is None or message.command != "stop":
            return
        if self.on_stop is not None and not self._stop.is_set():
            log.info("stop on %s (%s): shutting down", CONTROL, message.reason or "no reason given")
            self._loop.call_soon_threadsafe(self.on_stop)

    def _on_learner(self, sample: zenoh.Sample) -> None:
        """On Zenoh's thread: a learner's token that appears hands its run id to ``on_run``."""
        if sample.kind != zenoh.SampleKind.PUT or self.on_run is None or self._stop.is_set():
            return
        run_id = run_id_of(str(sample.key_expr))
        if run_id is None:
            log.warning("a learner's token %s names no usable run id: the edit log stays", sample.key_expr)
            return
        self._loop.call_soon_threadsafe(self.on_run, run_id)

    def status(self) -> ZenohStatus:
        """Ready when the queryable is declared and, in client mode, a router is connected."""
        with self._lock:
            session, error = self._session, self._error
        if self._stop.is_set():
            return ZenohStatus(False, "closed", "the service is shutting down")
        if session is None:
            if error is not None:
                return ZenohStatus(False, "down", error)
            return ZenohStatus(
                False, "connecting", f"waiting for a Zenoh router at {self.endpoints} (ZENOH_CONNECT)"
            )
        if self.settings.mode == "client" and not list(session.info.routers_zid()):
            return ZenohStatus(False, "down", f"the Zenoh session has lost its router at {self.endpoints}")
        return ZenohStatus(True, "up")

    @property
    def in_flight(self) -> int:
        """Queries being edited now."""
        queryable = self._queryable
        return queryable.in_flight if queryable is not None else 0

    async def close(self, drain_s: float = 10.0) -> None:
        """Take no new queries, give the in-flight ones ``drain_s`` to be answered, then close all."""
        self._stop.set()
        with self._lock:
            session, queryable, token = self._session, self._queryable, self._token
        if queryable is not None:
            queryable.close()
            deadline = time.monotonic() + drain_s
            while queryable.in_flight and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            if queryable.in_flight:
                log.warning("%d Zenoh queries still being edited at shutdown", queryable.in_flight)
        if token is not None:
            token.undeclare()
        for subscriber in (self._control, self._learners):
            if subscriber is not None:
                subscriber.undeclare()
        if session is not None:
            await asyncio.to_thread(session.close)
