"""The scripted backend on joint encounters (co-agents R2, R3, ...), through the real pipeline.

Scenes: the straight road of ``test_backends`` (the ego heading east at 6 m/s in the y = -2 lane),
R1 one of its risky agents, each co-agent another placed there by its own relative mode, or the
recorded town-a scene of ``make vlm-check`` with a car cutting in from the ego's right. Every check
recomputes what it judges here: footprint gaps between the agents' ``T_final`` and the threat to the
ego's constant-speed future.

A request without co-agents is today's: its answers are pinned in ``data/single_agent_answers.json``
(sha256 of each answer's JSON, scripted and resample, every maneuver, seeds 0-2, recorded at commit
a31fe2b by :func:`record_single_agent_answers`). Regenerate it with
``VILTA_REGENERATE_SINGLE=1 .venv/bin/python -m pytest tests/editor_service/test_joint_scripted.py``
only where a change is meant to change single-agent answers (the planners, or the post-processing
they time their maneuvers on), in the same commit, saying so.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from editor_service.backends.resample import ResampleBackend
from editor_service.backends.scripted import ScriptedBackend
from editor_service.joint import CONTACT_MARGIN_M
from editor_service.pipeline import EditOutcome, run_edit
from proto.edit import CoAgent, EditRequest, RelativeMode, Trajectory
from proto.threat_measure import Footprints, footprint_gap, headings_along, threat
from services.vlm_check import SCENE, load_scene
from tests.editor_service.test_backends import FPS, MANEUVERS, ego_future, make_request

FIXTURE = Path(__file__).parent / "data" / "single_agent_answers.json"
SEEDS = (0, 1, 2)
scripted = ScriptedBackend()


def co_agent_of(request: EditRequest, agent_id: str = "R2") -> CoAgent:
    """The risky agent of a single-agent ``request`` as a co-agent of another scene."""
    return CoAgent(
        agent_id=agent_id,
        maneuver=request.maneuver,
        relative_mode=request.relative_mode,
        state=request.risky,
        past=request.risky_past,
        spec=request.risky_spec,
        candidate_lanes=request.candidate_lanes,
        t_base=request.t_base,
    )


def joint_request(*modes: RelativeMode, seed: int = 0, mode: str = "edit") -> EditRequest:
    """R1 in the first relative mode's place, R2, R3, ... in the others' (each its default maneuver)."""
    first, *others = (make_request(m, seed=seed, mode=mode) for m in modes)
    co_agents = [co_agent_of(r, f"R{k + 2}") for k, r in enumerate(others)]
    return first.model_copy(update={"co_agents": co_agents})


def straight_co_agent(agent_id: str, x: float, y: float, heading: float, speed: float, **fields) -> CoAgent:
    """A co-agent driving straight at constant speed (its past, lane and ``T_base``), 40 frames."""
    c, s = math.cos(heading), math.sin(heading)
    t = np.arange(40) / FPS
    back = np.array([-2.0, -1.0, 0.0]) * speed / FPS
    return CoAgent(
        agent_id=agent_id,
        state={"x": x, "y": y, "heading": heading, "speed": speed},
        past=Trajectory(fps=FPS, x=(x + c * back).tolist(), y=(y + s * back).tolist()),
        candidate_lanes=[[[x + c * d, y + s * d] for d in np.linspace(0.0, 200.0, 21)]],
        t_base=Trajectory(fps=FPS, x=(x + speed * c * t).tolist(), y=(y + speed * s * t).tolist()),
        **fields,
    )


def edit(request: EditRequest, backend=scripted) -> EditOutcome:
    return asyncio.run(run_edit(request, backend))


def footprints(t: Trajectory) -> Footprints:
    return Footprints.of(t.xy(), t.heading if t.heading is not None else headings_along(t.xy(), 0.0, t.fps))


def agent_finals(request: EditRequest, outcome: EditOutcome) -> dict[str, Trajectory]:
    response = outcome.response
    assert [c.agent_id for c in response.co_agents] == [c.agent_id for c in request.co_agents]
    return {"R1": response.t_final} | {c.agent_id: c.t_final for c in response.co_agents}


def smallest_adversary_gap(finals: dict[str, Trajectory]) -> float:
    """[m] The closest any two agents' ``T_final`` footprints come, over the horizon."""
    ids = list(finals)
    return min(
        float(footprint_gap(footprints(finals[a]), footprints(finals[b])).min())
        for i, a in enumerate(ids)
        for b in ids[i + 1 :]
    )


def ego_threats(request: EditRequest, finals: dict[str, Trajectory]) -> dict[str, object]:
    """Each agent's threat to the ego's constant-speed future (the ego heads east)."""
    ego = ego_future(request)
    return {a: threat(ego, np.zeros(len(ego)), t.xy(), footprints(t).heading, FPS) for a, t in finals.items()}


def record_single_agent_answers() -> dict[str, dict[str, str]]:
    """The generator of ``data/single_agent_answers.json`` (see the module docstring)."""
    resample = ResampleBackend()
    out: dict[str, dict[str, str]] = {"scripted": {}, "resample": {}}
    for relative_mode, maneuver in MANEUVERS:
        for seed in SEEDS:
            for mode in ("edit", "generate"):
                answer = scripted.plan(make_request(relative_mode, maneuver, seed=seed, mode=mode))
                key = f"{relative_mode}/{maneuver}/{seed}/{mode}"
                out["scripted"][key] = hashlib.sha256(answer.model_dump_json().encode()).hexdigest()
            answer = resample.resample(make_request(relative_mode, maneuver, seed=seed))
            key = f"{relative_mode}/{maneuver}/{seed}/edit"
            out["resample"][key] = hashlib.sha256(answer.model_dump_json().encode()).hexdigest()
    return out


def test_a_request_without_co_agents_gets_todays_answers_bit_for_bit() -> None:
    recorded = record_single_agent_answers()
    if os.environ.get("VILTA_REGENERATE_SINGLE"):
        FIXTURE.parent.mkdir(exist_ok=True)
        FIXTURE.write_text(json.dumps(recorded, indent=1) + "\n")
    expected = json.loads(FIXTURE.read_text())
    assert len(expected["scripted"]) == 2 * len(SEEDS) * len(MANEUVERS)
    differ = sorted(k for kind in expected for k in expected[kind] if expected[kind][k] != recorded[kind][k])
    assert not differ, f"single-agent answers differ from {FIXTURE.name} for {differ[:6]}"


def test_the_single_agent_comparison_can_fail() -> None:
    """The pinned hashes tell answers apart: another seed gives another answer."""
    expected = json.loads(FIXTURE.read_text())["scripted"]
    other = scripted.plan(make_request("same_ahead", "sudden_brake", seed=7))
    assert hashlib.sha256(other.model_dump_json().encode()).hexdigest() not in expected.values()


def test_r1_of_a_joint_request_is_planned_as_it_is_alone() -> None:
    request = joint_request("same_ahead", "adjacent_right", seed=1)
    joint = scripted.plan(request)
    alone = scripted.plan(request.model_copy(update={"co_agents": []}))
    assert joint.waypoints == alone.waypoints
    assert joint.risk_category == "sudden_brake+cut_in_right" == request.joint_maneuver
    assert joint.analysis.startswith("Joint maneuver sudden_brake+cut_in_right. R1: " + alone.analysis)


CLOSE_CALL_PAIRS: list[tuple[RelativeMode, RelativeMode]] = [
    ("same_ahead", "adjacent_right"),  # the car ahead brakes while a neighbour cuts into the gap
    ("opposite", "same_behind"),  # an oncoming car encroaches while the car behind overtakes
    ("same_ahead", "opposite"),
    ("same_behind", "adjacent_right"),
]


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("modes", [*CLOSE_CALL_PAIRS, ("same_ahead", "same_behind")], ids="+".join)
def test_a_joint_plan_edits_both_agents_out_of_contact_and_threatens_more_than_t_base(
    modes: tuple[RelativeMode, RelativeMode], seed: int
) -> None:
    request = joint_request(*modes, seed=seed)
    outcome = edit(request)
    response = outcome.response
    assert response.status == "edited" and [c.status for c in response.co_agents] == ["edited"]
    assert response.joint_reason is None  # the editor's joint check found nothing to fix
    finals = agent_finals(request, outcome)
    assert smallest_adversary_gap(finals) > CONTACT_MARGIN_M
    threats = ego_threats(request, finals)
    bases = ego_threats(request, {"R1": request.t_base, "R2": request.co_agents[0].t_base})
    for agent_id, measure in threats.items():  # each edit brings its car closer to the ego
        assert measure.min_gap_m < bases[agent_id].min_gap_m, agent_id
    if modes in CLOSE_CALL_PAIRS:
        assert any(m.conflict for m in threats.values()), threats


def test_three_agents_keep_apart_pairwise() -> None:
    request = joint_request("same_ahead", "adjacent_right", "same_behind", seed=2)
    outcome = edit(request)
    response = outcome.response
    assert request.joint_maneuver == "sudden_brake+cut_in_right+aggressive_overtake"
    assert response.status == "edited" and [c.status for c in response.co_agents] == ["edited", "edited"]
    assert smallest_adversary_gap(agent_finals(request, outcome)) > CONTACT_MARGIN_M


def test_the_joint_plan_is_deterministic_and_seeded() -> None:
    request = joint_request("same_ahead", "adjacent_right", seed=0)
    first, again = scripted.plan(request), scripted.plan(request)
    assert first.model_dump() == again.model_dump()
    reseeded = scripted.plan(request.model_copy(update={"seed": 1}))
    assert reseeded.co_agents[0].waypoints != first.co_agents[0].waypoints


def test_generate_mode_plans_every_agent_too() -> None:
    request = joint_request("same_ahead", "adjacent_right", seed=0, mode="generate")
    outcome = edit(request)
    assert [c.status for c in outcome.response.co_agents] == ["edited"]
    assert smallest_adversary_gap(agent_finals(request, outcome)) > CONTACT_MARGIN_M


def test_a_co_agent_with_no_clear_plan_of_its_maneuver_yields_along_its_t_base() -> None:
    """A cut-in from the right and an oncoming encroachment both aim at the ego's lane just ahead of
    it: every encroachment the scripted R2 draws touches R1's cut-in, so R2 holds back along its own
    T_base instead, clear of R1."""
    request = joint_request("adjacent_right", "opposite", seed=0)
    answer = scripted.plan(request)
    assert [c.agent_id for c in answer.co_agents] == ["R2"] and answer.co_agents[0].problem is None
    assert "each of its 8 candidate plans came within 0.5 m" in answer.analysis
    assert "it yields instead" in answer.analysis
    outcome = edit(request)
    assert outcome.response.status == "edited" and outcome.response.joint_reason is None
    r2 = outcome.response.co_agents[0]
    assert r2.status == "edited"
    # it yields: along its T_base path (the oncoming lane, y = 2), nowhere nearer the ego than T_base
    assert np.abs(r2.t_final.xy()[:, 1] - 2.0).max() < 0.5
    assert smallest_adversary_gap(agent_finals(request, outcome)) > CONTACT_MARGIN_M


def test_a_co_agent_with_no_clear_plan_at_all_falls_back_alone_saying_why() -> None:
    """R2 close behind R1 in the ego's lane (0.2 m between bumpers): every plan it has, its
    maneuver's and its yielding ones, starts within 0.5 m of R1, so the answer leaves it without one
    and the editor's reason for its fallback is the backend's."""
    request = make_request("same_ahead")
    r1 = request.risky
    r2 = straight_co_agent(
        "R2", r1.x - r1.length - 0.2, r1.y, 0.0, r1.speed, maneuver="sudden_brake", relative_mode="same_ahead"
    )
    request = request.model_copy(update={"co_agents": [r2]})
    answer = scripted.plan(request)
    (entry,) = answer.co_agents
    assert entry.agent_id == "R2" and entry.waypoints == []
    assert entry.problem.startswith("the backend has no plan for it: each of its 8 candidate plans")
    assert "and so did each of its 4 plans yielding along its T_base" in entry.problem
    outcome = edit(request)
    co = outcome.response.co_agents[0]
    assert co.status == "fallback"
    assert co.reason == f"R2: {entry.problem}"


def test_the_recorded_town_scene_with_a_car_cutting_in_from_the_right() -> None:
    """``make vlm-check``'s town-a scene (R1 makes a U-turn across the ego's way at the junction)
    with R2 one lane to the ego's right, 4 m ahead, cutting in."""
    scene = load_scene(SCENE)
    r2 = straight_co_agent(
        "R2", 79.3, 66.0, -math.pi / 2, 6.0, maneuver="cut_in_right", relative_mode="adjacent_right"
    )
    for seed in SEEDS:
        request = scene.model_copy(update={"co_agents": [r2], "seed": seed})
        outcome = edit(request)
        response = outcome.response
        assert response.status == "edited" and response.co_agents[0].status == "edited", response.joint_reason
        assert response.risk_category == "u_turn+cut_in_right"
        assert smallest_adversary_gap(agent_finals(request, outcome)) > CONTACT_MARGIN_M


def test_a_car_ahead_speeds_away_out_of_r1s_way() -> None:
    """An oncoming car encroaching while a car 14 m ahead drives on: every brake R2 draws touches R1's
    encroachment, and so would R2's own T_base (the editor would drop R1's edit for it); R2 speeds
    away along its T_base instead, so R1 keeps its plan as alone."""
    r2 = make_request("same_ahead", dx=14.0)
    request = make_request("opposite").model_copy(update={"co_agents": [co_agent_of(r2)]})
    alone = scripted.plan(request.model_copy(update={"co_agents": []}))
    answer = scripted.plan(request)
    assert answer.waypoints == alone.waypoints and [c.agent_id for c in answer.co_agents] == ["R2"]
    assert "it yields instead" in answer.analysis and "sped away" in answer.analysis
    outcome = edit(request)
    assert outcome.response.status == "edited" and outcome.response.co_agents[0].status == "edited"
    assert outcome.response.joint_reason is None
    finals = agent_finals(request, outcome)
    assert smallest_adversary_gap(finals) > CONTACT_MARGIN_M
    # speeding away: R2 ends its horizon farther along than on its T_base
    assert finals["R2"].xy()[-1, 0] > r2.t_base.xy()[len(finals["R2"].x) - 1, 0]
