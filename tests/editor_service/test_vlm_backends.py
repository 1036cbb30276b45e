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
from editor_service.backends import BackendError, EditorBackend, build_backend, make_backend
from editor_service.backends._http import HttpVlmBackend
from editor_service.backends.gemini import GeminiBackend, gemini_schema
from editor_service.backends.openai_compat import OpenAIBackend
from editor_service.parse import parse_answer
from editor_service.prompt import build_prompt, repair_prompt
from editor_service.settings import EditorSettings
from proto.edit import EditRequest
from tests.editor_service.fake_vlm import (
    Call,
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
        ("gemini-2.5-flash", {"thinking_budget": 512}, {"thinkingBudget": 512}),
        ("gemini-2.5-pro", {}, {"thinkingBudget": 128}),
        ("gemini-3-pro-preview", {"thinking_level": "high"}, {"thinkingLevel": "high"}),
        ("gemini-2.0-flash", {}, None),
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


# ---------------------------------------------------------------------------------------------
# Thinking and temperature, per model family, from the settings


def _gemini_config(**kw: Any) -> dict[str, Any]:
    """The ``generationConfig`` a Gemini backend built with ``kw`` sends."""
    backend = GeminiBackend(httpx.AsyncClient(), api_key=KEY, **kw)
    config = backend.request_body(request(), "prompt")["generationConfig"]
    return {k: v for k, v in config.items() if k in ("temperature", "thinkingConfig")}


@pytest.mark.parametrize(
    ("kw", "expected"),
    [
        ({"model": "gemini-2.5-flash"}, {"temperature": 0.2, "thinkingConfig": {"thinkingBudget": 0}}),
        ({"model": "gemini-2.5-flash-lite"}, {"temperature": 0.2, "thinkingConfig": {"thinkingBudget": 0}}),
        ({"model": "gemini-2.5-pro"}, {"temperature": 0.2, "thinkingConfig": {"thinkingBudget": 128}}),
        (
            {"model": "gemini-2.5-pro", "thinking_budget": -1},
            {"temperature": 0.2, "thinkingConfig": {"thinkingBudget": -1}},
        ),
        ({"model": "gemini-2.5-flash", "temperature": "omit"}, {"thinkingConfig": {"thinkingBudget": 0}}),
        ({"model": "gemini-3-pro-preview"}, {"thinkingConfig": {"thinkingLevel": "low"}}),
        (
            {"model": "gemini-3-flash-preview", "thinking_level": "MINIMAL"},
            {"thinkingConfig": {"thinkingLevel": "minimal"}},
        ),
        (
            {"model": "gemini-3-pro-preview", "temperature": 1.0},
            {"temperature": 1.0, "thinkingConfig": {"thinkingLevel": "low"}},
        ),
        ({"model": "models/gemini-2.0-flash", "temperature": 0}, {"temperature": 0.0}),
    ],
)
def test_gemini_thinking_and_temperature_defaults(kw: dict[str, Any], expected: dict[str, Any]) -> None:
    assert _gemini_config(**kw) == expected


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        (
            {"model": "gemini-2.5-pro", "thinking_budget": 0},
            ["gemini-2.5-pro cannot turn thinking off", "128..32768"],
        ),
        ({"model": "gemini-2.5-flash", "thinking_budget": 30000}, ["30000", "0 (off) or 1..24576"]),
        ({"model": "gemini-2.5-flash-lite", "thinking_budget": 100}, ["100", "512..24576"]),
        (
            {"model": "gemini-3-pro-preview", "thinking_level": "maximal"},
            ["'maximal'", "minimal, low, medium, high"],
        ),
        (
            {"model": "gemini-3-pro-preview", "thinking_budget": 512},
            ["Gemini 3", "thinking level", "VILTA_VLM_THINKING_LEVEL"],
        ),
        (
            {"model": "gemini-2.5-flash", "thinking_level": "low"},
            ["thinking budget", "VILTA_VLM_THINKING_BUDGET"],
        ),
        ({"model": "gemini-2.5-flash", "temperature": 3.0}, ["[0, 2]"]),
    ],
)
def test_gemini_settings_the_model_does_not_take_are_refused(kw: dict[str, Any], words: list[str]) -> None:
    with pytest.raises(ValueError) as caught:
        GeminiBackend(httpx.AsyncClient(), api_key=KEY, **kw)
    for word in words:
        assert word in str(caught.value), (word, str(caught.value))


def _openai_body(**kw: Any) -> dict[str, Any]:
    body = OpenAIBackend(httpx.AsyncClient(), **kw).request_body(request(), "prompt")
    return {k: v for k, v in body.items() if k in ("temperature", "reasoning_effort")}


@pytest.mark.parametrize(
    ("kw", "expected"),
    [
        ({"model": "qwen2.5-vl"}, {"temperature": 0.2}),
        ({"model": "qwen2.5-vl", "temperature": "omit"}, {}),
        ({"model": "o3"}, {}),
        ({"model": "o4-mini", "reasoning_effort": "low"}, {"reasoning_effort": "low"}),
        ({"model": "gpt-5-mini", "temperature": 1}, {"temperature": 1.0}),
        ({"model": "openai/gpt-5"}, {}),
        ({"model": "gpt-5-chat-latest"}, {"temperature": 0.2}),
        (
            {"model": "gpt-5.1", "reasoning_effort": "none", "temperature": 0.3},
            {"temperature": 0.3, "reasoning_effort": "none"},
        ),
    ],
)
def test_openai_temperature_and_reasoning_effort(kw: dict[str, Any], expected: dict[str, Any]) -> None:
    assert _openai_body(**kw) == expected


def test_openai_settings_the_model_does_not_take_are_refused() -> None:
    with pytest.raises(
        ValueError, match=r"o3 is an OpenAI reasoning model: it takes only temperature 1, got 0.2"
    ):
        OpenAIBackend(httpx.AsyncClient(), model="o3", temperature=0.2)
    with pytest.raises(
        ValueError, match=r"'extreme' is not one of the API's values: none, minimal, low, medium"
    ):
        OpenAIBackend(httpx.AsyncClient(), model="gpt-5", reasoning_effort="extreme")


def test_thinking_and_temperature_come_from_the_settings() -> None:
    async def bodies(server: FakeVlmServer, **env: Any) -> dict[str, Any]:
        settings = EditorSettings(VILTA_ZENOH=False, **env)
        async with httpx.AsyncClient() as client:
            await build_backend(settings, client).edit(request())
        return server.calls[-1].body

    with FakeVlmServer([gemini_ok(answer_text())]) as server:
        env = {"VILTA_EDITOR_BACKEND": "gemini", "GEMINI_API_KEY": KEY, "VILTA_GEMINI_URL": server.url}
        body = asyncio.run(
            bodies(server, **env, VILTA_VLM_MODEL="gemini-3-flash-preview", VILTA_VLM_THINKING_LEVEL="medium")
        )
        assert body["generationConfig"]["thinkingConfig"] == {"thinkingLevel": "medium"}
        assert "temperature" not in body["generationConfig"]
        body = asyncio.run(
            bodies(
                server,
                **env,
                VILTA_VLM_MODEL="gemini-2.5-pro",
                VILTA_VLM_THINKING_BUDGET="256",
                VILTA_VLM_TEMPERATURE="0.7",
            )
        )
        assert body["generationConfig"]["thinkingConfig"] == {"thinkingBudget": 256}
        assert body["generationConfig"]["temperature"] == 0.7
        with pytest.raises(ValueError, match="cannot turn thinking off"):
            asyncio.run(
                bodies(server, **env, VILTA_VLM_MODEL="gemini-2.5-pro", VILTA_VLM_THINKING_BUDGET="0")
            )
    with FakeVlmServer([openai_ok(answer_text())]) as server:
        env = {"VILTA_EDITOR_BACKEND": "openai", "VILTA_OPENAI_URL": server.url + "/v1"}
        body = asyncio.run(
            bodies(server, **env, VILTA_VLM_MODEL="o4-mini", VILTA_VLM_REASONING_EFFORT="high")
        )
        assert body["reasoning_effort"] == "high" and "temperature" not in body
        body = asyncio.run(bodies(server, **env, VILTA_VLM_MODEL="llava", VILTA_VLM_TEMPERATURE="omit"))
        assert "temperature" not in body and "reasoning_effort" not in body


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
