"""Schemathesis against the service's own OpenAPI document: whatever a client sends, never a 5xx, and
only statuses and media types the document declares (``status_code_conformance``,
``content_type_conformance``).

The app runs in process (ASGI, its lifespan started by schemathesis), REST only, with a token set so
that both the 401 path and, with the token, the editing and stored-edit paths (404 for an unknown id)
are exercised. A second one runs on uvicorn and waits for a Zenoh router that is not yet there, so
that ``/readyz`` answers 503.
Bounded: a fixed number of examples per operation, no deadline (an edit runs the LQR), so it stays
well under 30 s.
"""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import content_type_conformance, not_a_server_error, status_code_conformance

from editor_service.app import create_app
from editor_service.settings import EditorSettings
from proto.zenoh_session import ZenohSettings, open_session
from tests.editor_service.server import serve
from tests.editor_service.test_zenoh import _free_port, _wait

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy on absurd (valid) numbers
TOKEN = "fuzz-token"
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance]
app = create_app(EditorSettings(VILTA_ZENOH=False, VILTA_API_TOKEN=TOKEN, VILTA_KEEP_EDITS=50))
schema = schemathesis.openapi.from_asgi("/openapi.json", app)


@schema.parametrize()
@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_any_request_gets_a_documented_answer(case: schemathesis.Case) -> None:
    case.call_and_validate(checks=CHECKS)


@schema.include(path_regex="^/edit").parametrize()
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_any_authorized_request_gets_a_documented_answer(case: schemathesis.Case) -> None:
    case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"}, checks=CHECKS)


def test_probes_while_zenoh_waits_for_its_router_get_documented_answers() -> None:
    """``/readyz`` is 503 while the Zenoh session has no router (by design, hence no
    ``not_a_server_error`` here): documented, as ``/healthz`` and the ``text/plain`` ``/metrics`` are.
    The router comes at the end, so the session opens and closes as in production."""
    port = _free_port()  # nothing listens here yet
    settings = EditorSettings(VILTA_EDITOR_ID="fuzz-waiting", VILTA_ZENOH_DRAIN_S=0)
    zenoh = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[])
    with serve(create_app(settings, zenoh=zenoh)) as url:
        waiting = schemathesis.openapi.from_url(f"{url}/openapi.json")
        statuses = {}
        for path in ("/healthz", "/readyz", "/metrics"):
            response = (
                waiting[path]["GET"]
                .Case()
                .call_and_validate(checks=[status_code_conformance, content_type_conformance])
            )
            statuses[path] = response.status_code
        assert statuses == {"/healthz": 200, "/readyz": 503, "/metrics": 200}
        router = open_session(mode="router", listen=[f"tcp/127.0.0.1:{port}"], connect=[])
        try:
            _wait(lambda: httpx.get(f"{url}/readyz").status_code == 200, "the editor to find the router")
        finally:
            router.close()
