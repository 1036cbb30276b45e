"""Joint encounters on the editor side: the co-agent answer, its schema, per-agent validation."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from editor_service.answer import (
    AnswerError,
    CoAgentAnswer,
    VlmAnswer,
    answer_json_schema,
    validate_co_agents,
)
from editor_service.parse import parse_answer
from proto.edit import CoAgent, EditRequest, VehicleSpec
from tests.editor_service.test_backends import FPS, _constant_velocity, _line, make_request

N = 40

SINGLE_AGENT_SCHEMA_4 = json.loads(
    """{"description": "One answer: the scene analysis and N waypoints relative to the risky agent's current
position.", "properties": {"risk_level": {"description": "How dangerous the edited scene is", "enum":
["High", "Medium", "Low"], "title": "Risk Level", "type": "string"}, "risk_category": {"description":
"The hazardous maneuver performed, e.g. 'sudden_brake'", "title": "Risk Category", "type": "string"},
"is_intersection": {"description": "Whether the ego vehicle is at an intersection", "title": "Is
Intersection", "type": "boolean"}, "analysis": {"description": "One paragraph of reasoning about the
scene and the edit", "title": "Analysis", "type": "string"}, "waypoints": {"description": "N
[relative_x, relative_y] pairs in metres (world frame: x east, y north), relative to the risky agent's
current position, one per frame at the simulation fps; the first is [0.0, 0.0]; three decimals",
"items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}, "title":
"Waypoints", "type": "array", "minItems": 4, "maxItems": 4}}, "required": ["risk_level",
"risk_category", "is_intersection", "analysis", "waypoints"], "title": "VlmAnswer", "type": "object",
"additionalProperties": false}""".replace("\n", " ")
)
"""``answer_json_schema(4)`` as it was before joint encounters existed (printed from that code)."""


def co_agent(
    agent_id: str = "R2",
    *,
    x: float = 8.0,
    y: float = -6.0,
    heading: float = 0.0,
    speed: float = 6.0,
    maneuver: str = "cut_in_left",
    relative_mode: str = "adjacent_right",
    horizon: int = N,
) -> CoAgent:
    """A co-agent on the synthetic road of :func:`make_request` (default: the kerb lane, beside the ego)."""
    return CoAgent(
        agent_id=agent_id,
        maneuver=maneuver,
        relative_mode=relative_mode,
        state={"x": x, "y": y, "heading": heading, "speed": speed},
        past={
            "fps": FPS,
            "x": [x - 2 * speed * math.cos(heading) / FPS, x - speed * math.cos(heading) / FPS, x],
            "y": [y - 2 * speed * math.sin(heading) / FPS, y - speed * math.sin(heading) / FPS, y],
        },
        candidate_lanes=[_line(x, x + 300.0, -6.0), _line(x, x + 300.0, -2.0)],
        t_base=_constant_velocity(x, y, heading, speed, horizon),
    )


def joint_request(*co_agents: CoAgent, horizon: int = N) -> EditRequest:
    """R1 brakes ahead of the ego (same_ahead at x = 20, lane y = -2) with the given co-agents."""
    base = make_request("same_ahead", "sudden_brake", horizon=horizon)
    return base.model_copy(update={"co_agents": list(co_agents or [co_agent(horizon=horizon)])})


def straight(n: int, step: float = 0.4) -> list[list[float]]:
    return [[step * k, 0.0] for k in range(n)]


def answer(waypoints: list[list[float]], co_agents: list[dict] | None = None) -> VlmAnswer:
    return VlmAnswer.model_validate(
        {
            "risk_level": "High",
            "risk_category": "sudden_brake+cut_in_left",
            "is_intersection": False,
            "analysis": "A joint test answer.",
            "waypoints": waypoints,
            **({"co_agents": co_agents} if co_agents is not None else {}),
        }
    )


# --- the schema ------------------------------------------------------------------------------------


def test_without_co_agents_the_schema_is_the_single_agent_one() -> None:
    assert answer_json_schema(4) == SINGLE_AGENT_SCHEMA_4
    assert answer_json_schema(4, ()) == SINGLE_AGENT_SCHEMA_4
    assert answer_json_schema(4, []) == SINGLE_AGENT_SCHEMA_4


def test_with_co_agents_the_schema_requires_one_entry_per_id() -> None:
    schema = answer_json_schema(N, ("R2", "R3"))
    assert list(schema["properties"]) == [*SINGLE_AGENT_SCHEMA_4["properties"], "co_agents"]
    assert schema["required"] == list(schema["properties"])
    assert schema["additionalProperties"] is False
    entries = schema["properties"]["co_agents"]
    assert (entries["type"], entries["minItems"], entries["maxItems"]) == ("array", 2, 2)
    item = entries["items"]
    assert item["required"] == ["agent_id", "waypoints"] and item["additionalProperties"] is False
    assert list(item["properties"]) == ["agent_id", "waypoints"]
    assert item["properties"]["agent_id"]["enum"] == ["R2", "R3"]
    waypoints = item["properties"]["waypoints"]
    assert (waypoints["minItems"], waypoints["maxItems"]) == (N, N)
    assert waypoints["items"] == schema["properties"]["waypoints"]["items"]
    assert "$ref" not in json.dumps(schema) and "$defs" not in schema
    # the rest is the single-agent schema, unchanged
    single = answer_json_schema(N)
    assert {k: v for k, v in schema["properties"].items() if k != "co_agents"} == single["properties"]
    with pytest.raises(ValueError, match="distinct"):
        answer_json_schema(N, ("R2", "R2"))


# --- the answer model ------------------------------------------------------------------------------


def test_a_single_agent_answer_dumps_the_papers_five_fields() -> None:
    single = answer(straight(4))
    assert list(single.model_dump()) == [
        "risk_level",
        "risk_category",
        "is_intersection",
        "analysis",
        "waypoints",
    ]
    joint = answer(straight(4), [{"agent_id": "R2", "waypoints": straight(4)}])
    assert joint.model_dump()["co_agents"] == [{"agent_id": "R2", "waypoints": straight(4)}]
    assert VlmAnswer.model_validate_json(joint.model_dump_json()) == joint


def test_a_malformed_co_agent_entry_does_not_spoil_the_answer() -> None:
    parsed = answer(
        straight(4),
        [
            {"agent_id": "R2", "waypoints": [["north", 1.0]]},
            {"waypoints": straight(4)},
            "R4",
            {"agent_id": "R5"},
        ],
    )
    assert parsed.waypoints == straight(4)
    r2, nameless, text, r5 = parsed.co_agents
    assert r2.agent_id == "R2" and "waypoints" in (r2.problem or "")
    assert nameless.agent_id == "entry 1" and "agent_id" in (nameless.problem or "")
    assert text.agent_id == "entry 2" and text.problem
    assert r5 == CoAgentAnswer(agent_id="R5", waypoints=[])  # read, but empty: validation rejects it
    assert answer(straight(4), "R2").co_agents[0].problem == "co_agents is not a list: R2"  # type: ignore[arg-type]


def test_parsing_a_single_agent_answer_needs_no_co_agents() -> None:
    text = json.dumps(answer(straight(4)).model_dump())
    assert parse_answer(text) == answer(straight(4))
    joint = json.dumps(answer(straight(4), [{"agent_id": "R2", "waypoints": straight(4)}]).model_dump())
    assert parse_answer(joint).co_agents == [CoAgentAnswer(agent_id="R2", waypoints=straight(4))]


# --- per-agent validation --------------------------------------------------------------------------


def test_each_co_agent_is_validated_in_its_own_frame() -> None:
    request = joint_request(co_agent("R2"), co_agent("R3", x=-10.0))
    results = validate_co_agents(
        answer(
            straight(N),
            [{"agent_id": "R3", "waypoints": straight(N, 0.3)}, {"agent_id": "R2", "waypoints": straight(N)}],
        ),
        request,
    )
    assert list(results) == ["R2", "R3"]
    np.testing.assert_allclose(results["R2"], np.array(straight(N)) + np.array([8.0, -6.0]))
    np.testing.assert_allclose(results["R3"], np.array(straight(N, 0.3)) + np.array([-10.0, -6.0]))


def test_each_co_agent_fails_alone_with_its_reason() -> None:
    request = joint_request(co_agent("R2"), co_agent("R3", x=-10.0))
    far = straight(N, step=5.0)  # 195 m in 40 frames: absurd
    results = validate_co_agents(answer(straight(N), [{"agent_id": "R2", "waypoints": far}]), request)
    assert isinstance(results["R2"], AnswerError)
    assert str(results["R2"]).startswith("R2: ") and "too far" in str(results["R2"])
    assert isinstance(results["R3"], AnswerError)
    assert "no co_agents entry with agent_id 'R3'" in str(results["R3"])


@pytest.mark.parametrize(
    ("entries", "reason"),
    [
        (
            [],
            r"R2: the answer has no co_agents entry with agent_id 'R2' "
            r"\(expected one per co-agent: \['R2'\]\)",
        ),
        (
            [{"agent_id": "R9", "waypoints": straight(N)}],
            r"no co_agents entry .*; it has entries for \['R9'\]",
        ),
        (
            [{"agent_id": "R2", "waypoints": straight(N)}] * 2,
            r"R2: the answer has 2 co_agents entries for it",
        ),
        ([{"agent_id": "R2", "waypoints": [["a", "b"]]}], r"R2: its entry is malformed: waypoints"),
        (
            [{"agent_id": "R2", "waypoints": straight(N - 1)}],
            r"R2: expected 40 waypoints \(the horizon\), got 39",
        ),
        ([{"agent_id": "R2", "waypoints": [[math.nan, 0.0]] * N}], r"R2: waypoint 0 is non-finite"),
    ],
)
def test_every_kind_of_bad_entry_is_named(entries: list[dict], reason: str) -> None:
    result = validate_co_agents(answer(straight(N), entries), joint_request())["R2"]
    assert isinstance(result, AnswerError)
    assert re.search(reason, str(result)), str(result)


def test_a_co_agent_is_judged_by_its_own_spec() -> None:
    slow = co_agent("R2").model_copy(update={"spec": VehicleSpec(max_speed=5.0)})
    request = joint_request(slow)
    # 5 m/s over 39 frames at 15 fps = 13 m, + 30 m = 43 m; 1.2 m steps reach 46.8 m
    results = validate_co_agents(
        answer(straight(N), [{"agent_id": "R2", "waypoints": straight(N, 1.2)}]), request
    )
    assert isinstance(results["R2"], AnswerError) and "too far: more than 43.0 m" in str(results["R2"])


def test_no_co_agents_no_results() -> None:
    assert validate_co_agents(answer(straight(N)), make_request("same_ahead")) == {}
