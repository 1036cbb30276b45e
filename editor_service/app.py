"""The editor service: ``uvicorn editor_service.app:app`` (or ``python -m editor_service``).

A thin app: settings from the environment, a lifespan that builds the backend (and its shared
``httpx.AsyncClient``) and closes it, routers by resource, a body-size limit.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import httpx
from fastapi import FastAPI

from editor_service.backends import make_backend
from editor_service.deps import EditorState
from editor_service.metrics import EditorMetrics
from editor_service.routers import edits, health
from editor_service.settings import EditorSettings
from editor_service.store import EditStore
from proto.edit import SCHEMA_VERSION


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


def build_backend(settings: EditorSettings, client: httpx.AsyncClient):
    """The configured backend; a missing key or an unavailable backend is a clear start-up error."""
    common = {
        "timeout_s": settings.vlm_timeout_s,
        "retries": settings.vlm_retries,
        "concurrency": settings.vlm_concurrency,
    }
    if settings.backend == "gemini":
        if settings.gemini_api_key is None:
            raise ValueError("VILTA_EDITOR_BACKEND=gemini needs GEMINI_API_KEY")
        return make_backend(
            "gemini",
            client=client,
            api_key=settings.gemini_api_key.get_secret_value(),
            base_url=settings.gemini_url,
            model=settings.vlm_model,
            **common,
        )
    if settings.backend == "openai":
        key = settings.openai_api_key.get_secret_value() if settings.openai_api_key else None
        return make_backend(
            "openai",
            client=client,
            api_key=key,
            base_url=settings.openai_url,
            model=settings.vlm_model,
            **common,
        )
    if settings.backend == "replay":
        raise ValueError(
            "VILTA_EDITOR_BACKEND=replay is not built yet; use scripted, resample, gemini or openai"
        )
    return make_backend(settings.backend)


def create_app(settings: EditorSettings | None = None) -> FastAPI:
    settings = settings or EditorSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async with httpx.AsyncClient(timeout=settings.vlm_timeout_s) as client:
            app.state.http = client
            app.state.editor = EditorState(
                settings=settings,
                backend=build_backend(settings, client),
                store=EditStore(settings.keep_edits, settings.edit_log),
                metrics=EditorMetrics(),
            )
            yield

    app = FastAPI(
        title="VILTA editor service",
        version=SCHEMA_VERSION,
        summary="Edits a risky car's future trajectory with a VLM (or a rule-based stand-in).",
        lifespan=lifespan,
    )
    app.include_router(edits.router)
    app.include_router(health.router)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    return app


app = create_app()
