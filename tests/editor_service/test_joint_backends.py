"""Joint encounters through both HTTP VLM backends, over real HTTP against the stand-ins.

The stand-ins here read the response schema the way each real server does before it generates:
Gemini's ``generationConfig.responseSchema`` must be in its ``Schema`` subset (known fields only,
upper-case types, ``enum`` on strings), and OpenAI's strict ``json_schema`` must close every object
(``additionalProperties: false``) and require every property; a schema either refuses is a 400 with
that server's error body, as the server sends it. They then answer with an object that fits the
schema (:func:`~tests.editor_service.vlm_dialects.schema_answer`), optionally with one agent's
trajectory spoilt, and the answer is checked against the schema (``jsonschema``) before it is sent.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

import httpx
import jsonschema
import pytest

from editor_service.answer import answer_json_schema
from editor_service.backends.gemini import gemini_schema
from editor_service.pipeline import EditOutcome, fallback_final, run_edit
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
from tests.editor_service.test_joint_edit import co_agent, joint_request
from tests.editor_service.test_vlm_backends import FLAVOURS, GEMINI, OPENAI, Flavour
from tests.editor_service.vlm_dialects import llamacpp, ollama, schema_answer, schema_of, vllm

N = 8

# --- what the real servers refuse ---------------------------------------------------------------

GEMINI_SCHEMA_FIELDS = frozenset(
    {
        "type", "format", "title", "description", "nullable", "enum", "maxItems", "minItems", "properties",
        "required", "minProperties", "maxProperties", "minLength", "maxLength", "pattern", "example",
        "anyOf", "propertyOrdering", "default", "items", "minimum", "maximum",
    }
)  # fmt: skip
"""The fields of the Gemini API's ``Schema`` object; any other is "Unknown name"."""
GEMINI_TYPES = frozenset({"STRING", "NUMBER", "INTEGER", "BOOLEAN", "ARRAY", "OBJECT", "NULL"})


def gemini_schema_problem(schema: Any, where: str = "generation_config.response_schema") -> str | None:
    """Gemini's 400 message for ``schema``, or ``None`` when it takes it."""
    if not isinstance(schema, dict):
        return f"Invalid value at '{where}', expected a Schema object"
    for key in schema:
        if key not in GEMINI_SCHEMA_FIELDS:
            return f"Invalid JSON payload received. Unknown name \"{key}\" at '{where}': Cannot find field."
    kind = schema.get("type")
    if kind is not None and kind not in GEMINI_TYPES:
        return f"Invalid value at '{where}.type' (google.ai.generativelanguage.v1beta.Type), \"{kind}\""
    if "enum" in schema and kind != "STRING":
        return f"* GenerateContentRequest.{where}.enum: only allowed for STRING type"
    properties = schema.get("properties", {})
    for name in schema.get("required", []):
        if name not in properties:
            return f"* GenerateContentRequest.{where}.required[{name}]: property is not defined"
    if "propertyOrdering" in schema and sorted(schema["propertyOrdering"]) != sorted(properties):
        return f"* GenerateContentRequest.{where}.property_ordering: must name every property"
    for i, sub in enumerate(properties.values()):
        problem = gemini_schema_problem(sub, f"{where}.properties[{i}].value")
        if problem:
            return problem
    if kind == "ARRAY" and "items" not in schema:
        return f"* GenerateContentRequest.{where}.items: missing field."
    if "items" in schema:
        return gemini_schema_problem(schema["items"], f"{where}.items")
    return None


OPENAI_TYPES = frozenset({"string", "number", "boolean", "integer", "object", "array", "null"})


def openai_strict_problem(schema: Any, context: tuple[str, ...] = ()) -> str | None:
    """OpenAI's 400 message for a strict ``json_schema``, or ``None`` when it takes it."""
    if not isinstance(schema, dict):
        return f"In context={context}, schema must be a JSON Schema of 'type: \"object\"', got '{schema}'."
    kind = schema.get("type")
    if kind is None and "enum" not in schema and "anyOf" not in schema:
        return f"In context={context}, schema must have a 'type' key."
    if kind is not None and kind not in OPENAI_TYPES:
        return f"In context={context}, '{kind}' is not valid under any of the given schemas."
    if kind == "object":
        properties = schema.get("properties", {})
        if schema.get("additionalProperties") is not False:
            return f"In context={context}, 'additionalProperties' is required to be supplied and to be false."
        missing = [name for name in properties if name not in schema.get("required", [])]
        if missing:
            return (
                f"In context={context}, 'required' is required to be supplied and to be an array including "
                f"every key in properties. Missing '{missing[0]}'."
            )
        for name, sub in properties.items():
            problem = openai_strict_problem(sub, (*context, "properties", name))
            if problem:
                return problem
    if kind == "array":
        if "items" not in schema:
            return f"In context={context}, array schema missing items."
        return openai_strict_problem(schema["items"], (*context, "items"))
    return None


# --- the stand-ins ------------------------------------------------------------------------------

Spoil = Callable[[dict[str, Any]], None]
"""Changes an answer (a dict) before it is sent, e.g. one agent's waypoints made garbage."""


def r2_garbage(answer: dict[str, Any]) -> None:
    """R2's waypoints jump 10 km from frame to frame: numbers of the right shape, absurd geometry."""
    for entry in answer.get("co_agents", []):
        if entry["agent_id"] == "R2":
            entry["waypoints"] = [[1e4 * (-1) ** i, 0.0] for i in range(len(entry["waypoints"]))]


def r2_cuts_into_r1(answer: dict[str, Any]) -> None:
    """R2 (beside and behind R1, one lane right) speeds up and moves into R1's lane onto it."""
    for entry in answer.get("co_agents", []):
        if entry["agent_id"] == "R2":
            n = len(entry["waypoints"])
            entry["waypoints"] = [
                [round(0.6 * i, 3), round(4.0 * min(1.0, i / (n / 2)), 3)] for i in range(n)
            ]


def _answer_for(schema: dict[str, Any], spoil: list[Spoil]) -> str:
    answer = json.loads(schema_answer(schema))
    if spoil:
        spoil[0](answer)
        if len(spoil) > 1:
            spoil.pop(0)  # the next call (a repair) gets the next one; the last one repeats
    return json.dumps(answer)


def gemini_structured(*spoil: Spoil) -> Callable[[Call], Reply]:
    """Gemini ``generateContent``: refuses a ``responseSchema`` outside its subset, else answers it."""
    queue = list(spoil)

    def respond(call: Call) -> Reply:
        if not call.path.endswith(":generateContent"):
            return gemini_error(404, message=f"no route {call.path}")
        config = call.body.get("generationConfig", {})
        schema = config.get("responseSchema")
        if config.get("responseMimeType") != "application/json" or schema is None:
            return gemini_error(400, message="this stand-in answers responseSchema structured output only")
        problem = gemini_schema_problem(schema)
        if problem:
            return gemini_error(400, message=problem)
        text = _answer_for(schema, queue)
        jsonschema.validate(json.loads(text), _gemini_as_json_schema(schema))
        return gemini_ok(text)

    return respond


def _gemini_as_json_schema(schema: dict[str, Any]) -> dict[str, Any]:
    """A Gemini ``Schema`` as JSON Schema (lower-case types, objects closed), to check an answer."""
    out: dict[str, Any] = {}
    for key, value in schema.items():
        if key == "type":
            out[key] = value.lower()
            if value == "OBJECT":
                out["additionalProperties"] = False
        elif key == "properties":
            out[key] = {name: _gemini_as_json_schema(sub) for name, sub in value.items()}
        elif key == "items":
            out[key] = _gemini_as_json_schema(value)
        elif key != "propertyOrdering":
            out[key] = value
    return out


def openai_structured(*spoil: Spoil) -> Callable[[Call], Reply]:
    """OpenAI ``chat/completions``: refuses a strict ``json_schema`` it cannot enforce, else answers it."""
    queue = list(spoil)

    def respond(call: Call) -> Reply:
        if call.path != "/v1/chat/completions":
            return openai_error(404, message=f"no route {call.path}")
        schema = schema_of(call.body)
        if schema is None:
            return openai_error(400, message="this stand-in answers json_schema structured outputs only")
        fmt = call.body["response_format"]["json_schema"]
        if fmt.get("strict"):
            problem = openai_strict_problem(schema)
            if problem:
                return openai_error(
                    400, message=f"Invalid schema for response_format '{fmt['name']}': {problem}"
                )
        text = _answer_for(schema, queue)
        jsonschema.validate(json.loads(text), schema)
        return openai_ok(text)

    return respond


def structured(flavour: Flavour, *spoil: Spoil) -> Callable[[Call], Reply]:
    return gemini_structured(*spoil) if flavour is GEMINI else openai_structured(*spoil)


def edit_over_http(
    flavour: Flavour, responder: Callable[[Call], Reply], request: EditRequest
) -> tuple[EditOutcome, FakeVlmServer]:
    """``run_edit`` with the flavour's backend against a stand-in on loopback."""

    async def main(server: FakeVlmServer) -> EditOutcome:
        async with httpx.AsyncClient() as client:
            return await run_edit(request, flavour.make(client, server.url))

    with FakeVlmServer(responder) as server:
        outcome = asyncio.run(main(server))
    return outcome, server


def request_k2() -> EditRequest:
    return joint_request(co_agent("R2", horizon=N), horizon=N)


def sent_schema(flavour: Flavour, call: Call) -> dict[str, Any]:
    if flavour is GEMINI:
        return call.body["generationConfig"]["responseSchema"]
    return call.body["response_format"]["json_schema"]["schema"]


# --- the checks of the stand-ins themselves -----------------------------------------------------


def test_the_stand_ins_refuse_what_their_servers_refuse() -> None:
    joint = answer_json_schema(N, ["R2"])
    assert openai_strict_problem(joint) is None and gemini_schema_problem(gemini_schema(joint)) is None
    open_items = json.loads(json.dumps(joint))
    del open_items["properties"]["co_agents"]["items"]["additionalProperties"]
    assert openai_strict_problem(open_items) == (
        "In context=('properties', 'co_agents', 'items'), 'additionalProperties' is required to be "
        "supplied and to be false."
    )
    optional = json.loads(json.dumps(joint))
    optional["required"].remove("co_agents")
    assert "Missing 'co_agents'" in (openai_strict_problem(optional) or "")
    assert gemini_schema_problem(joint) == (  # the JSON schema as it is, unconverted
        'Invalid JSON payload received. Unknown name "additionalProperties" at '
        "'generation_config.response_schema': Cannot find field."
    )
    enum_on_number = gemini_schema(joint)
    enum_on_number["properties"]["co_agents"]["items"]["properties"]["agent_id"]["type"] = "NUMBER"
    assert "enum: only allowed for STRING" in (gemini_schema_problem(enum_on_number) or "")


@FLAVOURS
def test_a_schema_the_server_refuses_is_a_backend_error(
    flavour: Flavour, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stand-ins' refusals reach the editor: a broken joint schema would not pass unnoticed."""
    import editor_service.backends.gemini as gemini_module
    import editor_service.backends.openai_compat as openai_module

    def leaky(n: int, ids: Any = ()) -> dict[str, Any]:
        schema = answer_json_schema(n, ids)
        schema["properties"]["co_agents"]["items"]["additionalProperties"] = True
        schema["properties"]["co_agents"]["items"]["unevaluatedProperties"] = True
        return schema

    monkeypatch.setattr(gemini_module if flavour is GEMINI else openai_module, "answer_json_schema", leaky)
    outcome, _ = edit_over_http(flavour, structured(flavour), request_k2())
    response = outcome.response
    assert response.status == "fallback" and "HTTP 400" in response.reason
    assert (
        "unevaluatedProperties" if flavour is GEMINI else "'additionalProperties' is required"
    ) in response.reason
    assert [e.status for e in response.co_agents] == ["fallback"]


# --- joint edits over HTTP ----------------------------------------------------------------------


@FLAVOURS
def test_the_k2_schema_is_accepted_and_both_agents_are_edited(flavour: Flavour) -> None:
    request = request_k2()
    outcome, server = edit_over_http(flavour, structured(flavour), request)
    response = outcome.response
    assert len(server.calls) == 1  # accepted at once, no repair
    schema = sent_schema(flavour, server.calls[0])
    expected = answer_json_schema(N, ["R2"])
    assert schema == (gemini_schema(expected) if flavour is GEMINI else expected)
    assert schema["properties"]["co_agents"]["items"]["properties"]["agent_id"]["enum"] == ["R2"]
    assert (response.status, response.reason, response.joint_reason) == ("edited", None, None)
    [r2] = response.co_agents
    assert (r2.agent_id, r2.status, r2.reason) == ("R2", "edited", None)
    assert r2.t_edit.x == pytest.approx([8.0 + 0.4 * i for i in range(N)])  # the stand-in's R2, world frame
    assert response.backend == flavour.name


@FLAVOURS
def test_three_agents_get_a_k3_schema(flavour: Flavour) -> None:
    request = joint_request(co_agent("R2", horizon=N), co_agent("R3", x=-12.0, horizon=N), horizon=N)
    outcome, server = edit_over_http(flavour, structured(flavour), request)
    schema = sent_schema(flavour, server.calls[0])
    entries = schema["properties"]["co_agents"]
    assert (entries["minItems"], entries["maxItems"]) == (2, 2)
    assert entries["items"]["properties"]["agent_id"]["enum"] == ["R2", "R3"]
    assert [e.status for e in outcome.response.co_agents] == ["edited", "edited"]


@FLAVOURS
def test_garbage_for_r2_falls_back_r2_alone_after_a_repair(flavour: Flavour) -> None:
    request = request_k2()
    outcome, server = edit_over_http(flavour, structured(flavour, r2_garbage), request)
    response = outcome.response
    assert len(server.calls) == 2  # one repair call, naming R2's problem
    repair = json.dumps(server.calls[1].body)
    assert "Your previous answer was rejected" in repair and "R2: waypoint" in repair
    assert response.status == "edited" and response.reason is None
    [r2] = response.co_agents
    assert r2.status == "fallback" and r2.reason.startswith("invalid answer: R2: waypoint")
    assert "too far" in r2.reason or "longer than" in r2.reason
    assert r2.t_final == fallback_final(request.agent_view("R2"))


@FLAVOURS
def test_a_repair_that_fixes_r2_gives_both_agents_edited(flavour: Flavour) -> None:
    outcome, server = edit_over_http(
        flavour, structured(flavour, r2_garbage, lambda answer: None), request_k2()
    )
    assert len(server.calls) == 2
    assert outcome.response.status == "edited"
    assert [e.status for e in outcome.response.co_agents] == ["edited"]


@FLAVOURS
def test_a_colliding_joint_plan_over_http_is_fixed_with_a_reason(flavour: Flavour) -> None:
    request = joint_request()  # 40 frames: R2 beside the ego, 12 m behind R1 and one lane right
    outcome, _ = edit_over_http(flavour, structured(flavour, r2_cuts_into_r1), request)
    response = outcome.response
    [r2] = response.co_agents
    assert response.status == "edited"
    assert r2.status == "fallback" and r2.reason.startswith("joint check: R1 and R2 in contact from frame")
    assert response.joint_reason.startswith("joint check: R2 fell back for R1 and R2 in contact")


@pytest.mark.parametrize(
    "responder",
    [vllm("qwen-vl"), ollama(("qwen-vl",)), llamacpp()],
    ids=["vllm", "ollama", "llama.cpp"],
)
def test_the_local_servers_answer_the_k2_schema(responder: Callable[[Call], Reply]) -> None:
    outcome, server = edit_over_http(OPENAI, responder, request_k2())
    assert len(server.calls) == 1
    assert outcome.response.status == "edited"
    assert [e.status for e in outcome.response.co_agents] == ["edited"]


@FLAVOURS
def test_a_single_agent_request_sends_the_single_agent_schema(flavour: Flavour) -> None:
    request = make_request("same_ahead", horizon=N)
    outcome, server = edit_over_http(flavour, structured(flavour), request)
    expected = answer_json_schema(N)
    assert sent_schema(flavour, server.calls[0]) == (
        gemini_schema(expected) if flavour is GEMINI else expected
    )
    assert outcome.response.status == "edited" and outcome.response.co_agents == []


@FLAVOURS
def test_no_usable_agent_after_the_repair_is_a_backend_error(flavour: Flavour) -> None:
    def everyone_garbage(answer: dict[str, Any]) -> None:
        answer["waypoints"] = [[0.0, 1e4 * i] for i in range(len(answer["waypoints"]))]
        r2_garbage(answer)

    outcome, server = edit_over_http(flavour, structured(flavour, everyone_garbage), request_k2())
    response = outcome.response
    assert len(server.calls) == 2
    assert response.status == "fallback" and response.reason.startswith(
        "backend: invalid answer after one repair attempt: R1: waypoint 7 is 70000.0 m from the agent"
    )
    assert [(e.status, e.reason) for e in response.co_agents] == [("fallback", response.reason)]
