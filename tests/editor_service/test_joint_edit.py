"""Joint encounters on the editor side: the co-agent answer, its schema, per-agent validation."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import math
import re

import cv2
import httpx
import numpy as np
import pytest

from editor_service.answer import (
    AnswerError,
    CoAgentAnswer,
    VlmAnswer,
    answer_json_schema,
    answer_problems,
    merge_answers,
    validate_co_agents,
)
from editor_service.app import create_app
from editor_service.backends import BackendError
from editor_service.joint import CONTACT_MARGIN_M, traffic_footprints
from editor_service.parse import parse_answer
from editor_service.pipeline import EditOutcome, fallback_final, run_edit
from editor_service.settings import EditorSettings
from proto.edit import CoAgent, EditRequest, EditResponse, Trajectory, VehicleSpec, VehicleState
from proto.threat_measure import Footprints, footprint_gap
from tests.editor_service.server import serve
from tests.editor_service.test_backends import FPS, _constant_velocity, _line, make_request

N = 40
TEST_PNG = base64.b64encode(cv2.imencode(".png", np.full((64, 64, 3), 128, np.uint8))[1].tobytes()).decode()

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
    maneuver: str = "cut_in_right",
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
    chosen = list(co_agents or [co_agent(horizon=horizon)])
    return EditRequest.model_validate({**base.model_dump(), "co_agents": [co.model_dump() for co in chosen]})


def straight(n: int, step: float = 0.4) -> list[list[float]]:
    return [[step * k, 0.0] for k in range(n)]


def answer(waypoints: list[list[float]], co_agents: list[dict] | None = None) -> VlmAnswer:
    return VlmAnswer.model_validate(
        {
            "risk_level": "High",
            "risk_category": "sudden_brake+cut_in_right",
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


# --- the pipeline ----------------------------------------------------------------------------------


class Canned:
    """A backend that answers what it is told to (or raises it)."""

    name = "canned"
    can_generate = True

    def __init__(self, reply: VlmAnswer | BaseException) -> None:
        self.reply = reply

    async def edit(self, request: EditRequest) -> VlmAnswer:
        if isinstance(self.reply, BaseException):
            raise self.reply
        return self.reply


def edit(request: EditRequest, reply: VlmAnswer | BaseException) -> EditOutcome:
    return asyncio.run(run_edit(request, Canned(reply)))


BRAKE = [[0.4 * k - 0.005 * k * k, 0.0] for k in range(N)]  # R1 slows from 6 m/s
KEEP_LANE = straight(N)  # R2 keeps the kerb lane at 6 m/s


def cut_in(n: int = N, step: float = 0.6, lateral: float = 4.0) -> list[list[float]]:
    """R2 speeds up and moves one lane left (+y) over the first half of the horizon."""
    return [[step * k, lateral * min(1.0, k / (n / 2))] for k in range(n)]


def min_gap(a: Trajectory, state_a, b: Trajectory, state_b) -> float:
    """The smallest body-to-body gap of two T_finals, recomputed here from their positions."""
    fa = Footprints.of(a.xy(), a.heading, state_a.length, state_a.width)
    fb = Footprints.of(b.xy(), b.heading, state_b.length, state_b.width)
    return float(footprint_gap(fa, fb).min())


def without_joint_fields(response) -> dict:
    return response.model_dump(exclude={"timings_ms", "co_agents", "joint_reason"})


def test_both_agents_edited() -> None:
    request = joint_request()
    outcome = edit(request, answer(BRAKE, [{"agent_id": "R2", "waypoints": KEEP_LANE}]))
    response = outcome.response
    assert (response.status, response.reason, response.joint_reason) == ("edited", None, None)
    [r2] = response.co_agents
    assert (r2.agent_id, r2.status, r2.reason, r2.maneuver) == ("R2", "edited", None, "cut_in_right")
    np.testing.assert_allclose(r2.t_edit.xy(), np.array(KEEP_LANE) + np.array([8.0, -6.0]))
    assert len(r2.t_final) == N and r2.t_final.speed is not None and r2.t_final.x[0] == pytest.approx(8.0)
    assert set(outcome.co_agent_stages) == {"R2"}
    # R1 is edited exactly as the single-agent request is
    single = edit(make_request("same_ahead", "sudden_brake"), answer(BRAKE)).response
    assert without_joint_fields(response) == without_joint_fields(single)
    assert single.co_agents == [] and single.joint_reason is None
    assert {"backend", "postprocess", "co_agents", "total"} <= set(response.timings_ms)


def test_a_co_agent_is_post_processed_like_a_single_agent_edit() -> None:
    request = joint_request()
    swerve = cut_in(step=0.3, lateral=-1.0)  # slower, towards the kerb: clear of R1
    joint = edit(request, answer(BRAKE, [{"agent_id": "R2", "waypoints": swerve}])).response
    alone = edit(request.agent_view("R2"), answer(swerve)).response
    [r2] = joint.co_agents
    assert r2.status == "edited" and alone.status == "edited"
    assert r2.t_final == alone.t_final and r2.t_edit == alone.t_edit


def test_garbage_for_r2_falls_back_r2_alone() -> None:
    request = joint_request()
    garbage = [[1e4 * (-1) ** k, 0.0] for k in range(N)]
    response = edit(request, answer(BRAKE, [{"agent_id": "R2", "waypoints": garbage}])).response
    assert response.status == "edited"
    [r2] = response.co_agents
    assert r2.status == "fallback" and r2.t_edit is None
    assert r2.reason.startswith("invalid answer: R2: waypoint") and "too far" in r2.reason
    assert r2.t_final == fallback_final(request.agent_view("R2"))


def test_garbage_for_r1_falls_back_r1_alone() -> None:
    request = joint_request()
    response = edit(request, answer(straight(N - 3), [{"agent_id": "R2", "waypoints": KEEP_LANE}])).response
    assert response.status == "fallback" and "expected 40 waypoints" in response.reason
    assert response.t_final == fallback_final(request)
    assert [e.status for e in response.co_agents] == ["edited"]


def test_an_unreadable_co_agent_entry_falls_back_that_agent_alone() -> None:
    request = joint_request(co_agent("R2"), co_agent("R3", x=-10.0))
    reply = answer(
        BRAKE,
        [{"agent_id": "R2", "waypoints": [["left", "fast"]] * N}, {"agent_id": "R3", "waypoints": KEEP_LANE}],
    )
    response = edit(request, reply).response
    r2, r3 = response.co_agents
    assert r2.status == "fallback" and r2.reason.startswith(
        "invalid answer: R2: its entry is malformed: waypoints"
    )
    assert (response.status, r3.status) == ("edited", "edited")


def test_a_backend_failure_falls_back_every_agent() -> None:
    request = joint_request(co_agent("R2"), co_agent("R3", x=-10.0))
    response = edit(request, BackendError("quota exhausted")).response
    assert response.status == "fallback" and response.reason == "backend: quota exhausted"
    assert [(e.agent_id, e.status, e.reason) for e in response.co_agents] == [
        ("R2", "fallback", "backend: quota exhausted"),
        ("R3", "fallback", "backend: quota exhausted"),
    ]
    for e in response.co_agents:
        assert e.t_final == fallback_final(request.agent_view(e.agent_id))


def test_an_answer_without_co_agents_falls_back_the_co_agents() -> None:
    response = edit(joint_request(), answer(BRAKE)).response
    assert response.status == "edited"
    assert response.co_agents[0].status == "fallback"
    assert "no co_agents entry with agent_id 'R2'" in response.co_agents[0].reason


# --- the joint check -------------------------------------------------------------------------------


def test_a_co_agent_cutting_into_the_braking_r1_falls_back() -> None:
    request = joint_request()
    # R2 accelerates to 9 m/s and moves into R1's lane while R1 brakes: it runs into R1
    reply = answer(BRAKE, [{"agent_id": "R2", "waypoints": cut_in()}])
    alone = edit(request.agent_view("R2"), answer(cut_in())).response
    r1 = edit(make_request("same_ahead", "sudden_brake"), answer(BRAKE)).response
    assert min_gap(r1.t_final, request.risky, alone.t_final, request.co_agents[0].state) <= CONTACT_MARGIN_M

    with_log = logging.getLogger("editor_service.joint")
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    with_log.addHandler(handler)
    try:
        response = edit(request, reply).response
    finally:
        with_log.removeHandler(handler)
    [r2] = response.co_agents
    assert response.status == "edited" and response.t_final == r1.t_final  # R1 keeps its edit
    assert r2.status == "fallback" and r2.reason.startswith("joint check: R1 and R2 in contact from frame ")
    assert r2.t_final == fallback_final(request.agent_view("R2"))
    assert re.fullmatch(
        r"joint check: R2 fell back for R1 and R2 in contact from frame \d+ \(t = \+\d\.\d\d s\), "
        r"gap \d\.\d\d m <= 0\.2 m; no contact remains",
        response.joint_reason,
    ), response.joint_reason
    assert min_gap(response.t_final, request.risky, r2.t_final, request.co_agents[0].state) > CONTACT_MARGIN_M
    assert [r.getMessage() for r in records] == [f"{request.request_id}: {response.joint_reason}"]


def test_when_the_bases_collide_too_every_agent_falls_back_and_the_contact_is_named() -> None:
    # R2 behind R1 in R1's lane, its T_base 10 m/s: it drives into R1 whatever either does
    fast = co_agent(
        "R2", x=10.0, y=-2.0, speed=10.0, maneuver="aggressive_overtake", relative_mode="same_ahead"
    )
    request = joint_request(fast)
    reply = answer(BRAKE, [{"agent_id": "R2", "waypoints": straight(N, 10.0 / FPS)}])
    response = edit(request, reply).response
    [r2] = response.co_agents
    assert (response.status, r2.status) == ("fallback", "fallback")
    assert response.reason.startswith("joint check: R1 and R2 in contact")
    assert r2.reason.startswith("joint check: R1 and R2 in contact")
    assert response.t_final == fallback_final(request) and response.t_edit is None
    assert response.joint_reason.startswith("joint check: R2 fell back for R1 and R2 in contact from frame ")
    assert "; R1 fell back for R1 and R2 in contact" in response.joint_reason
    assert "; still in contact: R1 and R2 in contact from frame" in response.joint_reason
    # no edited T_final is in contact with another adversary's
    assert all(e.status == "fallback" for e in [response, *response.co_agents])


def test_two_co_agents_in_contact_the_later_one_falls_back() -> None:
    # R2 and R3 both in the kerb lane; R3 (behind) speeds into R2, R1 is clear of both
    request = joint_request(co_agent("R2", x=0.0), co_agent("R3", x=-12.0))
    reply = answer(
        BRAKE,
        [
            {"agent_id": "R2", "waypoints": straight(N, 0.3)},
            {"agent_id": "R3", "waypoints": straight(N, 0.7)},
        ],
    )
    response = edit(request, reply).response
    r2, r3 = response.co_agents
    assert (response.status, r2.status, r3.status) == ("edited", "edited", "fallback")
    assert r3.reason.startswith("joint check: R2 and R3 in contact from frame")
    assert response.joint_reason.endswith("no contact remains")


def test_a_co_agent_driving_into_traffic_falls_back() -> None:
    # a car stands in the kerb lane 25 m ahead of R2; R2's edit drives into it, its T_base stops short
    standing = VehicleState(x=35.0, y=-6.0, heading=0.0, speed=0.0)
    request = joint_request(co_agent("R2", speed=4.0)).model_copy(update={"nearby": [standing]})
    request = request.model_copy(
        update={
            "co_agents": [
                co_agent("R2", speed=4.0).model_copy(
                    update={
                        "t_base": _constant_velocity(8.0, -6.0, 0.0, 4.0, N).model_copy(
                            update={"x": list(np.minimum(8.0 + 4.0 * np.arange(N) / FPS, 25.0))}
                        )
                    }
                )
            ]
        }
    )
    reply = answer(BRAKE, [{"agent_id": "R2", "waypoints": straight(N, 0.8)}])
    response = edit(request, reply).response
    [r2] = response.co_agents
    assert r2.status == "fallback" and r2.reason.startswith(
        "joint check: R2 and traffic 0 in contact from frame"
    )
    assert response.status == "edited"
    assert response.joint_reason.endswith("no contact remains")


def test_traffic_at_a_risky_agents_place_is_that_agent() -> None:
    request = joint_request()
    itself = [request.co_agents[0].state, request.risky]  # the actor lists the agents among nearby cars
    request = request.model_copy(update={"nearby": itself})
    assert traffic_footprints(request) == {}
    response = edit(request, answer(BRAKE, [{"agent_id": "R2", "waypoints": KEEP_LANE}])).response
    assert response.co_agents[0].status == "edited" and response.joint_reason is None


def test_r1_against_traffic_is_named_but_not_changed() -> None:
    # a car standing in R1's lane 8 m ahead of it: R1's edit (and T_base) run into it
    request = joint_request().model_copy(
        update={"nearby": [VehicleState(x=28.0, y=-2.0, heading=0.0, speed=0.0)]}
    )
    response = edit(request, answer(BRAKE, [{"agent_id": "R2", "waypoints": KEEP_LANE}])).response
    assert response.status == "edited" and response.co_agents[0].status == "edited"
    assert response.joint_reason.startswith(
        "joint check: still in contact: R1 and traffic 0 in contact from frame"
    )


# --- merging an answer and its repair --------------------------------------------------------------


def test_merging_an_answer_and_its_repair_keeps_each_agents_usable_trajectory() -> None:
    request = joint_request()
    good_r2 = [{"agent_id": "R2", "waypoints": KEEP_LANE}]
    bad_r2 = [{"agent_id": "R2", "waypoints": straight(N, 9.0)}]
    first = answer(straight(N - 1), good_r2)  # R1 short, R2 fine
    second = answer(BRAKE, bad_r2)  # R1 fine, R2 absurd
    assert set(answer_problems(first, request)) == {"R1"} and set(answer_problems(second, request)) == {"R2"}
    merged = merge_answers(first, second, request)
    assert merged is not None and answer_problems(merged, request) == {}
    assert merged.waypoints == BRAKE and merged.co_agents == [
        CoAgentAnswer(agent_id="R2", waypoints=KEEP_LANE)
    ]
    assert merge_answers(second, None, request) == second  # only R2 unusable: the pipeline falls it back
    assert merge_answers(answer(straight(N - 1), bad_r2), None, request) is None
    assert merge_answers(None, None, request) is None
    assert answer_problems(answer(straight(N - 1)), make_request("same_ahead")) == {
        "R1": "expected 40 waypoints (the horizon), got 39"  # a single-agent problem reads as before
    }


# --- the service, over real HTTP -------------------------------------------------------------------


def test_a_joint_edit_through_the_service_keeps_every_agent(tmp_path) -> None:
    """``POST /edit`` with co-agents (scripted backend, real uvicorn): the response, ``/edits/{id}`` and
    the edit log hold every agent's trajectory."""
    log = tmp_path / "edits.jsonl"
    settings = EditorSettings(VILTA_EDIT_LOG=log, VILTA_ZENOH=False)
    request = joint_request(co_agent("R2"), co_agent("R3", x=-12.0, maneuver="aggressive_overtake"))
    body = request.model_dump(mode="json")
    body["bev"] |= {"png_base64": TEST_PNG, "width_px": 64, "height_px": 64}
    with serve(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as client:
        reply = client.post("/edit", json=body)
        assert reply.status_code == 200, reply.text
        response = EditResponse.model_validate(reply.json())
        stored = client.get(f"/edits/{request.request_id}").json()
    assert [e.agent_id for e in response.co_agents] == ["R2", "R3"]
    for entry in response.co_agents:
        assert len(entry.t_final) == N and entry.maneuver == request.agent_view(entry.agent_id).maneuver
        assert entry.status == "fallback" or entry.t_edit is not None
    assert EditResponse.model_validate(stored["response"]).co_agents == response.co_agents
    record = json.loads(log.read_text().splitlines()[-1])
    assert [e["agent_id"] for e in record["response"]["co_agents"]] == ["R2", "R3"]
    answered = {e["agent_id"] for e in record["answer"].get("co_agents", [])}
    assert {e.agent_id for e in response.co_agents if e.status == "edited"} <= answered
