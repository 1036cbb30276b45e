"""The editor over Zenoh: a Python router on loopback, the service (uvicorn) as a client, a client
session querying ``vilta/edit/...``. Generous timeouts; no timing is asserted beyond "well before the
query timeout"."""

from __future__ import annotations

import base64
import json
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import zenoh

from editor_service.app import create_app
from editor_service.backends import make_backend
from editor_service.settings import EditorSettings
from proto.bus import MemoryBus
from proto.edit import EditResponse
from proto.keys import alive_key, edit_key
from proto.zenoh_session import ZenohSettings, open_session, query_options
from services.serial import LocalEditSource, serve_edits
from tests.editor_service.server import serve
from tests.editor_service.test_backends import make_request

QUERY_TIMEOUT_S = 10.0
"""Generous: an answered query takes milliseconds, so this only bounds a broken test."""
PNG = base64.b64encode(cv2.imencode(".png", np.full((64, 64, 3), 128, np.uint8))[1].tobytes()).decode()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _payload(**changes: object) -> dict:
    data = make_request("same_ahead", "sudden_brake").model_dump(mode="json")
    data["bev"] |= {"png_base64": PNG, "width_px": 64, "height_px": 64}
    return data | changes


@dataclass
class Replies:
    ok: list[bytes]
    errors: list[str]
    elapsed_s: float

    @property
    def count(self) -> int:
        return len(self.ok) + len(self.errors)


def query(session: zenoh.Session, key: str, payload: bytes, timeout_s: float = QUERY_TIMEOUT_S) -> Replies:
    """One query as an actor sends it (best-matching target, no consolidation); every reply."""
    start = time.monotonic()
    ok: list[bytes] = []
    errors: list[str] = []
    for reply in session.get(key, payload=payload, **query_options(timeout_s)):
        if reply.ok is not None:
            ok.append(reply.ok.payload.to_bytes())
        else:
            errors.append(reply.err.payload.to_string())
    return Replies(ok, errors, time.monotonic() - start)


def _wait(condition, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _editor_alive(session: zenoh.Session, editor_id: str) -> bool:
    replies = list(session.liveliness().get(alive_key("editor", editor_id), timeout=5.0))
    return any(reply.ok is not None for reply in replies)


@pytest.fixture
def router() -> Iterator[int]:
    """A router session on a free loopback port (no zenohd needed)."""
    port = _free_port()
    session = open_session(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    try:
        yield port
    finally:
        session.close()


def _client(port: int) -> zenoh.Session:
    return open_session(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[])


def _editor(port: int, editor_id: str, **settings: object):
    """The service as a Zenoh client of the router at ``port`` (settings passed explicitly)."""
    return create_app(
        EditorSettings(VILTA_EDITOR_ID=editor_id, **settings),
        zenoh=ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[]),
    )


@pytest.fixture
def editor(router: int, tmp_path: Path) -> Iterator[tuple[zenoh.Session, httpx.Client, Path]]:
    """Router, service and a client session, the service's token visible (so its queryable is known)."""
    log = tmp_path / "edits.jsonl"
    with (
        serve(_editor(router, "test-editor", VILTA_EDIT_LOG=log)) as url,
        httpx.Client(base_url=url, timeout=30) as http,
    ):
        session = _client(router)
        try:
            _wait(lambda: http.get("/readyz").status_code == 200, "the editor to be ready")
            _wait(lambda: _editor_alive(session, "test-editor"), "the editor's liveliness token")
            yield session, http, log
        finally:
            session.close()


def test_an_edit_over_zenoh_is_the_rest_edit(editor) -> None:
    session, http, log = editor
    replies = query(session, edit_key("test-actor"), json.dumps(_payload(request_id="z-1")).encode())
    assert replies.errors == [] and len(replies.ok) == 1
    response = EditResponse.model_validate_json(replies.ok[0])
    assert response.status == "edited" and response.backend == "scripted" and response.request_id == "z-1"
    assert len(response.t_final) == _payload()["horizon"]
    assert http.get("/edits/z-1").json()["response"]["request_id"] == "z-1"  # the shared store
    # The same pipeline, log and metrics as REST: the same request (the seed stream follows the
    # request id) gives the same T_final.
    rest = http.post("/edit", json=_payload(request_id="z-1"))
    assert rest.status_code == 200
    assert rest.json()["t_final"] == response.model_dump(mode="json")["t_final"]
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [(r["request"]["request_id"], r["transport"]) for r in records] == [
        ("z-1", "zenoh"),
        ("z-1", "rest"),
    ]
    metrics = http.get("/metrics").text
    assert 'vilta_edit_requests_total{transport="zenoh"} 1.0' in metrics
    ready = http.get("/readyz").json()
    assert ready["checks"]["zenoh"] == "up" and ready["ready"] is True


def _bad(mutate) -> bytes:
    data = _payload()
    mutate(data)
    return json.dumps(data).encode()


def _not_png(data: dict) -> None:
    data["bev"]["png_base64"] = base64.b64encode(b"GIF89a" + b"\0" * 20).decode()


def _bad_base64(data: dict) -> None:
    data["bev"]["png_base64"] = "not base64!!"


@pytest.mark.parametrize(
    ("payload", "words"),
    [
        (b"", ["empty payload"]),
        (b"\xff\xfe{}", ["must be UTF-8 JSON", "0xff at offset 0"]),
        (b"{nope", ["is not JSON"]),
        (b"[1, 2]", ["invalid EditRequest"]),
        (_bad(lambda d: d.update(horizon="many")), ["invalid EditRequest", "horizon"]),
        (_bad(lambda d: d.update(maneuver="barrel_roll")), ["maneuver", "'sudden_brake'", "'u_turn'"]),
        (_bad(lambda d: d.pop("risky")), ["risky: Field required"]),
        (_bad(lambda d: d.update(schema_version="2.0")), ["schema_version", "serves schema_version 1.x"]),
        (_bad(_bad_base64), ["bev.png_base64 is not valid base64"]),
        (_bad(_not_png), ["bev.png_base64 does not hold a PNG"]),
    ],
    ids=[
        "empty",
        "not-utf8",
        "not-json",
        "not-an-object",
        "bad-type",
        "bad-enum",
        "missing",
        "version",
        "base64",
        "not-png",
    ],
)
def test_bad_payloads_get_an_error_reply_that_names_the_problem(
    editor, payload: bytes, words: list[str]
) -> None:
    session, http, _ = editor
    replies = query(session, edit_key("test-actor"), payload)
    assert replies.ok == [] and len(replies.errors) == 1, replies
    detail = json.loads(replies.errors[0])["detail"]
    for word in words:
        assert word in detail, detail
    assert "vilta_requests_rejected_total" in http.get("/metrics").text
    # serial mode (the pipeline on the in-memory bus) refuses the same payload with the same reply
    bus = MemoryBus()
    with LocalEditSource(make_backend("scripted")) as source:
        serve_edits(bus, source)
        [serial] = bus.query(edit_key("test-actor"), payload, timeout_s=QUERY_TIMEOUT_S)
    assert not serial.ok and serial.payload.decode() == replies.errors[0]


def test_a_payload_over_the_limit_gets_an_error_reply(router: int) -> None:
    with serve(_editor(router, "small-editor", VILTA_MAX_BODY_BYTES=64 * 1024)) as url:
        session = _client(router)
        try:
            _wait(lambda: httpx.get(f"{url}/readyz").status_code == 200, "the editor to be ready")
            _wait(lambda: _editor_alive(session, "small-editor"), "the editor's liveliness token")
            replies = query(session, edit_key("a"), json.dumps(_payload(analysis="x" * 70_000)).encode())
        finally:
            session.close()
    assert replies.ok == [] and len(replies.errors) == 1
    assert "over the limit of 65536 bytes (VILTA_MAX_BODY_BYTES)" in replies.errors[0]


def test_with_no_editor_a_query_gets_zero_replies_at_once(router: int) -> None:
    session = _client(router)
    try:
        replies = query(session, edit_key("test-actor"), json.dumps(_payload()).encode())
    finally:
        session.close()
    assert replies.count == 0
    assert replies.elapsed_s < QUERY_TIMEOUT_S / 2  # known at once, not after the timeout


def test_a_stopped_editor_withdraws_its_token_and_queryable(router: int) -> None:
    session = _client(router)
    try:
        with serve(_editor(router, "leaving-editor")) as url:
            _wait(lambda: httpx.get(f"{url}/readyz").status_code == 200, "the editor to be ready")
            _wait(lambda: _editor_alive(session, "leaving-editor"), "the editor's liveliness token")
            assert len(query(session, edit_key("a"), json.dumps(_payload()).encode()).ok) == 1
        _wait(lambda: not _editor_alive(session, "leaving-editor"), "the token to go", timeout_s=15)
        replies = query(session, edit_key("a"), json.dumps(_payload()).encode())
    finally:
        session.close()
    assert replies.count == 0 and replies.elapsed_s < QUERY_TIMEOUT_S / 2


def test_without_a_router_rest_still_edits_and_readyz_says_why_until_the_router_comes() -> None:
    port = _free_port()  # nothing listens here yet
    with serve(_editor(port, "early-editor")) as url, httpx.Client(base_url=url, timeout=30) as http:
        ready = http.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["checks"] == {"backend": True, "zenoh": "connecting"}
        (reason,) = ready.json()["reasons"]
        assert f"waiting for a Zenoh router at tcp/127.0.0.1:{port}" in reason
        assert http.post("/edit", json=_payload()).json()["status"] == "edited"  # REST serves meanwhile
        router = open_session(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
        session = _client(port)
        try:
            _wait(lambda: http.get("/readyz").status_code == 200, "the editor to find the router")
            _wait(lambda: _editor_alive(session, "early-editor"), "the editor's liveliness token")
            replies = query(session, edit_key("late"), json.dumps(_payload()).encode())
            assert len(replies.ok) == 1
            assert EditResponse.model_validate_json(replies.ok[0]).status == "edited"
        finally:
            session.close()
            router.close()
        # The router is gone: the client session has lost it, and readiness says so.
        _wait(lambda: http.get("/readyz").status_code == 503, "readiness to notice the lost router")
        assert "lost its router" in http.get("/readyz").json()["reasons"][0]


def test_zenoh_can_be_turned_off() -> None:
    with serve(create_app(EditorSettings(VILTA_ZENOH="0"))) as url:
        ready = httpx.get(f"{url}/readyz").json()
    assert ready["ready"] is True and ready["checks"]["zenoh"] == "disabled"
