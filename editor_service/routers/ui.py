"""``GET /ui``: a page to watch the adversary, the most recent edits with their overlay pictures.

Server-rendered HTML (jinja2 templates in ``editor_service/templates/``, autoescaped), no build
step and no script: the page refreshes itself with a ``<meta http-equiv="refresh">``::

    GET /ui                                  the newest 24 edits, counts by status, every 5 s
    GET /ui?status=fallback&limit=100&refresh=0

Each edit shows its overlay (``GET /edits/{id}.png``), maneuver (a joint encounter's joint maneuver,
e.g. ``sudden_brake+cut_in_left``, labelled so), status and reason, backend,
latency, tokens and cost, and links to its record (``GET /edits/{id}``). With ``VILTA_API_TOKEN``
set, the page asks for the token once (``POST /ui/login``) and keeps it in an HttpOnly cookie, which
the API's token rule accepts as it accepts the ``Authorization`` header (``editor_service.deps``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, get_args
from urllib.parse import parse_qs, quote, urlencode

from fastapi import APIRouter, Cookie, Header, Query, Request, status
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from jinja2 import Environment, FileSystemLoader, select_autoescape

from editor_service.deps import TOKEN_COOKIE, State, token_ok
from editor_service.store import EditSummary
from proto.edit import EditStatus
from proto.palette import AGENT_COLOURS

router = APIRouter(tags=["ui"], include_in_schema=False)

TEMPLATES = Environment(
    loader=FileSystemLoader(Path(__file__).resolve().parent.parent / "templates"),
    autoescape=select_autoescape(["html"]),
)
STATUSES: tuple[str, ...] = get_args(EditStatus)
DEFAULT_LIMIT = 24
DEFAULT_REFRESH_S = 5
AGENT_LEGEND: list[tuple[str, str, str]] = [
    (agent_id, colour.name.lower(), "#{:02x}{:02x}{:02x}".format(*colour.rgb))
    for agent_id, colour in AGENT_COLOURS.items()
]
"""The legend's agents: id, colour name and CSS colour, as the overlay draws them (:mod:`proto.palette`)."""


def _page(name: str, code: int = 200, **context: object) -> HTMLResponse:
    return HTMLResponse(TEMPLATES.get_template(name).render(**context), status_code=code)


def _href(status_filter: str | None, limit: int, refresh_s: int) -> str:
    query = {"limit": limit, "refresh": refresh_s} | ({"status": status_filter} if status_filter else {})
    return "/ui?" + urlencode(query)


def _card(summary: EditSummary) -> dict[str, object]:
    """What the template shows of one edit, as text (``-`` where the backend reports nothing)."""
    quoted = quote(summary.request_id, safe="")
    return {
        "request_id": summary.request_id,
        "status": summary.status,
        "reason": summary.reason,
        "maneuver": summary.maneuver,
        "joint": "+" in summary.maneuver,  # a joint encounter's maneuvers are joined by "+"
        "backend": summary.backend,
        "transport": summary.transport,
        "when": time.strftime("%H:%M:%S", time.localtime(summary.time)),
        "latency": f"{summary.latency_ms:.1f} ms" if summary.latency_ms is not None else "-",
        "tokens": str(summary.tokens) if summary.tokens is not None else "-",
        "cost": f"${summary.cost_usd:.5f}" if summary.cost_usd is not None else "-",
        "picture_href": f"/edits/{quoted}.png",
        "record_href": f"/edits/{quoted}",
    }


@router.get("/ui", response_class=HTMLResponse)
async def ui(
    request: Request,
    state: State,
    status_filter: Annotated[EditStatus | None, Query(alias="status")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = DEFAULT_LIMIT,
    refresh: Annotated[int, Query(ge=0, le=3600, description="[s], 0 = no refresh")] = DEFAULT_REFRESH_S,
    authorization: Annotated[str | None, Header()] = None,
    vilta_token: Annotated[str | None, Cookie()] = None,
) -> HTMLResponse:
    """The recent edits (newest first), optionally of one ``status``, and the counts by status."""
    if not token_ok(state, authorization, vilta_token):
        state.metrics.rejected.labels("unauthorized").inc()
        next_page = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        return _page("login.html", status.HTTP_401_UNAUTHORIZED, error=None, next=next_page)
    counts = state.store.counts()
    return _page(
        "ui.html",
        backend=state.backend.name,
        status=status_filter,
        counts=sorted(counts.items()),
        filters=[("all", _href(None, limit, refresh))]
        + [(name, _href(name, limit, refresh)) for name in STATUSES],
        refresh_s=refresh,
        refresh_href=_href(status_filter, limit, DEFAULT_REFRESH_S),
        no_refresh_href=_href(status_filter, limit, 0),
        shown=[_card(s) for s in state.store.recent(limit, status_filter)],
        agent_legend=AGENT_LEGEND,
    )


@router.post("/ui/login", response_class=HTMLResponse)
async def login(request: Request, state: State) -> Response:
    """The login form's post (``token``, ``next``): the cookie and back to the page, or 401 again."""
    form = parse_qs((await request.body()).decode("utf-8", "replace"))
    token = form.get("token", [""])[0]
    next_page = form.get("next", ["/ui"])[0]
    if not next_page.startswith("/ui"):  # only back to this page, never to another site
        next_page = "/ui"
    if not token_ok(state, None, token):
        state.metrics.rejected.labels("unauthorized").inc()
        return _page(
            "login.html", status.HTTP_401_UNAUTHORIZED, error="wrong token (VILTA_API_TOKEN)", next=next_page
        )
    response = RedirectResponse(next_page, status_code=status.HTTP_303_SEE_OTHER)
    response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict", path="/")
    return response
