"""Typed dependencies of the routes."""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Cookie, Depends, Header, HTTPException, Request, status
from pydantic import BaseModel

from editor_service.backends import EditorBackend
from editor_service.metrics import EditorMetrics
from editor_service.settings import EditorSettings
from editor_service.store import EditStore
from editor_service.zenoh_link import ZenohLink


@dataclass
class EditorState:
    """Everything the routes share, built by the app's lifespan."""

    settings: EditorSettings
    backend: EditorBackend
    store: EditStore
    metrics: EditorMetrics
    zenoh: ZenohLink | None = None
    """The Zenoh side, or ``None`` with ``VILTA_ZENOH=0`` (REST only)."""


def get_state(request: Request) -> EditorState:
    return request.app.state.editor


State = Annotated[EditorState, Depends(get_state)]


class ErrorMessage(BaseModel):
    """The body of a refusal (401, 404, 413): what is wrong, in words."""

    detail: str


AUTH_RESPONSES: dict[int | str, dict] = {
    401: {"model": ErrorMessage, "description": "Missing or wrong token (only when VILTA_API_TOKEN is set)"}
}
"""The OpenAPI responses of a route that depends on :data:`Authorized`."""


TOKEN_COOKIE = "vilta_token"
"""The cookie a browser carries the token in (set by ``POST /ui/login``): an ``<img>`` of
``/edits/{id}.png`` on the ``/ui`` page cannot send an ``Authorization`` header."""


def token_ok(state: EditorState, authorization: str | None, cookie: str | None) -> bool:
    """Whether a request may pass: no ``VILTA_API_TOKEN`` set, or ``Authorization: Bearer <token>``,
    or the :data:`TOKEN_COOKIE` holding the token; compared in constant time."""
    token = state.settings.api_token
    if token is None:
        return True
    secret = token.get_secret_value().encode()
    header_ok = authorization is not None and hmac.compare_digest(authorization.encode(), b"Bearer " + secret)
    cookie_ok = cookie is not None and hmac.compare_digest(cookie.encode(), secret)
    return header_ok or cookie_ok


def require_token(
    state: State,
    authorization: Annotated[str | None, Header()] = None,
    vilta_token: Annotated[str | None, Cookie(include_in_schema=False)] = None,
) -> None:
    """With ``VILTA_API_TOKEN`` set: ``Authorization: Bearer <token>`` (or the browser's cookie)."""
    if not token_ok(state, authorization, vilta_token):
        state.metrics.rejected.labels("unauthorized").inc()
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong token: send 'Authorization: Bearer <VILTA_API_TOKEN>'",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Annotated[None, Depends(require_token)]
