"""What the VLM backends (gemini, openai) send: golden request bodies, thinking and temperature per
model family, the prompt, and the answer parser. How they handle answers, usage and errors is
tests/editor_service/test_vlm_backends.py."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import httpx
import pytest

from editor_service.answer import AnswerError, answer_json_schema
from editor_service.backends import build_backend, make_backend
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
    gemini_ok,
    openai_ok,
)
from tests.editor_service.test_backends import make_request
from tests.editor_service.test_vlm_backends import KEY, N, answer_dict, answer_text, request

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
