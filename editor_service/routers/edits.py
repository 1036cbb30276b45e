"""``POST /edit`` and the stored edits."""

from __future__ import annotations

import time

from fastapi import APIRouter, HTTPException, Response, status

from editor_service.deps import Authorized, State
from editor_service.overlay import check_png, overlay_png
from editor_service.pipeline import run_edit
from proto.edit import EditRequest, EditResponse

router = APIRouter(tags=["edits"])


@router.post(
    "/edit",
    response_model=EditResponse,
    responses={
        401: {"description": "Missing or wrong token"},
        413: {"description": "Body too large"},
        422: {"description": "Invalid request (the field is named)"},
    },
)
async def edit(request: EditRequest, state: State, _: Authorized) -> Response:
    """Edit (or generate) the risky agent's trajectory; a VLM's failure is a ``fallback``, not an error."""
    try:
        check_png(request.bev)
    except ValueError as err:
        state.metrics.rejected.labels("bad_image").inc()
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[{"loc": ["body", "bev", "png_base64"], "msg": str(err), "type": "value_error"}],
        ) from None
    metrics = state.metrics
    metrics.in_flight.inc()
    start = time.perf_counter()
    try:
        outcome = await run_edit(request, state.backend)
    finally:
        metrics.in_flight.dec()
    backend = state.backend.name
    metrics.latency.labels(backend).observe(outcome.response.timings_ms.get("backend", 0.0) / 1e3)
    metrics.edits.labels(backend, outcome.response.status).inc()
    take_retries = getattr(state.backend, "take_retries", None)
    if take_retries is not None:
        metrics.retries.labels(backend).inc(take_retries())
    usage = outcome.response.usage
    if usage is not None:
        metrics.tokens.labels(backend, "prompt").inc(usage.prompt_tokens)
        metrics.tokens.labels(backend, "completion").inc(usage.completion_tokens)
    outcome.response.timings_ms["service"] = (time.perf_counter() - start) * 1e3
    state.store.add(request, outcome)
    # Already a validated model: serialise it once (FastAPI would validate it again on the way out).
    return Response(outcome.response.model_dump_json(), media_type="application/json")


def _stored(state: State, request_id: str):
    stored = state.store.get(request_id)
    if stored is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail=f"no recent edit with request_id {request_id!r}"
        )
    return stored


@router.get(
    "/edits/{request_id}.png", response_class=Response, responses={200: {"content": {"image/png": {}}}}
)
async def edit_picture(request_id: str, state: State, _: Authorized) -> Response:
    """The overlay picture: T_base cyan, T_edit red, T_B green, T_curve yellow, T_final pink."""
    stored = _stored(state, request_id)
    return Response(overlay_png(stored.request, stored.outcome), media_type="image/png")


@router.get("/edits/{request_id}")
async def edit_record(request_id: str, state: State, _: Authorized) -> dict:
    """A recent edit: the request (without its image) and the response."""
    stored = _stored(state, request_id)
    request = stored.request.model_dump(mode="json", exclude={"bev": {"png_base64"}})
    return {"request": request, "response": stored.outcome.response.model_dump(mode="json")}
