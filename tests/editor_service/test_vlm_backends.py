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

from editor_service.answer import AnswerError, answer_json_schema
from editor_service.backends import BackendError, EditorBackend, make_backend
from editor_service.backends._http import HttpVlmBackend
from editor_service.backends.gemini import GeminiBackend, gemini_schema
from editor_service.backends.openai_compat import OpenAIBackend
from editor_service.parse import parse_answer
from editor_service.prompt import build_prompt, repair_prompt
from proto.edit import EditRequest
from tests.editor_service.fake_vlm import (
    Call,
    FakeVlmServer,
    Reply,
    gemini_error,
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


def test_gemini_safety_stop_is_a_backend_error_without_retry() -> None:
    blocked = Reply(body={"candidates": [{"finishReason": "SAFETY", "index": 0}]})
    error, server, _ = serve(GEMINI, [blocked])
    assert isinstance(error, BackendError) and "SAFETY" in str(error)
    assert len(server.calls) == 1
    no_candidates = Reply(body={"promptFeedback": {"blockReason": "SAFETY"}, "usageMetadata": {}})
    error, server, _ = serve(GEMINI, [no_candidates])
    assert isinstance(error, BackendError) and "no candidates" in str(error) and "SAFETY" in str(error)
    assert len(server.calls) == 1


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
# Golden request bodies


def _golden(backend_cls: type, req: EditRequest, **kw: Any) -> tuple[Call, dict[str, Any]]:
    async def main(server: FakeVlmServer) -> HttpVlmBackend:
        async with httpx.AsyncClient() as client:
            extra = {"base_url": server.url + ("/v1" if backend_cls is OpenAIBackend else "")}
            backend = backend_cls(client, api_key=KEY, **extra, **kw)
            await backend.edit(req)
            return backend

    ok = gemini_ok if backend_cls is GeminiBackend else openai_ok
    with FakeVlmServer([ok(answer_text())]) as server:
        asyncio.run(main(server))
    assert len(server.calls) == 1
    return server.calls[0], server.calls[0].body


def _gemini_expected_schema() -> dict[str, Any]:
    wp_desc = answer_json_schema(N)["properties"]["waypoints"]["description"]
    return {
        "description": answer_json_schema(N)["description"],
        "properties": {
            "risk_level": {
                "description": "How dangerous the edited scene is",
                "enum": ["High", "Medium", "Low"],
                "type": "STRING",
            },
            "risk_category": {
                "description": "The hazardous maneuver performed, e.g. 'sudden_brake'",
                "type": "STRING",
            },
            "is_intersection": {
                "description": "Whether the ego vehicle is at an intersection",
                "type": "BOOLEAN",
            },
            "analysis": {
                "description": "One paragraph of reasoning about the scene and the edit",
                "type": "STRING",
            },
            "waypoints": {
                "description": wp_desc,
                "items": {"type": "ARRAY", "items": {"type": "NUMBER"}, "minItems": 2, "maxItems": 2},
                "type": "ARRAY",
                "minItems": N,
                "maxItems": N,
            },
        },
        "propertyOrdering": ["risk_level", "risk_category", "is_intersection", "analysis", "waypoints"],
        "required": ["risk_level", "risk_category", "is_intersection", "analysis", "waypoints"],
        "type": "OBJECT",
    }


@pytest.mark.parametrize(
    ("model", "kw", "thinking"),
    [
        ("gemini-2.5-flash", {}, {"thinkingBudget": 0}),
        ("gemini-2.5-flash", {"thinking_level": "low", "thinking_budget": 512}, {"thinkingBudget": 512}),
        ("gemini-3-pro-preview", {"thinking_level": "low"}, {"thinkingLevel": "low"}),
        ("gemini-3-pro-preview", {"thinking_budget": 512}, None),
    ],
)
def test_gemini_golden_request(model: str, kw: dict[str, Any], thinking: dict[str, Any] | None) -> None:
    req = request()
    call, body = _golden(GeminiBackend, req, model=model, temperature=0.3, **kw)
    assert call.path == f"/v1beta/models/{model}:generateContent"
    assert call.headers["x-goog-api-key"] == KEY
    assert KEY not in call.path
    config: dict[str, Any] = {
        "temperature": 0.3,
        "responseMimeType": "application/json",
        "responseSchema": _gemini_expected_schema(),
    }
    if thinking is not None:
        config["thinkingConfig"] = thinking
    assert body == {
        "contents": [
            {
                "role": "user",
                "parts": [
                    {"inline_data": {"mime_type": "image/png", "data": req.bev.png_base64}},
                    {"text": build_prompt(req)},
                ],
            }
        ],
        "generationConfig": config,
    }
    assert "additionalProperties" not in json.dumps(body) and "title" not in json.dumps(config)


def test_openai_golden_request() -> None:
    req = request()
    call, body = _golden(OpenAIBackend, req, model="qwen2.5-vl")
    assert call.path == "/v1/chat/completions"
    assert call.headers["authorization"] == f"Bearer {KEY}"
    assert body == {
        "model": "qwen2.5-vl",
        "temperature": 0.2,
        "messages": [
            {
                "role": "user",
                "content": [
                    {
                        "type": "image_url",
                        "image_url": {"url": "data:image/png;base64," + req.bev.png_base64},
                    },
                    {"type": "text", "text": build_prompt(req)},
                ],
            }
        ],
        "response_format": {
            "type": "json_schema",
            "json_schema": {"name": "vilta_edit", "schema": answer_json_schema(N), "strict": True},
        },
    }


def test_openai_without_a_key_sends_no_authorization() -> None:
    async def main(server: FakeVlmServer) -> None:
        async with httpx.AsyncClient() as client:
            await OpenAIBackend(client, base_url=server.url + "/v1", model="m").edit(request())

    with FakeVlmServer([openai_ok(answer_text())]) as server:
        asyncio.run(main(server))
    assert "authorization" not in server.calls[0].headers


def test_make_backend_builds_the_vlm_backends() -> None:
    async def main() -> None:
        async with httpx.AsyncClient() as client:
            gemini = make_backend("gemini", client=client, api_key=KEY)
            openai = make_backend("openai", client=client, model="m", base_url="http://127.0.0.1:1/v1")
            assert isinstance(gemini, GeminiBackend) and gemini.name == "gemini"
            assert isinstance(openai, OpenAIBackend) and openai.name == "openai"
            assert KEY not in repr(gemini)

    asyncio.run(main())
    with pytest.raises(ValueError, match="API key"):
        GeminiBackend(httpx.AsyncClient(), api_key="")


def test_gemini_schema_drops_unsupported_keywords() -> None:
    schema = gemini_schema(
        {
            "$schema": "x",
            "title": "T",
            "type": "object",
            "additionalProperties": False,
            "properties": {"a": {"type": "integer", "title": "A"}},
        }
    )
    assert schema == {"type": "OBJECT", "properties": {"a": {"type": "INTEGER"}}, "propertyOrdering": ["a"]}


# ---------------------------------------------------------------------------------------------
# Prompt and parser


def test_prompt_edit_and_generate_modes() -> None:
    edit = build_prompt(make_request("same_ahead", horizon=40))
    generate = build_prompt(make_request("same_ahead", horizon=40, mode="generate"))
    for text in (edit, generate):
        for word in (
            "WHITE",
            "YELLOW",
            "BLUE",
            "GREY",
            "MAGENTA",
            "15 frames per second",
            "N = 40",
            "sudden_brake",
            "same_ahead",
            "NOT at an intersection",
            "exactly 40 pairs",
            '"waypoints"',
        ):
            assert word in text, word
    assert "T_base" in edit and "T_base" not in generate
    assert "[0.000, 0.000]" in edit
    route_line = next(line for line in edit.splitlines() if line.startswith("Future route"))
    assert len(json.loads(route_line.split(": ", 1)[1])) <= 20
    crossing = build_prompt(make_request("crossing"))
    assert "IS at an intersection" in crossing and "more freedom" in crossing
    assert "expected 40" in repair_prompt("{}", "expected 40 waypoints, got 3")


def test_parse_answer_forgives_and_explains() -> None:
    assert parse_answer('{"answer": ' + answer_text() + "}").risk_level == "High"
    nan = parse_answer(answer_text().replace("[0.4, 0.0]", "[nan, 0.0]"))
    assert math.isnan(nan.waypoints[1][0])
    fenced = parse_answer("Some {not json} text\n```json\n" + answer_text() + "\n```\nbye")
    assert len(fenced.waypoints) == N
    with pytest.raises(AnswerError, match="no JSON object"):
        parse_answer("no braces here")
    with pytest.raises(AnswerError, match="empty"):
        parse_answer("  ")
    missing = answer_dict()
    del missing["analysis"]
    with pytest.raises(AnswerError, match=r"lacks the fields \['analysis'\]"):
        parse_answer(json.dumps(missing))
    with pytest.raises(AnswerError, match="risk_level"):
        parse_answer(json.dumps({**answer_dict(), "risk_level": "Extreme"}))
