"""One edit as the service serves it, the same for ``POST /edit`` and the Zenoh queryable.

Both transports end in :func:`serve_edit` (image check, the pipeline, metrics, the edit store and
log), so an edit asked over Zenoh is counted, stored and logged exactly like one asked over REST. What
differs is only how a body becomes an ``EditRequest``: FastAPI validates REST bodies, and
:func:`parse_edit_payload` does the same for a Zenoh payload, with messages that name the field::

    request = parse_edit_payload(payload, limit=settings.max_body_bytes)   # or raises BadRequest
    response = await serve_edit(state, request, transport="zenoh")
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import ValidationError

from editor_service.deps import EditorState
from editor_service.overlay import check_png
from editor_service.pipeline import UnusableRequest, run_edit
from proto.edit import SCHEMA_VERSION, EditRequest, EditResponse

SERVED_VERSIONS = f"{SCHEMA_VERSION.split('.')[0]}.x"
"""The ``schema_version`` values this editor serves: the same major version as ours, any minor."""
_MAX_ERRORS = 5
"""A payload wrong in many places gets the first few problems, not a page of them."""


class BadRequest(ValueError):
    """A request refused before editing: ``str()`` is the message for the client (it names the field),
    ``loc`` the field's path and ``reason`` the label of ``vilta_requests_rejected``.

    A ``ValueError``, so that the Zenoh queryable answers it with an error reply carrying the message.
    """

    def __init__(self, message: str, *, loc: tuple[str | int, ...] = (), reason: str = "invalid") -> None:
        super().__init__(message)
        self.loc, self.reason = loc, reason


def _path(loc: Iterable[str | int]) -> str:
    return ".".join(str(part) for part in loc) or "(the whole payload)"


def served_versions_note(loc: Iterable[str | int]) -> str:
    """The note a ``schema_version`` error gets: which versions this editor serves ('' elsewhere)."""
    return f" (this editor serves schema_version {SERVED_VERSIONS})" if "schema_version" in loc else ""


def describe_errors(errors: Iterable[Mapping[str, Any]]) -> str:
    """Pydantic errors as one line per field: ``horizon: Input should be a valid integer``."""
    errors = list(errors)
    lines = []
    for error in errors[:_MAX_ERRORS]:
        loc = error.get("loc", ())
        lines.append(f"{_path(loc)}: {error.get('msg', 'invalid')}{served_versions_note(loc)}")
    if len(errors) > _MAX_ERRORS:
        lines.append(f"... and {len(errors) - _MAX_ERRORS} more")
    return "; ".join(lines)


def parse_edit_payload(payload: bytes, *, limit: int) -> EditRequest:
    """A Zenoh payload -> ``EditRequest``, or :class:`BadRequest` saying what is wrong and where.

    The same rules as the REST body: at most ``limit`` bytes, UTF-8 JSON, a valid ``EditRequest``.
    """
    if len(payload) > limit:
        raise BadRequest(
            f"payload of {len(payload)} bytes is over the limit of {limit} bytes (VILTA_MAX_BODY_BYTES)",
            reason="too_large",
        )
    if not payload:
        raise BadRequest("empty payload: send an EditRequest as UTF-8 JSON", reason="not_json")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as err:
        raise BadRequest(
            f"the payload must be UTF-8 JSON (an EditRequest): byte {payload[err.start]:#04x} at offset "
            f"{err.start} is not UTF-8",
            reason="not_json",
        ) from None
    try:
        return EditRequest.model_validate_json(text)
    except ValidationError as err:
        errors = err.errors(include_url=False)
        if errors and errors[0]["type"] == "json_invalid":
            raise BadRequest(
                f"the payload is not JSON (send an EditRequest as UTF-8 JSON): {errors[0]['msg']}",
                reason="not_json",
            ) from None
        first = tuple(errors[0]["loc"]) if errors else ()
        raise BadRequest(f"invalid EditRequest: {describe_errors(errors)}", loc=first) from None


def check_image(request: EditRequest) -> None:
    """:class:`BadRequest` for a request whose picture is not a PNG of the declared size."""
    try:
        check_png(request.bev)
    except ValueError as err:
        raise BadRequest(str(err), loc=("bev", "png_base64"), reason="bad_image") from None


async def serve_edit(state: EditorState, request: EditRequest, *, transport: str) -> EditResponse:
    """Check the image, run the pipeline, count, store and log; the response (never raises for a VLM
    fault: that is a ``fallback``). :class:`BadRequest` for an image that is not a PNG or a
    ``T_base`` that cannot be executed."""
    metrics = state.metrics
    metrics.requests.labels(transport).inc()
    check_image(request)
    metrics.in_flight.inc()
    start = time.perf_counter()
    try:
        outcome = await run_edit(request, state.backend)
    except UnusableRequest as err:
        raise BadRequest(str(err), loc=("t_base",), reason="unusable") from None
    finally:
        metrics.in_flight.dec()
    response = outcome.response
    backend = state.backend.name
    metrics.latency.labels(backend).observe(response.timings_ms.get("backend", 0.0) / 1e3)
    metrics.edits.labels(backend, response.status).inc()
    take_retries = getattr(state.backend, "take_retries", None)
    if take_retries is not None:
        metrics.retries.labels(backend).inc(take_retries())
    if response.usage is not None:
        metrics.tokens.labels(backend, "prompt").inc(response.usage.prompt_tokens)
        metrics.tokens.labels(backend, "completion").inc(response.usage.completion_tokens)
        metrics.cost.labels(backend).inc(response.usage.cost_usd)
    response.timings_ms["service"] = (time.perf_counter() - start) * 1e3
    state.store.add(request, outcome, transport=transport)
    return response
