"""Joint encounters (``max_risky_agents``): k = 1 is today's single-agent adversary bit for bit, and
k = 2 plants, triggers and replays two risky agents together on real highway-env.

The k = 1 fixture ``data/k1_encounters.json`` was recorded with the code of commit 83c1cc2 (the
joint wire format, before the actors knew joint encounters) by :func:`record_k1_encounters`, the
generator below: 3 challenging episodes of town-a, the scripted backend in process, the route
follower driving, as ``tests/actors/test_engagement.py`` runs them. Per encounter it keeps the
maneuver, the trigger time, the response's ``T_final`` arrays and the risky car's executed states
over the edit horizon from the trigger. The arrays are compared to :data:`RTOL` / :data:`ATOL`, not
bit for bit: numpy picks its SIMD kernels by CPU, and on an AVX-512 CPU the same code's T_finals
differ from an AVX2 CPU's by up to 3e-14 (measured on a Zen 5 EPYC, numpy's AVX-512 kernels on and
off). The fixture first held sha256s of the float64 bytes; its arrays were written on 2026-12-24
with ``NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL"`` (numpy's AVX2 kernels), and their bytes hash to
exactly the sha256s 83c1cc2 recorded.

Regenerate it with ``VILTA_REGENERATE_K1=1 .venv/bin/python -m pytest tests/actors/test_joint_encounter.py``
only where a change is meant to change the single-agent encounters: a change of the editor's
post-processing (B-spline, fusion, LQR) or of the scripted backend changes every ``T_final``, and
must regenerate this fixture in the same commit (saying so in its message).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest

from actors.adversary.events import NO_ENTRY_REASON
from actors.driver import RouteFollower
from editor_service.backends import make_backend
from proto.edit import CoAgentEdit, EditRequest, EditResponse, Trajectory
from services.serial import LocalEditSource
from tests.conftest import make_env

FIXTURE = Path(__file__).parent / "data" / "k1_encounters.json"
K1_SEEDS = (0, 1, 5)
TRAJECTORY_FIELDS = ("x", "y", "heading", "speed", "steering", "acceleration")


class Recording:
    """An edit source that answers by ``source`` and keeps every request and response."""

    def __init__(self, source: LocalEditSource) -> None:
        self.source = source
        self.requests: dict[str, EditRequest] = {}
        self.responses: dict[str, EditResponse] = {}

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        self.requests[request.request_id] = request
        future = self.source.submit(request)
        future.add_done_callback(lambda f: self.responses.__setitem__(request.request_id, f.result()))
        return future


RTOL, ATOL = 1e-9, 1e-6
"""How close a recorded array must be to the fixture's (relative; absolute in metres, radians, m/s):
far below any change of the encounters, far above the CPUs' last-bit differences (3e-14)."""
ARRAY_KEYS = ("t_final", "risky_states")


def trajectory_arrays(t: Trajectory) -> dict[str, list[float] | None]:
    """A trajectory's arrays, field by field (None where a field is absent)."""
    return {
        name: None if getattr(t, name) is None else np.asarray(getattr(t, name), dtype=np.float64).tolist()
        for name in TRAJECTORY_FIELDS
    }


def assert_same_encounters(recorded: list[dict], expected: list[dict], message: str) -> None:
    """Equal in every discrete field, the arrays to :data:`RTOL` / :data:`ATOL`."""
    assert len(recorded) == len(expected), message
    for got, want in zip(recorded, expected, strict=True):
        assert {k: v for k, v in got.items() if k not in ARRAY_KEYS} == {
            k: v for k, v in want.items() if k not in ARRAY_KEYS
        }, message
        assert got["t_final"].keys() == want["t_final"].keys(), message
        for name, values in want["t_final"].items():
            assert (got["t_final"][name] is None) == (values is None), message
            if values is not None:
                np.testing.assert_allclose(
                    got["t_final"][name], values, rtol=RTOL, atol=ATOL, err_msg=message
                )
        np.testing.assert_allclose(
            got["risky_states"], want["risky_states"], rtol=RTOL, atol=ATOL, err_msg=message
        )


def run_episode(source, seed: int, **config) -> tuple[object, dict, dict[int, list[tuple[float, ...]]]]:
    """One challenging episode of town-a (20 s, the route follower) and every car's state per frame
    (x, y, heading, speed, read before each frame's motion), by ``vehicle_id``; ``world.scripted_frames``
    counts the frames each car drove a script."""
    env = make_env(map="town-a", **({"duration": 20.0} | config))
    world = env.unwrapped
    world.edit_source = source
    spec = world.random_episode(np.random.default_rng(seed), kind="challenging")
    states: dict[int, list[tuple[float, ...]]] = {}
    world.scripted_frames = scripted = {}  # vehicle_id -> frames it drove a script

    def record_frame() -> None:
        for v in world.road.vehicles:
            row = (float(v.position[0]), float(v.position[1]), float(v.heading), float(v.speed))
            states.setdefault(v.vehicle_id, []).append(row)
            if getattr(v, "scripted", None) is not None:
                scripted[v.vehicle_id] = scripted.get(v.vehicle_id, 0) + 1

    world.before_frame = record_frame
    env.reset(seed=seed, options={"episode": spec})
    driver = RouteFollower(world)
    info: dict = {}
    while True:
        _, _, terminated, truncated, info = env.step(driver.action())
        if terminated or truncated:
            break
    env.close()
    return world, info, states


def executed_states(world, states, event: dict, vehicle_id: int) -> np.ndarray:
    """A car's states over the edit horizon from the encounter's trigger frame (fewer where the
    episode ended first)."""
    fps = world.config["simulation_frequency"]
    start = round(event["time_s"] * fps)
    rows = np.array(states[vehicle_id], dtype=float)
    return rows[start : start + int(world.config["edit_horizon"])]


def record_k1_encounters(local: LocalEditSource, **config) -> list[dict]:
    """The generator of ``data/k1_encounters.json`` (see the module docstring)."""
    out = []
    for seed in K1_SEEDS:
        source = Recording(local)
        world, info, states = run_episode(source, seed, **config)
        for event in info["adversary_events"]:
            response = source.responses.get(event["request_id"])
            out.append(
                {
                    "seed": seed,
                    "request_id": event["request_id"],
                    "maneuver": event["maneuver"],
                    "time_s": event["time_s"],
                    "status": event["status"],
                    "t_final": trajectory_arrays(response.t_final) if response is not None else None,
                    "risky_states": executed_states(world, states, event, event["risky_id"]).tolist(),
                }
            )
    return out


@pytest.fixture(scope="module")
def local():
    with LocalEditSource(make_backend("scripted")) as s:
        yield s


def test_k1_reproduces_todays_encounters_bit_for_bit(local) -> None:
    """Same seeds, same maneuvers, trigger times, T_finals and executed states as commit 83c1cc2."""
    recorded = record_k1_encounters(local)
    if os.environ.get("VILTA_REGENERATE_K1"):
        FIXTURE.parent.mkdir(exist_ok=True)
        FIXTURE.write_text(json.dumps(recorded, indent=1) + "\n")
    expected = json.loads(FIXTURE.read_text())
    assert len(expected) >= 3 and all(e["t_final"] for e in expected), "the fixture has no edits"
    assert_same_encounters(
        recorded,
        expected,
        f"k = 1 encounters differ from {FIXTURE.name} (recorded at commit 83c1cc2); regenerate it only "
        "where the single-agent encounters are meant to change (see the module docstring)",
    )


def test_the_k1_comparison_can_fail(local) -> None:
    """The fixture tells encounters apart: a different edit horizon changes the recording."""
    expected = json.loads(FIXTURE.read_text())
    changed = record_k1_encounters(local, edit_horizon=45)
    with pytest.raises(AssertionError):
        assert_same_encounters(changed, expected, "")
    # and a change in the last digits that matter: 10 um on one T_final point
    nudged = json.loads(FIXTURE.read_text())
    nudged[0]["t_final"]["x"][5] += 1e-5
    with pytest.raises(AssertionError):
        assert_same_encounters(nudged, expected, "")


class JointAnswers:
    """The in-process scripted editor; where its answer has no entry for a co-agent, the entry is
    the same pipeline's answer to that agent's single-agent view (``EditRequest.agent_view``), so
    that every agent has a ``T_final`` to replay; with ``drop_co_agents`` the answer has no co-agent
    entries at all (an editor that answers R1 alone)."""

    def __init__(self, local: LocalEditSource, drop_co_agents: bool = False) -> None:
        self.local = local
        self.drop_co_agents = drop_co_agents
        self.requests: dict[str, EditRequest] = {}
        self.responses: dict[str, EditResponse] = {}

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        self.requests[request.request_id] = request
        response = self.local.submit(request).result(timeout=60)
        if self.drop_co_agents:
            response = response.model_copy(update={"co_agents": []})
        else:
            have = {e.agent_id for e in response.co_agents}
            entries = list(response.co_agents)
            for co in request.co_agents:
                if co.agent_id not in have:
                    alone = self.local.submit(request.agent_view(co.agent_id)).result(timeout=60)
                    entries.append(
                        CoAgentEdit(
                            agent_id=co.agent_id,
                            status=alone.status,
                            reason=alone.reason,
                            maneuver=co.maneuver,
                            t_edit=alone.t_edit,
                            t_final=alone.t_final,
                        )
                    )
            response = response.model_copy(update={"co_agents": entries})
        self.responses[request.request_id] = response
        future: Future[EditResponse] = Future()
        future.set_result(response)
        return future


JOINT_SEEDS = range(8)


@pytest.fixture(scope="module")
def joint_runs(local) -> list[tuple[int, object, dict, JointAnswers, dict]]:
    """Challenging town-a episodes with ``max_risky_agents=2``, seeds :data:`JOINT_SEEDS`, run once
    for the tests that read them: (seed, world, info, source, states)."""
    runs = []
    for seed in JOINT_SEEDS:
        source = JointAnswers(local)
        world, info, states = run_episode(source, seed, max_risky_agents=2)
        runs.append((seed, world, info, source, states))
    return runs


def _two_agent_encounters(runs):
    """Each run's first encounter that had two agents: (seed, world, event, source, states)."""
    for seed, world, info, source, states in runs:
        for event in info["adversary_events"]:
            if event["agents"] == 2:
                yield seed, world, event, source, states
                break


def _joint_episodes(local, drop_co_agents: bool = False, seeds=JOINT_SEEDS):
    """:func:`_two_agent_encounters` of episodes run now (for an editor other than the fixture's)."""
    for seed in seeds:
        source = JointAnswers(local, drop_co_agents)
        world, info, states = run_episode(source, seed, max_risky_agents=2)
        yield from _two_agent_encounters([(seed, world, info, source, states)])


def test_k2_plants_two_agents_triggers_them_together_and_replays_both_t_finals(joint_runs) -> None:
    checked = 0
    for _seed, world, event, source, states in _two_agent_encounters(joint_runs):
        request = source.requests[event["request_id"]]
        response = source.responses[event["request_id"]]
        (co,) = event["co_agents"]
        # one request for both, R1's own and R2 as its co-agent, in distinct places
        assert [c.agent_id for c in request.co_agents] == ["R2"] == [co["agent_id"]]
        assert co["risky_id"] != event["risky_id"]
        assert event["planned_mode"] is not None and co["planned_mode"] is not None
        assert event["joint_maneuver"] == f"{event['maneuver']}+{co['maneuver']}" == request.joint_maneuver
        assert co["maneuver"] == request.co_agents[0].maneuver
        assert all(v.x != request.risky.x for v in request.nearby)  # the agents are not "nearby"
        # each agent replays its own T_final from the trigger frame on (until a crash stops it)
        for vehicle_id, t_final in (
            (event["risky_id"], response.t_final),
            (co["risky_id"], response.co_agents[0].t_final),
        ):
            executed = executed_states(world, states, event, vehicle_id)[:20, :2]
            np.testing.assert_allclose(executed, t_final.xy()[: len(executed)], atol=1e-6)
        assert co["status"] == response.co_agents[0].status
        assert co["min_gap_m"] <= co["min_distance_m"]
        assert isinstance(event["adversaries_touched"], bool) and event["min_adversary_gap_m"] is not None
        assert event["ego_crashed_into_any"] == (event["ego_crashed_into_risky"] or co["ego_crashed_into"])
        checked += 1
        if checked == 2:
            break
    assert checked == 2, "fewer than two episodes of eight planted and triggered two agents"


def test_only_planted_cars_inside_the_hazard_circle_join_the_encounter(joint_runs) -> None:
    """At the trigger every co-agent of the request stands inside the hazard circle around the ego;
    a planted car farther away drives on as traffic (over these episodes some do)."""
    joined = left = 0
    for _seed, world, info, source, _states in joint_runs:
        radius = world.config["hazard_radius_m"]
        for event in info["adversary_events"]:
            request = source.requests[event["request_id"]]
            ego = np.array([request.ego.x, request.ego.y])
            for co in request.co_agents:
                assert np.hypot(co.state.x - ego[0], co.state.y - ego[1]) <= radius
            joined += len(request.co_agents)
            left += event["agents"] == 1
    assert joined > 0 and left > 0, (joined, left)


def test_a_co_agent_without_an_answer_drives_itself_on(local) -> None:
    _, world, event, source, states = next(_joint_episodes(local, drop_co_agents=True))
    (co,) = event["co_agents"]
    assert co["status"] == "fallback" and co["reason"] == NO_ENTRY_REASON
    assert co["risky_id"] not in world.scripted_frames  # no script was given: it drove itself
    assert world.scripted_frames[event["risky_id"]] > 0
    response = source.responses[event["request_id"]]
    executed = executed_states(world, states, event, event["risky_id"])[:10, :2]
    np.testing.assert_allclose(executed, response.t_final.xy()[: len(executed)], atol=1e-6)


def test_max_risky_agents_is_checked() -> None:
    with pytest.raises(ValueError, match=r"max_risky_agents.*allowed: an integer from 1 to 4"):
        make_env(map="town-a", max_risky_agents=0)


def picture_colour_at(request: EditRequest, x: float, y: float) -> tuple[int, int, int]:
    """The BGR colour of the request's picture at world point (x, y)."""
    import base64

    import cv2

    png = np.frombuffer(base64.b64decode(request.bev.png_base64), np.uint8)
    image = cv2.imdecode(png, cv2.IMREAD_COLOR)
    bev = request.bev
    col = round((x - bev.centre_x) / bev.scale_m_per_px + bev.width_px / 2)
    row = round(-(y - bev.centre_y) / bev.scale_m_per_px + bev.height_px / 2)
    return tuple(int(c) for c in image[row, col])


def test_the_vlm_picture_marks_each_risky_agent_in_its_colour(joint_runs) -> None:
    from actors.bev import COLOR_CO_RISKY, COLOR_RISKY

    _, _, event, source, _ = next(_two_agent_encounters(joint_runs))
    request = source.requests[event["request_id"]]
    assert picture_colour_at(request, request.risky.x, request.risky.y) == COLOR_RISKY
    (co,) = request.co_agents
    assert picture_colour_at(request, co.state.x, co.state.y) == COLOR_CO_RISKY["R2"]


def test_the_prompt_names_the_colour_the_picture_fills_each_agent_in(joint_runs) -> None:
    """The colour the joint prompt names for an agent, read as a CSS colour name, is the colour of
    the pixels at that agent's position in the picture the prompt is sent with."""
    import re

    from matplotlib.colors import CSS4_COLORS, to_rgb

    from editor_service.prompt import build_prompt

    _, _, event, source, _ = next(_two_agent_encounters(joint_runs))
    request = source.requests[event["request_id"]]
    prompt = build_prompt(request)
    (co,) = request.co_agents
    for agent_id, state in (("R1", request.risky), ("R2", co.state)):
        [name] = re.findall(rf"## Risky agent {agent_id} \((\w+) in the picture\)", prompt)
        assert f"{agent_id} {name}" in prompt.split("## The picture")[1].split("##")[0], agent_id
        named_rgb = tuple(round(255 * c) for c in to_rgb(CSS4_COLORS[name.lower()]))
        blue, green, red = picture_colour_at(request, state.x, state.y)
        assert (red, green, blue) == named_rgb, f"{agent_id}: the prompt says {name}"


def test_joint_avoidability_needs_every_agent_avoided() -> None:
    from proto.threat_measure import avoidable_by_braking, jointly_avoidable

    fps, n = 15.0, 45
    t = np.arange(n) / fps
    ego_path = np.stack([8.0 * t, np.zeros(n)], axis=1)  # 8 m/s along +x; braking at 8 m/s^2 stops in 4 m
    ahead = (np.stack([np.full(n, 20.0), np.zeros(n)], axis=1), np.zeros(n))  # stands 20 m ahead
    near = (np.stack([np.full(n, 7.0), np.full(n, 0.0)], axis=1), np.zeros(n))  # stands 7 m ahead
    assert avoidable_by_braking(ego_path, 0.0, 8.0, 8.0, *ahead, fps)
    assert jointly_avoidable(ego_path, 0.0, 8.0, 8.0, [ahead], fps)
    assert not avoidable_by_braking(ego_path, 0.0, 8.0, 8.0, *near, fps)
    assert not jointly_avoidable(ego_path, 0.0, 8.0, 8.0, [ahead, near], fps)
    assert jointly_avoidable(ego_path, 0.0, 8.0, 8.0, [], fps)
    with pytest.raises(ValueError, match="agent 1 has 3 frames"):
        jointly_avoidable(ego_path, 0.0, 8.0, 8.0, [ahead, (near[0][:3], near[1][:3])], fps)


def test_vilta_multi_reaches_the_actors_envs() -> None:
    from actors.config import ActorSettings
    from actors.runner import env_overrides

    overrides = env_overrides(ActorSettings(CONFIG="vilta-multi"))
    assert overrides["max_risky_agents"] == 2
    env = make_env(map="town-a", **overrides)
    assert env.unwrapped.config["max_risky_agents"] == 2
    env.close()


def test_a_swerve_within_limits_avoids_what_braking_alone_cannot() -> None:
    from proto.threat_measure import jointly_avoidable

    fps, n = 15.0, 45
    t = np.arange(n) / fps
    ego_path = np.stack([10.0 * t, np.zeros(n)], axis=1)  # 10 m/s along +x
    # standing 14 m ahead, 1 m to the left: braking at 4 m/s^2 takes 12.5 m, too long
    aside = (np.stack([np.full(n, 14.0), np.full(n, 1.0)], axis=1), np.zeros(n))
    assert not jointly_avoidable(ego_path, 0.0, 10.0, 4.0, [aside], fps)
    assert jointly_avoidable(ego_path, 0.0, 10.0, 4.0, [aside], fps, swerve=True)
    # right in front, 4 m ahead: no swerve of a car that moves forwards gets it clear
    ahead = (np.stack([np.full(n, 4.0), np.zeros(n)], axis=1), np.zeros(n))
    assert not jointly_avoidable(ego_path, 0.0, 10.0, 4.0, [aside, ahead], fps, swerve=True)
