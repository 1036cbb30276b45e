"""The VLM backends (gemini, openai) against real local HTTP servers speaking their wire formats."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import httpx
import pytest

from editor_service.backends import BackendError, EditorBackend
from editor_service.backends._http import HttpVlmBackend
from editor_service.backends.gemini import GeminiBackend
from editor_service.backends.openai_compat import OpenAIBackend
from editor_service.settings import EditorSettings
from proto.edit import EditRequest
from tests.editor_service.fake_vlm import (
    FakeVlmServer,
    Reply,
    gemini_blocked,
    gemini_error,
    gemini_no_answer,
    gemini_ok,
    openai_error,
    openai_ok,
)
from tests.editor_service.test_backends import make_request

KEY = "SECRET-KEY-0123456789"
N = 8


def answer_dict(n: int = N, step: float = 0.4) -> dict[str, Any]:
    return {
        "risk_level": "High",
        "risk_category": "sudden_brake",
        "is_intersection": False,
        "analysis": "The lead car brakes hard {in} the ego's lane.",
        "waypoints": [[round(i * step, 3), 0.0] for i in range(n)],
    }


def answer_text(n: int = N) -> str:
    return json.dumps(answer_dict(n))


def request(mode: str = "edit") -> EditRequest:
    return make_request("same_ahead", horizon=N, mode=mode)


@dataclass
class Flavour:
    name: str
    ok: Callable[[str], Reply]
    error: Callable[..., Reply]
    make: Callable[..., HttpVlmBackend]


def _gemini(client: httpx.AsyncClient, url: str, **kw: Any) -> HttpVlmBackend:
    return GeminiBackend(client, base_url=url, api_key=KEY, backoff_s=0.01, **kw)


def _openai(client: httpx.AsyncClient, url: str, **kw: Any) -> HttpVlmBackend:
    return OpenAIBackend(client, base_url=url + "/v1", model="qwen-vl", api_key=KEY, backoff_s=0.01, **kw)


def _gemini_err(code: int, message: str = "boom", retry_delay: str | None = None) -> Reply:
    return gemini_error(code, message=message, retry_delay=retry_delay)


def _openai_err(code: int, message: str = "boom", retry_delay: str | None = None) -> Reply:
    headers = {"retry-after": retry_delay.removesuffix("s")} if retry_delay else None
    return openai_error(code, message=message, headers=headers)


GEMINI = Flavour("gemini", gemini_ok, _gemini_err, _gemini)
OPENAI = Flavour("openai", openai_ok, _openai_err, _openai)
FLAVOURS = pytest.mark.parametrize("flavour", [GEMINI, OPENAI], ids=lambda f: f.name)


def serve(
    flavour: Flavour, replies: list[Reply], req: EditRequest | None = None, **kw: Any
) -> tuple[Any, FakeVlmServer, HttpVlmBackend]:
    """Run one edit against a fake server; returns (answer or the exception, server, backend)."""
    req = req or request()

    async def main(server: FakeVlmServer) -> tuple[Any, HttpVlmBackend]:
        async with httpx.AsyncClient() as client:
            backend = flavour.make(client, server.url, **kw)
            try:
                return await backend.edit(req), backend
            except Exception as err:
                return err, backend

    with FakeVlmServer(replies) as server:
        result, backend = asyncio.run(main(server))
    if isinstance(result, Exception):
        assert KEY not in str(result) and KEY not in repr(result)
    return result, server, backend


def prompt_of(flavour: Flavour, call_body: dict[str, Any]) -> str:
    if flavour is GEMINI:
        return call_body["contents"][0]["parts"][1]["text"]
    return call_body["messages"][0]["content"][1]["text"]


# ---------------------------------------------------------------------------------------------
# Answers


@FLAVOURS
@pytest.mark.parametrize(
    "text",
    [
        answer_text(),
        "```json\n" + answer_text() + "\n```",
        json.dumps({"response": answer_dict()}, indent=4),
        "Here is my plan {roughly}. " + answer_text() + "\nHope this helps!",
    ],
    ids=["plain", "fenced", "response-wrapper", "prose"],
)
def test_good_answers_are_accepted(flavour: Flavour, text: str) -> None:
    answer, server, backend = serve(
        flavour, [flavour.ok(text)], prices={"input_per_mtok": 1.0, "output_per_mtok": 2.0}
    )
    assert not isinstance(answer, Exception), answer
    assert answer.risk_level == "High" and len(answer.waypoints) == N
    assert len(server.calls) == 1
    assert backend.usage is not None and backend.usage == backend.last_usage
    assert backend.usage.prompt_tokens == 1000 and backend.usage.completion_tokens == 200
    assert backend.usage.total_tokens == 1200
    assert math.isclose(backend.usage.cost_usd, (1000 * 1.0 + 200 * 2.0) / 1e6)
    assert backend.usage_for(request().request_id) == backend.usage
    assert isinstance(backend, EditorBackend)


@FLAVOURS
def test_short_answer_is_repaired_on_the_second_call(flavour: Flavour) -> None:
    short = answer_text(N - 3)
    answer, server, backend = serve(flavour, [flavour.ok(short), flavour.ok(answer_text())])
    assert not isinstance(answer, Exception), answer
    assert len(answer.waypoints) == N
    assert len(server.calls) == 2
    repair = prompt_of(flavour, server.calls[1].body)
    assert f"expected {N} waypoints (the horizon), got {N - 3}" in repair
    assert short in repair
    assert repair.startswith(prompt_of(flavour, server.calls[0].body))
    assert backend.usage is not None and backend.usage.total_tokens == 2400


@FLAVOURS
def test_long_answer_twice_is_a_backend_error(flavour: Flavour) -> None:
    error, server, _ = serve(flavour, [flavour.ok(answer_text(N + 4))])
    assert isinstance(error, BackendError)
    assert "after one repair attempt" in str(error) and f"got {N + 4}" in str(error)
    assert len(server.calls) == 2


@FLAVOURS
def test_nan_waypoints_are_rejected_after_a_repair(flavour: Flavour) -> None:
    text = answer_text().replace("[0.4, 0.0]", "[NaN, 0.0]")
    assert "NaN" in text
    error, server, _ = serve(flavour, [flavour.ok(text)])
    assert isinstance(error, BackendError) and "non-finite" in str(error)
    assert len(server.calls) == 2


@FLAVOURS
def test_not_json_at_all_is_a_backend_error(flavour: Flavour) -> None:
    error, server, _ = serve(flavour, [flavour.ok("I cannot help with driving scenarios.")])
    assert isinstance(error, BackendError) and "no JSON object" in str(error)
    assert len(server.calls) == 2


# ---------------------------------------------------------------------------------------------
# Replies that are no answer: a backend error naming the reason, no repair call, the usage kept


PRICES = {"input_per_mtok": 1.0, "output_per_mtok": 10.0}


def _cost(prompt: int, completion: int) -> float:
    return (prompt * PRICES["input_per_mtok"] + completion * PRICES["output_per_mtok"]) / 1e6


CUT = answer_text()[: len(answer_text()) // 2]
"""An answer cut off half way, as a model at its output limit leaves it."""


@pytest.mark.parametrize(
    ("flavour", "reply", "words", "usage"),
    [
        (
            GEMINI,
            gemini_ok(CUT, "MAX_TOKENS", (1000, 150), thoughts=350),
            ["MAX_TOKENS", "cut off"],
            (1000, 500),
        ),
        (
            GEMINI,
            gemini_no_answer("MAX_TOKENS", (1000, 0), thoughts=800),
            ["MAX_TOKENS", "cut off"],
            (1000, 800),
        ),
        (GEMINI, gemini_no_answer("SAFETY", (1000, 0)), ["finishReason SAFETY"], (1000, 0)),
        (
            GEMINI,
            gemini_no_answer("RECITATION", (900, 40), message="cites"),
            ["RECITATION: cites"],
            (900, 40),
        ),
        (GEMINI, gemini_no_answer("PROHIBITED_CONTENT", (800, 0)), ["PROHIBITED_CONTENT"], (800, 0)),
        (GEMINI, gemini_blocked("OTHER", 700), ["prompt blocked", "blockReason OTHER"], (700, 0)),
        (
            OPENAI,
            openai_ok(CUT, (1000, 500), finish="length", reasoning_tokens=300),
            ["finish_reason length", "cut off"],
            (1000, 500),
        ),
        (OPENAI, openai_ok(None, (1000, 0), finish="content_filter"), ["content_filter"], (1000, 0)),
        (
            OPENAI,
            openai_ok(None, (1000, 12), refusal="I can't help with that."),
            ["refused", "can't help"],
            (1000, 12),
        ),
        (
            OPENAI,
            openai_ok(None, (1000, 30), finish="tool_calls"),
            ["called a tool", "tool_calls"],
            (1000, 30),
        ),
    ],
    ids=[
        "gemini-max-tokens",
        "gemini-thinking-used-the-limit",
        "gemini-safety",
        "gemini-recitation",
        "gemini-prohibited",
        "gemini-prompt-blocked",
        "openai-length",
        "openai-content-filter",
        "openai-refusal",
        "openai-tool-call",
    ],
)
def test_no_answer_is_a_backend_error_with_its_usage(
    flavour: Flavour, reply: Reply, words: list[str], usage: tuple[int, int]
) -> None:
    error, server, backend = serve(flavour, [reply, flavour.ok(answer_text())], prices=PRICES)
    assert isinstance(error, BackendError), error
    for word in words:
        assert word in str(error), (word, str(error))
    assert len(server.calls) == 1  # no repair call: it would be cut off or blocked again
    billed = backend.usage_for(request().request_id)  # what the pipeline puts in the fallback
    assert billed is not None and error.usage == billed
    assert (billed.prompt_tokens, billed.completion_tokens) == usage
    assert billed.cost_usd == pytest.approx(_cost(*usage))


@FLAVOURS
def test_a_repair_that_is_cut_off_bills_both_calls(flavour: Flavour) -> None:
    cut = (
        gemini_ok(CUT, "MAX_TOKENS", (1100, 300))
        if flavour is GEMINI
        else openai_ok(CUT, (1100, 300), "length")
    )
    error, server, backend = serve(flavour, [flavour.ok(answer_text(N - 3)), cut], prices=PRICES)
    assert isinstance(error, BackendError) and "cut off" in str(error)
    assert len(server.calls) == 2
    billed = backend.usage_for(request().request_id)
    assert billed is not None and (billed.prompt_tokens, billed.completion_tokens) == (2100, 500)
    assert billed.cost_usd == pytest.approx(_cost(1000, 200) + _cost(1100, 300))


def test_gemini_thinking_tokens_are_billed_as_output() -> None:
    answer, _, backend = serve(GEMINI, [gemini_ok(answer_text(), usage=(1000, 200), thoughts=600)])
    assert not isinstance(answer, Exception), answer
    assert backend.usage is not None
    assert (backend.usage.completion_tokens, backend.usage.total_tokens) == (800, 1800)


def test_openai_reasoning_tokens_are_counted_once() -> None:
    reply = openai_ok(answer_text(), (1000, 700), reasoning_tokens=500)  # 500 of the 700 are reasoning
    answer, _, backend = serve(OPENAI, [reply])
    assert not isinstance(answer, Exception), answer
    assert backend.usage is not None and backend.usage.completion_tokens == 700


def test_openai_other_finish_reasons_with_content_are_answers() -> None:
    answer, _, _ = serve(OPENAI, [openai_ok(answer_text(), finish="eos_token")])  # TGI's natural stop
    assert not isinstance(answer, Exception), answer


# ---------------------------------------------------------------------------------------------
# Transport: retries, no retries, timeouts


@FLAVOURS
def test_429_is_retried_after_the_server_delay(flavour: Flavour) -> None:
    answer, server, _ = serve(
        flavour, [flavour.error(429, "quota", retry_delay="1s"), flavour.ok(answer_text())]
    )
    assert not isinstance(answer, Exception), answer
    assert len(server.calls) == 2
    assert server.calls[1].time - server.calls[0].time >= 0.9


@FLAVOURS
@pytest.mark.parametrize("code", [400, 401, 403, 404])
def test_client_errors_are_not_retried(flavour: Flavour, code: int) -> None:
    error, server, _ = serve(flavour, [flavour.error(code, f"bad thing with key {KEY}")])
    assert isinstance(error, BackendError)
    assert f"HTTP {code}" in str(error) and "bad thing" in str(error)
    assert "***" in str(error)  # the echoed key is redacted
    assert len(server.calls) == 1


@FLAVOURS
def test_500_and_503_are_retried(flavour: Flavour) -> None:
    replies = [flavour.error(500), flavour.error(503), flavour.ok(answer_text())]
    answer, server, _ = serve(flavour, replies)
    assert not isinstance(answer, Exception), answer
    assert len(server.calls) == 3


@FLAVOURS
def test_persistent_503_gives_up_after_the_retries(flavour: Flavour) -> None:
    error, server, _ = serve(flavour, [flavour.error(503, "overloaded")], retries=2)
    assert isinstance(error, BackendError) and "HTTP 503" in str(error) and "3 attempts" in str(error)
    assert len(server.calls) == 3


@FLAVOURS
def test_a_server_that_never_answers_times_out_after_the_retries(flavour: Flavour) -> None:
    error, server, _ = serve(flavour, [Reply(delay_s=30.0)], timeout_s=0.2, retries=2)
    assert isinstance(error, BackendError) and "no answer within 0.2 s" in str(error)
    assert len(server.calls) == 3


@FLAVOURS
def test_a_non_json_200_is_a_backend_error(flavour: Flavour) -> None:
    error, server, _ = serve(flavour, [Reply(body=b"<html>oops</html>")])
    assert isinstance(error, BackendError) and "not a JSON object" in str(error)
    assert len(server.calls) == 1


@FLAVOURS
def test_concurrency_is_limited(flavour: Flavour) -> None:
    async def main(server: FakeVlmServer) -> None:
        async with httpx.AsyncClient() as client:
            backend = flavour.make(client, server.url, concurrency=2)
            reqs = [make_request("same_ahead", horizon=N, request_id=f"r{i}") for i in range(4)]
            await asyncio.gather(*(backend.edit(r) for r in reqs))

    slow = flavour.ok(answer_text())
    slow.delay_s = 0.3
    with FakeVlmServer([slow]) as server:
        asyncio.run(main(server))
    times = sorted(c.time for c in server.calls)
    assert len(times) == 4
    assert times[2] - times[0] >= 0.25  # the third call waited for a slot


# ---------------------------------------------------------------------------------------------
# Through the service: the fallback's usage and /metrics count the billed tokens of failed calls


def test_the_service_bills_truncated_and_blocked_answers() -> None:
    from editor_service.app import create_app
    from tests.editor_service.server import serve as serve_app
    from tests.editor_service.test_app import PNG

    replies = [
        gemini_ok(CUT, "MAX_TOKENS", (1000, 100), thoughts=400),
        gemini_blocked("SAFETY", 900),
    ]
    body = request().model_dump(mode="json")
    body["bev"] |= {"png_base64": PNG, "width_px": 64, "height_px": 64}
    with FakeVlmServer(replies) as fake:
        settings = EditorSettings(
            VILTA_EDITOR_BACKEND="gemini",
            GEMINI_API_KEY=KEY,
            VILTA_GEMINI_URL=fake.url,
            VILTA_ZENOH=False,
            VILTA_PRICE_INPUT_PER_MTOK=PRICES["input_per_mtok"],
            VILTA_PRICE_OUTPUT_PER_MTOK=PRICES["output_per_mtok"],
        )
        with serve_app(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
            cut = client.post("/edit", json=body | {"request_id": "cut-1"}).json()
            blocked = client.post("/edit", json=body | {"request_id": "blocked-1"}).json()
            metrics = client.get("/metrics").text
    assert len(fake.calls) == 2  # neither got a repair call
    assert cut["status"] == "fallback" and "finishReason MAX_TOKENS" in cut["reason"]
    assert cut["usage"]["prompt_tokens"] == 1000 and cut["usage"]["completion_tokens"] == 500
    assert cut["usage"]["cost_usd"] == pytest.approx(_cost(1000, 500))
    assert blocked["status"] == "fallback" and "blockReason SAFETY" in blocked["reason"]
    assert blocked["usage"]["prompt_tokens"] == 900
    assert 'vilta_vlm_tokens_total{backend="gemini",kind="prompt"} 1900.0' in metrics
    assert 'vilta_vlm_tokens_total{backend="gemini",kind="completion"} 500.0' in metrics
    spent = next(line for line in metrics.splitlines() if line.startswith("vilta_vlm_cost_usd_total"))
    assert float(spent.split()[-1]) == pytest.approx(_cost(1900, 500))
    assert KEY not in metrics and KEY not in cut["reason"]
