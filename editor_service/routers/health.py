"""Probes and metrics."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Response, status
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel

from editor_service.deps import State

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: Literal["ok"]


class ReadinessChecks(BaseModel):
    backend: bool
    zenoh: str
    """The Zenoh link's state, or ``disabled`` with ``VILTA_ZENOH=0``."""


class Readiness(BaseModel):
    """``GET /readyz``: 200 when ready, 503 with the same body and the reasons otherwise."""

    ready: bool
    checks: ReadinessChecks
    reasons: list[str]
    backend: str | None


@router.get("/healthz")
async def healthz() -> Health:
    """The process is up."""
    return Health(status="ok")


@router.get(
    "/readyz",
    responses={503: {"model": Readiness, "description": "Not ready (e.g. Zenoh still connecting)"}},
)
async def readyz(state: State, response: Response) -> Readiness:
    """Ready to edit: a backend is configured and, unless ``VILTA_ZENOH=0``, the Zenoh queryable is
    declared on a session with its router. 503 with the reasons otherwise (REST still edits then)."""
    reasons: list[str] = []
    if state.backend is None:
        reasons.append("no editor backend is configured")
    if state.zenoh is None:
        zenoh = "disabled"
    else:
        link = state.zenoh.status()
        zenoh = link.state
        if not link.ready:
            reasons.append(f"zenoh {link.state}: {link.reason}")
    ready = not reasons
    if not ready:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return Readiness(
        ready=ready,
        checks=ReadinessChecks(backend=state.backend is not None, zenoh=zenoh),
        reasons=reasons,
        backend=state.backend.name if state.backend else None,
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text"}
    },
)
async def metrics(state: State) -> Response:
    """The Prometheus metrics (text exposition format)."""
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
