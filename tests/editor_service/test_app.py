"""The editor service over REST, on a real uvicorn server on loopback."""

import base64
import json

import cv2
import httpx
import numpy as np
import pytest

from editor_service.app import create_app
from editor_service.settings import EditorSettings
from proto.edit import SCHEMA_VERSION, EditRequest
from tests.editor_service.server import serve
from tests.editor_service.test_backends import make_request

PNG = base64.b64encode(cv2.imencode(".png", np.full((64, 64, 3), 128, np.uint8))[1].tobytes()).decode()


def _body(**changes) -> dict:
    request = make_request("same_ahead", "sudden_brake")
    data = request.model_dump(mode="json")
    data["bev"] = data["bev"] | {"png_base64": PNG, "width_px": 64, "height_px": 64}
    data["request_id"] = changes.pop("request_id", "req-1")
    return data | changes


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    log = tmp_path_factory.mktemp("log") / "edits.jsonl"
    settings = EditorSettings(VILTA_EDIT_LOG=log, VILTA_MAX_BODY_BYTES=512 * 1024, VILTA_ZENOH=False)
    with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        yield client, log


def test_edit_round_trip_and_stored_views(service):
    client, log = service
    response = client.post("/edit", json=_body(request_id="rt-1"))
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["status"] == "edited" and answer["backend"] == "scripted"
    assert len(answer["t_final"]["x"]) == _body()["horizon"]
    stored = client.get("/edits/rt-1").json()
    assert stored["response"]["request_id"] == "rt-1" and "png_base64" not in stored["request"]["bev"]
    picture = client.get("/edits/rt-1.png")
    assert picture.headers["content-type"] == "image/png"
    assert cv2.imdecode(np.frombuffer(picture.content, np.uint8), cv2.IMREAD_COLOR) is not None
    record = json.loads(log.read_text().splitlines()[-1])
    assert record["request"]["request_id"] == "rt-1" and record["answer"]["waypoints"]
    assert client.get("/edits/nope").status_code == 404


def test_probes_and_metrics(service):
    client, _ = service
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["ready"] is True and ready["backend"] == "scripted"
    assert ready["checks"] == {"backend": True, "zenoh": "disabled"} and ready["reasons"] == []
    client.post("/edit", json=_body(request_id="m-1"))
    text = client.get("/metrics").text
    assert 'vilta_edits_total{backend="scripted",status="edited"}' in text
    assert "vilta_backend_latency_seconds_bucket" in text


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"horizon": "many"}, "horizon"),
        ({"maneuver": "barrel_roll"}, "maneuver"),
        ({"fps": -1}, "fps"),
    ],
)
def test_invalid_bodies_are_422_naming_the_field(service, change, field):
    client, _ = service
    response = client.post("/edit", json=_body(**change))
    assert response.status_code == 422
    assert field in json.dumps(response.json()["detail"])


def test_bad_images_and_versions_are_422(service):
    client, _ = service
    bad_b64 = _body()
    bad_b64["bev"]["png_base64"] = "not base64!!"
    response = client.post("/edit", json=bad_b64)
    assert response.status_code == 422 and "base64" in response.text
    not_png = _body()
    not_png["bev"]["png_base64"] = base64.b64encode(b"GIF89a" + b"\0" * 20).decode()
    response = client.post("/edit", json=not_png)
    assert response.status_code == 422 and "PNG" in response.text
    response = client.post("/edit", json=_body(schema_version="2.0"))
    assert response.status_code == 422 and f"'{SCHEMA_VERSION}'" in response.text  # names its own


def test_oversized_and_garbage_bodies(service):
    client, _ = service
    big = client.post(
        "/edit", content=b"{" + b" " * (600 * 1024) + b"}", headers={"content-type": "application/json"}
    )
    assert big.status_code == 413 and "limit" in big.text
    garbage = client.post("/edit", content=b"\xff\x00 not json", headers={"content-type": "application/json"})
    assert garbage.status_code == 422, garbage.text
    assert "must be UTF-8 JSON" in garbage.text and "0xff at offset 0" in garbage.text
    not_json = client.post("/edit", content=b"{not json", headers={"content-type": "application/json"})
    assert not_json.status_code == 422 and "json_invalid" in not_json.text
    empty = client.post("/edit", content=b"", headers={"content-type": "application/json"})
    assert empty.status_code == 422 and "body" in empty.text


def test_a_streamed_body_over_the_limit_is_413_not_400(service):
    client, _ = service

    def chunks():  # no content-length: the limit is only seen while reading
        for _ in range(12):
            yield b" " * (64 * 1024)

    response = client.post("/edit", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413 and "VILTA_MAX_BODY_BYTES" in response.text
    # Before routing, so on any route (and the OpenAPI document says so for each).
    probe = client.request("GET", "/healthz", content=b" " * (600 * 1024))
    assert probe.status_code == 413 and probe.headers["content-type"] == "application/json"
    assert "413" in client.get("/openapi.json").json()["paths"]["/healthz"]["get"]["responses"]


def test_missing_fields_are_named_and_counted(service):
    client, _ = service
    body = _body()
    del body["risky"]
    response = client.post("/edit", json=body)
    assert response.status_code == 422
    assert any(error["loc"] == ["body", "risky"] for error in response.json()["detail"])
    assert 'vilta_requests_rejected_total{reason="invalid"}' in client.get("/metrics").text


def test_a_wrong_schema_version_names_the_served_versions(service):
    client, _ = service
    response = client.post("/edit", json=_body(schema_version="2.0"))
    assert response.status_code == 422
    (error,) = response.json()["detail"]
    assert error["loc"] == ["body", "schema_version"]
    assert "serves schema_version 1.x" in error["msg"] and "'2.0'" in error["msg"]


def test_token_is_required_when_set():
    settings = EditorSettings(VILTA_API_TOKEN="s3cret-token", VILTA_ZENOH=False)
    with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        assert client.post("/edit", json=_body()).status_code == 401
        wrong = client.post("/edit", json=_body(), headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401 and "s3cret" not in wrong.text
        ok = client.post("/edit", json=_body(), headers={"Authorization": "Bearer s3cret-token"})
        assert ok.status_code == 200
        assert client.get("/edits/req-1").status_code == 401
        assert client.get("/healthz").status_code == 200


def test_the_openapi_document_describes_edit(service):
    client, _ = service
    spec = client.get("/openapi.json").json()
    assert "/edit" in spec["paths"] and "EditRequest" in json.dumps(spec)
    assert EditRequest.model_json_schema()["examples"]
    paths = spec["paths"]
    documented = {
        (path, status): sorted(answer.get("content", {}))
        for path, operations in paths.items()
        for operation in operations.values()
        for status, answer in operation["responses"].items()
    }
    assert {"401", "413", "422"} <= {status for path, status in documented if path == "/edit"}
    assert documented[("/edits/{request_id}", "404")] == ["application/json"]
    assert documented[("/edits/{request_id}.png", "200")] == ["image/png"]
    assert documented[("/readyz", "503")] == ["application/json"]
    assert documented[("/metrics", "200")] == ["text/plain"]


def _metric(text: str, name: str) -> float:
    """The value of the sample ``name`` (with its labels) in a Prometheus text page."""
    (line,) = [line for line in text.splitlines() if line.startswith(name + " ")]
    return float(line.split()[-1])


def _vlm_body(n: int) -> dict:
    request = make_request("same_ahead", "sudden_brake", horizon=n)
    data = request.model_dump(mode="json")
    data["bev"] = data["bev"] | {"png_base64": PNG, "width_px": 64, "height_px": 64}
    return data | {"request_id": "vlm-1"}


def test_service_with_gemini_against_a_local_gemini_server():
    from tests.editor_service.fake_vlm import FakeVlmServer, gemini_error, gemini_ok
    from tests.editor_service.test_vlm_backends import answer_dict

    n = 12
    good = json.dumps(answer_dict(n))
    replies = [
        gemini_error(503, retry_delay="0.05s"),  # one retry, counted in /metrics
        gemini_ok(good, usage=(1500, 300)),
        gemini_ok("the road is nice"),
        gemini_ok("still no JSON"),
    ]
    with FakeVlmServer(replies) as fake:
        settings = EditorSettings(
            VILTA_EDITOR_BACKEND="gemini",
            GEMINI_API_KEY="key-never-shown",
            VILTA_GEMINI_URL=fake.url,
            VILTA_VLM_RETRIES=2,
            VILTA_ZENOH=False,
            VILTA_PRICE_INPUT_PER_MTOK=0.30,
            VILTA_PRICE_OUTPUT_PER_MTOK=2.50,
        )
        with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
            edited = client.post("/edit", json=_vlm_body(n))
            assert edited.status_code == 200, edited.text
            assert edited.json()["status"] == "edited" and edited.json()["backend"] == "gemini"
            assert edited.json()["usage"]["prompt_tokens"] == 1500
            cost = (1500 * 0.30 + 300 * 2.50) / 1e6  # the configured prices, USD per million tokens
            assert edited.json()["usage"]["cost_usd"] == pytest.approx(cost)
            # Garbage twice (the answer and its one repair): a fallback with the reason, not a 5xx.
            fallback = client.post("/edit", json=_vlm_body(n) | {"request_id": "vlm-2"})
            assert fallback.status_code == 200
            assert fallback.json()["status"] == "fallback" and "JSON" in fallback.json()["reason"]
            assert "key-never-shown" not in fallback.text
            metrics = client.get("/metrics").text
            assert "key-never-shown" not in metrics
            assert 'vilta_vlm_retries_total{backend="gemini"} 1.0' in metrics
            assert (
                'vilta_vlm_tokens_total{backend="gemini",kind="prompt"} 3500.0' in metrics
            )  # 1500 + 2 x 1000
            # The fallback's two calls (answer and repair, 1000 + 200 tokens each) are billed too.
            spent = _metric(metrics, 'vilta_vlm_cost_usd_total{backend="gemini"}')
            assert spent == pytest.approx(cost + 2 * (1000 * 0.30 + 200 * 2.50) / 1e6)
            assert fallback.json()["usage"]["prompt_tokens"] == 2000
        assert fake.calls[0].path.endswith("/v1beta/models/gemini-2.5-flash:generateContent")


def test_truncated_and_corrupt_pngs_are_422(service):
    client, _ = service
    raw = base64.b64decode(PNG)
    for data, words in ((raw[:20], "truncated"), (raw[:29] + b"\x00" + raw[30:], "corrupt")):
        body = _body()
        body["bev"]["png_base64"] = base64.b64encode(data).decode()
        response = client.post("/edit", json=body)
        assert response.status_code == 422 and words in response.text
