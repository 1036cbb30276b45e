"""The editor service: ``uvicorn editor_service.app:app`` (or ``python -m editor_service``).

A thin app: settings from the environment, a lifespan that builds the backend (and its shared
``httpx.AsyncClient``) and the Zenoh side (session, ``vilta/edit/**`` queryable, liveliness token)
and closes them, routers by resource, a body-size limit. REST and Zenoh serve the same edit
(``editor_service.service.serve_edit``).
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

import httpx
from fastapi import FastAPI, Request
from fastapi.exception_handlers import request_validation_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from editor_service.backends import build_backend
from editor_service.deps import EditorState, ErrorMessage
from editor_service.metrics import EditorMetrics
from editor_service.routers import edits, health, ui
from editor_service.service import BadRequest, parse_edit_payload, serve_edit, served_versions_note
from editor_service.settings import EditorSettings
from editor_service.store import EditStore
from editor_service.zenoh_link import ZenohLink
from proto.bus import QueryHandler
from proto.edit import SCHEMA_VERSION
from proto.runs import run_edit_log
from proto.zenoh_session import ZenohSettings

log = logging.getLogger(__name__)


class BodyLimit:
    """ASGI middleware: 413 for a body over ``limit`` bytes (declared or streamed), before parsing."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._refuse(send)
            return
        seen = 0

        async def counted() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge
            return message

        try:
            await self.app(scope, counted, send)
        except _TooLarge:
            await self._refuse(send)

    async def _refuse(self, send) -> None:
        body = json.dumps(
            {"detail": f"request body over the limit of {self.limit} bytes (VILTA_MAX_BODY_BYTES)"}
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def query_handler(state: EditorState) -> QueryHandler:
    """The Zenoh queryable's handler: payload -> ``EditRequest`` -> the REST pipeline -> response JSON.

    A bad payload raises :class:`BadRequest` (a ``ValueError``), which the queryable answers with an
    error reply carrying the message; it is counted like a refused REST request.
    """

    async def handle(key: str, payload: bytes) -> bytes:
        try:
            request = parse_edit_payload(payload, limit=state.settings.max_body_bytes)
            response = await serve_edit(state, request, transport="zenoh")
        except BadRequest as err:
            state.metrics.rejected.labels(err.reason).inc()
            raise
        return response.model_dump_json().encode()

    return handle


def follow_run(state: EditorState) -> Callable[[str], None]:
    """``on_run`` for the Zenoh link: the edit log moves to the announced run's folder."""

    def on_run(run_id: str) -> None:
        path = run_edit_log(state.settings.runs_dir, run_id)
        if path != state.store.log_path:
            log.info("learner of run %s is alive: the edit log is %s", run_id, path)
            state.store.log_to(path)

    return on_run


async def _validation_error(request: Request, error: Exception) -> JSONResponse:
    """FastAPI's 422, counted, and with the served versions named on a ``schema_version`` error."""
    assert isinstance(error, RequestValidationError)
    errors = []
    for item in error.errors():
        note = served_versions_note(item.get("loc", ()))
        errors.append(item | {"msg": f"{item.get('msg', '')}{note}"} if note else item)
    editor = getattr(request.app.state, "editor", None)
    if editor is not None:
        editor.metrics.rejected.labels("invalid").inc()
    return await request_validation_exception_handler(request, RequestValidationError(errors))


def create_app(
    settings: EditorSettings | None = None,
    zenoh: ZenohSettings | None = None,
    shutdown: Callable[[], None] | None = None,
) -> FastAPI:
    """The app; ``zenoh`` overrides the ``ZENOH_*`` environment (read at start-up) for tests.

    ``shutdown`` ends the server it runs in (``python -m editor_service`` passes uvicorn's): with
    ``VILTA_EXIT_ON_STOP`` the app calls it on the learner's ``stop`` after a finished run."""
    settings = settings or EditorSettings.load()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async with httpx.AsyncClient(timeout=settings.vlm_timeout_s) as client:
            app.state.http = client
            state = EditorState(
                settings=settings,
                backend=build_backend(settings, client),
                store=EditStore(settings.keep_edits, settings.fixed_edit_log, hold=settings.follows_run),
                metrics=EditorMetrics(),
            )
            app.state.editor = state
            if settings.zenoh:
                state.zenoh = ZenohLink(
                    zenoh or ZenohSettings(),
                    query_handler(state),
                    editor_id=settings.editor_id,
                    loop=asyncio.get_running_loop(),
                    on_stop=shutdown if settings.exit_on_stop else None,
                    on_run=follow_run(state) if settings.follows_run else None,
                )
                state.zenoh.start()
            try:
                yield
            finally:
                if state.zenoh is not None:
                    await state.zenoh.close(drain_s=settings.zenoh_drain_s)

    app = FastAPI(
        title="VILTA editor service",
        version=SCHEMA_VERSION,
        summary="Edits a risky car's future trajectory with a VLM (or a rule-based stand-in).",
        lifespan=lifespan,
        # BodyLimit answers 413 on any route (a body is refused before routing).
        responses={413: {"model": ErrorMessage, "description": "Body over VILTA_MAX_BODY_BYTES"}},
    )
    app.include_router(edits.router)
    app.include_router(health.router)
    app.include_router(ui.router)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    return app


app = create_app()
