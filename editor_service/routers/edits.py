"""``POST /edit`` and the stored edits."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from editor_service.deps import AUTH_RESPONSES, Authorized, ErrorMessage, State
from editor_service.overlay import overlay_png
from editor_service.service import BadRequest, serve_edit
from proto.edit import EditRequest, EditResponse


class Utf8JsonRoute(APIRoute):
    """Reads the body before FastAPI parses it, for two reasons: a body that is not UTF-8 is a 422
    that says so (FastAPI's own answer is a bare 400), and a streamed body over the size limit
    reaches the ``BodyLimit`` middleware as such (FastAPI would turn it into a 400 too)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def checked(request: Request) -> Response:
            body = await request.body()  # cached: FastAPI's handler reads the same bytes
            try:
                body.decode("utf-8")
            except UnicodeDecodeError as err:
                raise RequestValidationError(
                    [
                        {
                            "type": "json_invalid",
                            "loc": ("body", err.start),
                            "msg": f"the body must be UTF-8 JSON: byte {body[err.start]:#04x} at offset "
                            f"{err.start} is not UTF-8",
                            "input": None,
                        }
                    ]
                ) from None
            return await handler(request)

        return checked


router = APIRouter(tags=["edits"], route_class=Utf8JsonRoute, responses=AUTH_RESPONSES)
_NOT_FOUND: dict[int | str, dict] = {
    404: {"model": ErrorMessage, "description": "No recent edit with that request id (VILTA_KEEP_EDITS)"}
}


class EditRecord(BaseModel):
    """A stored edit, as ``GET /edits/{request_id}`` shows it."""

    request: dict[str, Any] = Field(description="The EditRequest, without bev.png_base64")
    response: EditResponse


@router.post("/edit", response_model=EditResponse)
async def edit(request: EditRequest, state: State, _: Authorized) -> Response:
    """Edit (or generate) the risky agent's trajectory; a VLM's failure is a ``fallback``, not an error.

    422 names the field: an invalid body, bad base64 or an image that is not a PNG, a body that is
    not UTF-8, a ``schema_version`` this editor does not serve, a ``T_base`` that cannot be executed.
    """
    try:
        response = await serve_edit(state, request, transport="rest")
    except BadRequest as err:
        state.metrics.rejected.labels(err.reason).inc()
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[{"loc": ["body", *err.loc], "msg": str(err), "type": "value_error"}],
        ) from None
    # Already a validated model: serialise it once (FastAPI would validate it again on the way out).
    return Response(response.model_dump_json(), media_type="application/json")


def _stored(state: State, request_id: str):
    stored = state.store.get(request_id)
    if stored is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail=f"no recent edit with request_id {request_id!r}"
        )
    return stored


@router.get(
    "/edits/{request_id:path}.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}},
        **_NOT_FOUND,
    },
)
async def edit_picture(request_id: str, state: State, _: Authorized) -> Response:
    """The overlay picture: T_base cyan, T_edit red, T_B green, T_curve yellow, T_final pink; for a
    joint encounter, each agent's T_base and T_final in its own colour, with a legend."""
    stored = _stored(state, request_id)
    return Response(overlay_png(stored.request, stored.outcome), media_type="image/png")


@router.get("/edits/{request_id:path}", response_model=EditRecord, responses=_NOT_FOUND)
async def edit_record(request_id: str, state: State, _: Authorized) -> EditRecord:
    """A recent edit: the request (without its image) and the response."""
    stored = _stored(state, request_id)
    request = stored.request.model_dump(mode="json", exclude={"bev": {"png_base64"}})
    return EditRecord(request=request, response=stored.outcome.response)
