"""Learned threat selection in the env: the planted slot and the maneuver come from the scheduler's
draw, within what the scene allows; the encounter's outcome is measured where the spec asks."""

from __future__ import annotations

from concurrent.futures import Future

import numpy as np

from actors.adversary.risky import THREATS
from actors.driver import RouteFollower
from editor_service.backends import make_backend
from editor_service.prompt import build_prompt
from proto.edit import EditRequest, EditResponse
from proto.threats import ThreatDraw
from services.serial import LocalEditSource
from tests.conftest import make_env


class Recording:
    """An edit source that keeps every request and answers by the scripted backend."""

    def __init__(self, source: LocalEditSource) -> None:
        self.source, self.requests = source, []

    def submit(self, request: EditRequest) -> Future[EditResponse]:
        self.requests.append(request)
        return self.source.submit(request)


def draw_first(mode: str, maneuver: str) -> tuple[ThreatDraw, ...]:
    """The given threat first, then the others (a draw's shape)."""
    first = ThreatDraw(relative_mode=mode, maneuver=maneuver, probability=0.7)
    rest = [ThreatDraw(relative_mode=m, maneuver=x, probability=0.05) for m, x in THREATS if x != maneuver]
    return (first, *rest)


def test_every_threat_is_planted_with_its_maneuver_where_the_scene_allows_it() -> None:
    env = make_env(duration=20.0)
    world = env.unwrapped
    rng = np.random.default_rng(4)
    with LocalEditSource(make_backend("scripted")) as local:
        world.edit_source = source = Recording(local)
        planted: dict[str, int] = {}
        performed: dict[str, int] = {}
        for k in range(70):
            mode, maneuver = THREATS[k % len(THREATS)]
            spec = world.random_episode(rng, "challenging").model_copy(
                update={"threats": draw_first(mode, maneuver), "report_outcome": True}
            )
            env.reset(seed=k, options={"episode": spec})
            placement = world.adversary.placement
            assert placement is not None and placement.maneuver is not None
            drawn = [t for t in spec.threats if t.relative_mode == placement.planned_mode]
            assert placement.maneuver in {t.maneuver for t in drawn}  # always one of the draw's
            if placement.maneuver != maneuver:
                continue  # the scene had no such place: the next threat of the draw
            planted[maneuver] = planted.get(maneuver, 0) + 1
            driver = RouteFollower(world)
            asked = len(source.requests)
            for _ in range(60):
                *_, terminated, truncated, info = env.step(driver.action())
                if terminated or truncated or info["adversary_events"]:
                    break
            events = info["adversary_events"]
            if not events or events[0]["relative_mode"] != mode:
                continue  # it met the ego in another mode: the table's maneuver for that mode
            assert events[0]["maneuver"] == maneuver and events[0]["requested"] is True
            request = source.requests[asked]
            assert request.maneuver == maneuver and request.maneuver_requested
            assert f"Requested maneuver: {maneuver}." in build_prompt(request)
            performed[maneuver] = performed.get(maneuver, 0) + 1
        # every maneuver of the table was planted, and most were performed as drawn
        assert set(planted) == {m for _, m in THREATS}, planted
        assert len(performed) >= 5, performed


def test_an_ended_encounter_is_measured_where_the_spec_asks_and_only_there() -> None:
    env = make_env(duration=12.0)
    world = env.unwrapped
    rng = np.random.default_rng(1)
    with LocalEditSource(make_backend("scripted")) as source:
        world.edit_source = source
        measured = {True: 0, False: 0}
        for k in range(12):
            report = k % 2 == 0
            spec = world.random_episode(rng, "challenging").model_copy(
                update={"threats": draw_first("same_ahead", "sudden_brake"), "report_outcome": report}
            )
            env.reset(seed=k, options={"episode": spec})
            driver = RouteFollower(world, keep_distance=False)  # it does not brake: near misses
            while True:
                *_, terminated, truncated, info = env.step(driver.action())
                if terminated or truncated:
                    break
            for event in info["adversary_events"]:
                if report:
                    assert isinstance(event["near_miss"], bool) and isinstance(event["avoidable"], bool)
                    measured[True] += 1
                    if event["ego_crashed_into_risky"]:
                        assert event["near_miss"]
                else:
                    assert event["near_miss"] is None and event["avoidable"] is None
                    measured[False] += 1
        assert measured[True] >= 3 and measured[False] >= 3
