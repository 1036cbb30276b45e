"""Stand-ins for the local OpenAI-compatible VLM servers, each answering as that server does.

Each is a responder for :class:`~tests.editor_service.fake_vlm.FakeVlmServer`: it reads the request
the way the real server reads it (path, model, image content part, ``response_format``), refuses
what that server refuses with that server's error body, and otherwise answers with a JSON object
that fits the requested schema (the waypoint count from its ``minItems``), in that server's reply
shape::

    with FakeVlmServer(vllm("Qwen/Qwen2.5-VL-7B-Instruct")) as server:
        ...  # VILTA_OPENAI_URL=server.url + "/v1"

- **vLLM** (``vllm serve``): structured outputs from ``response_format`` ``json_schema`` (its
  ``json_schema.schema``); an unknown model is a 404 ``NotFoundError``; errors as vLLM before 0.10
  sends them (a flat ``{"object": "error", "message": ...}``) or, ``flat_errors=False``, nested.
- **Ollama** (``/v1`` compatibility, 0.5 and later): ``json_schema`` becomes its ``format``; a model
  not pulled is a 404 ``model "..." not found, try pulling it first``.
- **llama.cpp** (``llama-server``): ``json_schema``'s schema becomes a grammar; without ``--mmproj``
  an image is a 500 ``image input is not supported``; its replies carry ``timings``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from tests.editor_service.fake_vlm import Call, Reply

Responder = Callable[[Call], Reply]
CHAT_PATH = "/v1/chat/completions"
IMAGE_TOKENS = 258
"""Prompt tokens an image counts for in these stand-ins (any fixed number would do)."""


def schema_of(body: dict[str, Any]) -> dict[str, Any] | None:
    """The JSON schema of ``response_format`` ``json_schema``, as vLLM, Ollama and llama.cpp read it."""
    response_format = body.get("response_format") or {}
    if response_format.get("type") != "json_schema":
        return None
    return (response_format.get("json_schema") or {}).get("schema")


def has_image(body: dict[str, Any]) -> bool:
    return any(
        isinstance(part, dict)
        and part.get("type") == "image_url"
        and str(part.get("image_url", {}).get("url", "")).startswith("data:image/png;base64,")
        for message in body.get("messages", [])
        for part in (message.get("content") if isinstance(message.get("content"), list) else [])
    )


def schema_answer(schema: dict[str, Any]) -> str:
    """A JSON object that fits the editor's answer schema: the agent brakes to a stop ahead of itself;
    where the schema asks for ``co_agents`` (a joint encounter), each co-agent named in its ``agent_id``
    enum keeps going at a steady 6 m/s (0.4 m per frame at 15 fps) with its own waypoint count."""
    n = schema["properties"]["waypoints"]["minItems"]
    waypoints = [[round(0.35 * i - 0.004 * i * i, 3), 0.0] for i in range(n)]
    answer: dict[str, Any] = {
        "risk_level": "High",
        "risk_category": "sudden_brake",
        "is_intersection": False,
        "analysis": "The car ahead brakes hard in the ego's lane.",
        "waypoints": waypoints,
    }
    co_agents = schema["properties"].get("co_agents")
    if co_agents is not None:
        item = co_agents["items"]["properties"]
        count = item["waypoints"]["minItems"]
        answer["co_agents"] = [
            {"agent_id": agent_id, "waypoints": [[round(0.4 * i, 3), 0.0] for i in range(count)]}
            for agent_id in item["agent_id"]["enum"][: co_agents["minItems"]]
        ]
    return json.dumps(answer)


def _usage(body: dict[str, Any], answer: str) -> dict[str, int]:
    prompt = len(json.dumps(body.get("messages", []))) // 40 + IMAGE_TOKENS
    completion = len(answer) // 4
    return {"prompt_tokens": prompt, "completion_tokens": completion, "total_tokens": prompt + completion}


def _checked(call: Call, models: tuple[str, ...] | None) -> tuple[dict[str, Any], str | None]:
    """The body, and the problem every one of these servers has with it first (or ``None``)."""
    body = call.body if isinstance(call.body, dict) else {}
    if call.path != CHAT_PATH:
        return body, f"no route {call.path}"
    if models is not None and body.get("model") not in models:
        return body, "model"
    return body, None


def vllm(served_model: str, *, flat_errors: bool = True) -> Responder:
    """``vllm serve <served_model>`` (or ``--served-model-name``)."""

    def error(code: int, kind: str, message: str) -> Reply:
        fields = {"message": message, "type": kind, "param": None, "code": code}
        return Reply(status=code, body={"object": "error", **fields} if flat_errors else {"error": fields})

    def respond(call: Call) -> Reply:
        body, problem = _checked(call, (served_model,))
        if problem == "model":
            return error(404, "NotFoundError", f"The model `{body.get('model')}` does not exist.")
        if problem:
            return error(404, "NotFoundError", problem)
        schema = schema_of(body)
        if schema is None:
            return error(400, "BadRequestError", "this stand-in answers json_schema structured outputs only")
        answer = schema_answer(schema)
        return Reply(
            body={
                "id": "chatcmpl-5c0ffee",
                "object": "chat.completion",
                "created": int(time.time()),
                "model": served_model,
                "choices": [
                    {
                        "index": 0,
                        "message": {
                            "role": "assistant",
                            "reasoning_content": None,
                            "content": answer,
                            "tool_calls": [],
                        },
                        "logprobs": None,
                        "finish_reason": "stop",
                        "stop_reason": None,
                    }
                ],
                "usage": _usage(body, answer) | {"prompt_tokens_details": None},
                "prompt_logprobs": None,
            }
        )

    return respond


def ollama(pulled: tuple[str, ...]) -> Responder:
    """``ollama serve`` with ``pulled`` models (``ollama pull qwen2.5vl:7b``), on its ``/v1`` API."""

    def error(code: int, message: str) -> Reply:
        return Reply(
            status=code,
            body={"error": {"message": message, "type": "api_error", "param": None, "code": None}},
        )

    def respond(call: Call) -> Reply:
        body, problem = _checked(call, pulled)
        if problem == "model":
            return error(404, f'model "{body.get("model")}" not found, try pulling it first')
        if problem:
            return error(404, "404 page not found")
        schema = schema_of(body)
        answer = schema_answer(schema) if schema else "Sure! Here is the trajectory you asked for."
        return Reply(
            body={
                "id": "chatcmpl-42",
                "object": "chat.completion",
                "created": int(time.time()),
                "model": body["model"],
                "system_fingerprint": "fp_ollama",
                "choices": [
                    {"index": 0, "message": {"role": "assistant", "content": answer}, "finish_reason": "stop"}
                ],
                "usage": _usage(body, answer),
            }
        )

    return respond


def llamacpp(*, mmproj: bool = True) -> Responder:
    """``llama-server -m model.gguf`` with (``mmproj``) or without ``--mmproj`` (the vision projector).

    It serves one model whatever the request names, as llama-server does."""

    def error(code: int, kind: str, message: str) -> Reply:
        return Reply(status=code, body={"error": {"code": code, "message": message, "type": kind}})

    def respond(call: Call) -> Reply:
        body, problem = _checked(call, None)
        if problem:
            return error(404, "not_found_error", "File Not Found")
        if has_image(body) and not mmproj:
            return error(
                500,
                "server_error",
                "image input is not supported - hint: if this is unexpected, you may need to provide "
                "the mmproj",
            )
        response_format = body.get("response_format") or {}
        schema = schema_of(body)
        if response_format and schema is None:
            return error(
                400, "invalid_request_error", "response_format type must be one of json_object, json_schema"
            )
        answer = schema_answer(schema) if schema else "{}"
        usage = _usage(body, answer)
        return Reply(
            body={
                "choices": [
                    {"finish_reason": "stop", "index": 0, "message": {"role": "assistant", "content": answer}}
                ],
                "created": int(time.time()),
                "model": body.get("model", "gpt-3.5-turbo"),
                "system_fingerprint": "b6000-0123abcd",
                "object": "chat.completion",
                "usage": usage,
                "id": "chatcmpl-llama",
                "timings": {
                    "prompt_n": usage["prompt_tokens"],
                    "prompt_ms": 812.5,
                    "predicted_n": usage["completion_tokens"],
                    "predicted_ms": 2210.0,
                },
            }
        )

    return respond
