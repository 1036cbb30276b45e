"""``/ui`` on a real uvicorn server on loopback, its edits made by the real ``openai`` backend against a
stand-in VLM server, read back by a real headless Chromium (Debian's ``chromium``)."""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote

import cv2
import httpx
import numpy as np
import pytest

from editor_service.app import create_app
from editor_service.settings import EditorSettings
from services.vlm_check import SCENE, load_scene
from tests.editor_service.fake_vlm import FakeVlmServer, openai_error, openai_ok
from tests.editor_service.server import serve
from tests.editor_service.test_app import _body
from tests.editor_service.test_vlm_backends import answer_text

SCREENSHOT = Path("/tmp/vilta-ui.png")
"""Where the browser test leaves its screenshot of the page, for a person to look at."""
TOKEN = "ui-test-token-0123"
EDITED = ["actor-0/ep-000001/enc-0", "actor-1/ep-000002/enc-0"]
FALLBACK = ["actor-0/ep-000003/enc-1"]


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def browse(url: str, *flags: str) -> str:
    """Chromium headless on ``url`` with ``flags``; its stdout (the DOM with ``--dump-dom``)."""
    binary = chromium()
    if binary is None:
        pytest.skip("no chromium on PATH: apt-get install -y chromium (make test does where apt-get is)")
    command = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", *flags, url]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def _edit(client: httpx.Client, request_id: str, maneuver: str) -> dict:
    """The recorded town-a scene of ``make vlm-check`` (a real BEV), as ``request_id`` asking ``maneuver``."""
    body = load_scene(SCENE).model_dump(mode="json") | {"request_id": request_id, "maneuver": maneuver}
    response = client.post("/edit", json=body)
    assert response.status_code == 200, response.text
    return response.json()


@pytest.fixture(scope="module")
def editor(tmp_path_factory) -> Iterator[tuple[str, dict]]:
    """An editor on the ``openai`` backend whose VLM answers twice and then refuses (a 400)."""
    horizon = load_scene(SCENE).horizon
    replies = [openai_ok(answer_text(horizon), usage=(1500, 300))] * 2 + [openai_error(400, "bad image")]
    with FakeVlmServer(replies) as vlm:
        settings = EditorSettings(
            VILTA_EDITOR_BACKEND="openai",
            VILTA_OPENAI_URL=vlm.url + "/v1",
            VILTA_VLM_MODEL="qwen2.5-vl",
            VILTA_PRICE_INPUT_PER_MTOK=0.3,
            VILTA_PRICE_OUTPUT_PER_MTOK=2.5,
            VILTA_ZENOH=False,
            VILTA_EDIT_LOG=tmp_path_factory.mktemp("ui") / "edits.jsonl",
        )
        with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as client:
            answers = {rid: _edit(client, rid, "sudden_brake") for rid in EDITED}
            answers |= {rid: _edit(client, rid, "cut_in_left") for rid in FALLBACK}
            yield url, answers


def test_the_edits_are_what_the_page_is_made_of(editor) -> None:
    _, answers = editor
    assert [answers[rid]["status"] for rid in EDITED] == ["edited", "edited"]
    assert answers[FALLBACK[0]]["status"] == "fallback" and "400" in answers[FALLBACK[0]]["reason"]


def test_the_browser_shows_the_recent_edits(editor) -> None:
    url, answers = editor
    dom = browse(f"{url}/ui?refresh=0", "--dump-dom")
    cards = re.findall(r'<div class="edit" data-request-id="([^"]+)" data-status="(\w+)"', dom)
    # Newest first, every edit with its own status.
    assert cards == [(rid, answers[rid]["status"]) for rid in reversed(EDITED + FALLBACK)]
    assert 'data-status="edited">edited 2<' in dom and 'data-status="fallback">fallback 1<' in dom
    assert dom.count('class="maneuver">sudden_brake<') == 2 and 'class="maneuver">cut_in_left<' in dom
    usage = answers[EDITED[0]]["usage"]
    assert f"<dd>{usage['total_tokens']}</dd>" in dom and f"${usage['cost_usd']:.5f}" in dom
    assert "HTTP 400: invalid_request_error: bad image" in dom
    assert f'<b id="backend">{answers[EDITED[0]]["backend"]}</b>' in dom
    # Every overlay the page links is a PNG the editor serves, slashes in the request id and all.
    pictures = re.findall(r'<img src="([^"]+)"', dom)
    assert pictures == [f"/edits/{quote(rid, safe='')}.png" for rid in reversed(EDITED + FALLBACK)]
    for picture in pictures:
        png = httpx.get(url + picture)
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR) is not None


def test_the_browser_filters_by_status_and_refreshes(editor) -> None:
    url, _ = editor
    dom = browse(f"{url}/ui?status=fallback&refresh=7", "--dump-dom")
    assert re.findall(r'data-request-id="([^"]+)"', dom) == FALLBACK
    assert '<meta http-equiv="refresh" content="7">' in dom
    assert 'class="on">fallback<' in dom
    assert 'http-equiv="refresh"' not in browse(f"{url}/ui?refresh=0", "--dump-dom")


def test_a_screenshot_of_the_page(editor) -> None:
    url, _ = editor
    SCREENSHOT.unlink(missing_ok=True)
    browse(
        f"{url}/ui?refresh=0",
        f"--screenshot={SCREENSHOT}",
        "--window-size=1280,1000",
        "--virtual-time-budget=5000",
        "--hide-scrollbars",
    )
    image = cv2.imread(str(SCREENSHOT), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[:2] == (1000, 1280)
    assert image.std() > 10  # a page drawn, not a blank window


def test_bad_query_values_are_refused_with_what_is_allowed(editor) -> None:
    url, _ = editor
    response = httpx.get(f"{url}/ui", params={"status": "crashed"})
    assert response.status_code == 422 and "edited" in response.text and "fallback" in response.text
    assert httpx.get(f"{url}/ui", params={"limit": 0}).status_code == 422


def test_the_page_keeps_the_api_token_rule() -> None:
    settings = EditorSettings(VILTA_API_TOKEN=TOKEN, VILTA_ZENOH=False)
    with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as client:
        headers = {"Authorization": f"Bearer {TOKEN}"}
        assert client.post("/edit", json=_body(request_id="t/1"), headers=headers).status_code == 200
        refused = client.get("/ui")
        assert refused.status_code == 401 and 'action="/ui/login"' in refused.text
        assert "t/1" not in refused.text
        assert client.get("/edits/t%2F1.png").status_code == 401
        assert "t/1" in client.get("/ui", headers=headers).text
        wrong = client.post("/ui/login", data={"token": "nope", "next": "/ui"})
        assert wrong.status_code == 401 and "wrong token" in wrong.text
        login = client.post("/ui/login", data={"token": TOKEN, "next": "https://elsewhere.example/"})
        assert login.status_code == 303 and login.headers["location"] == "/ui"
        assert "httponly" in login.headers["set-cookie"].lower()
        # The cookie is now in the client's jar: the page and its pictures open without a header.
        assert 'data-request-id="t/1"' in client.get("/ui").text
        assert client.get("/edits/t%2F1.png").headers["content-type"] == "image/png"
